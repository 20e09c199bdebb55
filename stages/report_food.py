"""HTML report of the vision step: for a sample of trials, the first image with the plate circle and every food item
drawn (plate yellow; items green with their number; the target at contact thick magenta with its +X axis), a legend, each
trial's items in a table, and a summary of the methods. Each drawn image is also written as a PNG next to the page
(reports/extraction/food_frames/<trial>.png), so a user with the real dataset can judge the detection at a glance."""
from __future__ import annotations

import html

import cv2
import numpy as np
import pandas as pd

from stages.common import frames, vision
from stages.common.report import img_tag, page, safe_name, table_html

REPORT_PATH = "reports/extraction/food_frames.html"
PNG_DIR = "reports/extraction/food_frames"
PLATE_BGR, ITEM_BGR, TARGET_BGR = (0, 255, 255), (0, 200, 0), (255, 0, 255)   # yellow, green, magenta (not food-red)
LEGEND = [(PLATE_BGR, "circle", "plate: the Hough circle (surfaces.plate_u, plate_v, plate_r)"),
          (ITEM_BGR, "ellipse", "food item: its ellipse (radii back in pixels), the number is food_frames.item"),
          (TARGET_BGR, "ellipse", "target food: the item nearest the fork tip at contact (thick); the arrow is the "
                                  "food frame's +X (major axis, toward the top of the image)")]

STAGE = {
    "name": "report_food",
    "inputs": ["images", "surfaces", "food_frames", "camera", "static_transforms", "trials"],
    "outputs": [],
    "files": [REPORT_PATH, "reports/extraction/food_frames/*.png"],  # the page and each drawn first image
    "params": {
        "n_sample": 12,   # how many trials' first images to draw
    },
    "shared": ["camera_frame", "world_frame", "sample_seed"],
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
            colour, width = (TARGET_BGR, 3) if r["is_target"] else (ITEM_BGR, 2)
            cv2.ellipse(img, centre, axes, float(np.rad2deg(r["angle"])), 0, 360, colour, width)
            if r["is_target"]:
                tip = (int(round(r["u"] + axes[0] * np.cos(r["angle"]))),
                       int(round(r["v"] + axes[0] * np.sin(r["angle"]))))
                cv2.arrowedLine(img, centre, tip, colour, 2, tipLength=0.3)
            label = (centre[0] + axes[0] // 2 + 4, centre[1] - axes[1] // 2 - 4)
            cv2.putText(img, str(int(r["item"])), label, cv2.FONT_HERSHEY_SIMPLEX, 0.5, (0, 0, 0), 3, cv2.LINE_AA)
            cv2.putText(img, str(int(r["item"])), label, cv2.FONT_HERSHEY_SIMPLEX, 0.5, (255, 255, 255), 1, cv2.LINE_AA)
    # level 3: on the noisy realistic frames level 9 takes ~20x the time (0.3 s an image) for ~17% fewer bytes
    return cv2.imencode(".png", img, [cv2.IMWRITE_PNG_COMPRESSION, 3])[1].tobytes()


def run(tables: dict[str, pd.DataFrame], params: dict) -> dict:
    p = params
    images, surfaces, ff = tables["images"], tables["surfaces"], tables["food_frames"]
    camera, static, trials = tables["camera"], tables["static_transforms"], tables["trials"]
    ids = sorted(images["trial_id"].unique()) if len(images) else []
    rng = np.random.default_rng(int(p["sample_seed"]))
    sample = sorted(rng.choice(ids, size=min(int(p["n_sample"]), len(ids)), replace=False)) if ids else []
    figures, files = [], {}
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
        name = f"{PNG_DIR}/{safe_name(tid)}.png"
        files[name] = png
        target = f[f["is_target"].astype(bool)] if len(f) else f
        tgt = (f"target: item {int(target['item'].iloc[0])}" if len(target) else "no target (no contact)")
        cols = [c for c in ("item", "is_target", "u", "v", "x", "y", "z", "rz", "radius_major", "radius_minor",
                            "height") if c in f.columns]
        items = table_html(f[cols].reset_index(drop=True)) if len(f) else ""
        figures.append(f'<figure style="display:inline-block;vertical-align:top;width:48%;margin:0 1% 1em 0">'
                       f'{img_tag(png, str(tid))}'
                       f'<figcaption>{html.escape(str(tid))} ({html.escape(str(food))}): {len(f)} item(s), '
                       f'{html.escape(tgt)}, {html.escape(method)} - '
                       f'<a href="{html.escape(name.split("/", 2)[2])}">PNG</a>'
                       f'<details><summary>items (world m, rad)</summary>{items}</details></figcaption></figure>')
    summary = (ff.groupby("method").agg(trials=("trial_id", "nunique"), items=("item", "size")).reset_index()
               if len(ff) else pd.DataFrame({"method": [], "trials": [], "items": []}))
    missing = sorted(set(ids) - set(ff["trial_id"] if len(ff) else []))
    legend = "".join(
        f'<li><span style="display:inline-block;width:2.2em;height:0.9em;border:3px solid '
        f'rgb({c[2]},{c[1]},{c[0]});border-radius:{"50%" if shape != "none" else "0"};margin-right:0.5em"></span>'
        f'{html.escape(text)}</li>' for c, shape, text in LEGEND)
    sections = [
        ("Legend", f"<ul style='list-style:none;padding-left:0'>{legend}</ul><p>Drawn on the trial's first colour "
         "image. Every item first_frame reported is drawn: anything outlined that is not food (a hand, the fork, tape, "
         "a napkin), a piece without an outline, or two pieces inside one outline is a detection error.</p>"),
        ("Methods", table_html(summary) + f"<p>{len(ids)} trials with images; {len(missing)} without a food frame"
         + (": " + html.escape(", ".join(missing[:50])) if missing else "") + ".</p>"),
        (f"First image of {len(figures)} sampled trials", "\n".join(figures) or "<p>No trial to show.</p>"),
    ]
    return {"files": {REPORT_PATH: page("Plate and food frames", sections, params), **files}}

