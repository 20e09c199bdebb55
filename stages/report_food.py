"""HTML report of the vision step: for a sample of trials, the first image with the plate circle and the food
ellipses drawn (target thick red with its +X axis, other items green, plate yellow), and a summary of the methods."""
from __future__ import annotations

import html

import cv2
import numpy as np
import pandas as pd

from stages.common import frames, vision
from stages.common.report import img_tag, page, table_html

REPORT_PATH = "reports/extraction/food_frames.html"

STAGE = {
    "name": "report_food",
    "inputs": ["images", "surfaces", "food_frames", "camera", "static_transforms", "trials"],
    "outputs": [],
    "files": [REPORT_PATH],
    "params": {"n_sample": 12, "seed": 0, "camera_frame": "camera_color_optical_frame", "world_frame": "world"},
    "per_trial": False,
}


def _first_rgb(images: pd.DataFrame):
    rows = images[(images["kind"] == "rgb") & images["encoded"].notna()].sort_values("stamp", kind="stable")
    return None if rows.empty else vision.decode_png(rows.iloc[0]["encoded"], cv2.IMREAD_COLOR)


def _camera_depths(ff: pd.DataFrame, static: pd.DataFrame, p: dict) -> np.ndarray:
    """Camera-frame z of each food origin (to turn metric radii back into pixels); NaN without the transform."""
    T_wc = frames.static_poses(static, p["world_frame"], [p["camera_frame"]])[0] if len(static) else None
    if T_wc is None or ff.empty:
        return np.full(len(ff), np.nan)
    return frames.apply(frames.invert(T_wc), ff[["x", "y", "z"]].to_numpy(float))[:, 2]


def draw_trial(rgb, surf: pd.DataFrame, ff: pd.DataFrame, cam: pd.DataFrame, static: pd.DataFrame, p: dict):
    img = rgb.copy()
    if len(surf):
        s = surf.iloc[0]
        cv2.circle(img, (int(s["plate_u"]), int(s["plate_v"])), int(s["plate_r"]), (0, 255, 255), 2)
    if len(ff) and len(cam):
        fx, fy = float(cam.iloc[0]["fx"]), float(cam.iloc[0]["fy"])
        zc = _camera_depths(ff, static, p)
        for (_, r), z in zip(ff.iterrows(), zc):
            if not np.isfinite(z) or z <= 0:
                continue
            axes = (max(1, int(round(r["radius_major"] * fx / z))), max(1, int(round(r["radius_minor"] * fy / z))))
            centre = (int(round(r["u"])), int(round(r["v"])))
            colour, width = ((0, 0, 255), 3) if r["is_target"] else ((0, 200, 0), 2)
            cv2.ellipse(img, centre, axes, float(np.rad2deg(r["angle"])), 0, 360, colour, width)
            if r["is_target"]:
                tip = (int(round(r["u"] + axes[0] * np.cos(r["angle"]))),
                       int(round(r["v"] + axes[0] * np.sin(r["angle"]))))
                cv2.arrowedLine(img, centre, tip, colour, 2, tipLength=0.3)
    return cv2.imencode(".png", img, [cv2.IMWRITE_PNG_COMPRESSION, 9])[1].tobytes()  # small report, once


def run(tables: dict[str, pd.DataFrame], params: dict) -> dict:
    p = {**STAGE["params"], **(params or {})}
    images, surfaces, ff = tables["images"], tables["surfaces"], tables["food_frames"]
    camera, static, trials = tables["camera"], tables["static_transforms"], tables["trials"]
    ids = sorted(images["trial_id"].unique()) if len(images) else []
    rng = np.random.default_rng(int(p["seed"]))
    sample = sorted(rng.choice(ids, size=min(int(p["n_sample"]), len(ids)), replace=False)) if ids else []
    figures = []
    for tid in sample:
        rgb = _first_rgb(images[images["trial_id"] == tid])
        if rgb is None:
            continue
        f = ff[ff["trial_id"] == tid] if len(ff) else ff
        food = trials.loc[trials["trial_id"] == tid, "food"].iloc[0] if len(trials) and "food" in trials else ""
        method = ", ".join(sorted(set(f["method"]))) if len(f) else "no food frame"
        png = draw_trial(rgb, surfaces[surfaces["trial_id"] == tid] if len(surfaces) else surfaces, f,
                         camera[camera["trial_id"] == tid] if len(camera) else camera,
                         static[static["trial_id"] == tid] if len(static) else static, p)
        figures.append(f'<figure style="display:inline-block;width:48%;margin:0 1% 1em 0">'
                       f'{img_tag(png, str(tid))}'
                       f'<figcaption>{html.escape(str(tid))} ({html.escape(str(food))}): {len(f)} item(s), '
                       f'{html.escape(method)}</figcaption></figure>')
    summary = (ff.groupby("method").agg(trials=("trial_id", "nunique"), items=("item", "size")).reset_index()
               if len(ff) else pd.DataFrame({"method": [], "trials": [], "items": []}))
    missing = sorted(set(ids) - set(ff["trial_id"] if len(ff) else []))
    sections = [
        ("Methods", table_html(summary) + f"<p>{len(ids)} trials with images; {len(missing)} without a food frame"
         + (": " + html.escape(", ".join(missing[:50])) if missing else "") + ".</p>"),
        (f"First image of {len(figures)} sampled trials", "\n".join(figures) or "<p>No trial to show.</p>"),
    ]
    return {"files": {REPORT_PATH: page("Plate and food frames", sections)}}

