"""Segment food: the food items of each trial's first image and their reference frames (extraction.md, "Food frame").

Segmentation (param masks = "none"): the released script's colour pipeline (stages.common.vision): background
removal (crop x >= 160, y >= 60, inpaint cable and glare, k-means k = 3, blue plate hull, paint outside blue),
then food items (inpaint glare, k-means k = 3, or 4 for broccoli and jello, blue out, Canny 100/300 edges removed,
contours whose min-area rectangle is 500..50000 px^2, fitted ellipses with the centre in the image).
masks = "external": the optional input table `instance_masks` (trial_id, png: uint16 label image, 0 = background)
replaces the colour segmentation; each label is one item (its largest outer contour, no area filter).

Each item becomes a frame, as the reference's get_food_origin_frames:
    (u, v) the ellipse centre, truncated to a pixel as the reference does for the depth look-up and back-projection;
    z (m) at that pixel from the table plane (depth "plane"), or seed 002's mean of the non-zero depth pixels in a
      (2 depth_window + 1)^2 window (depth "mean_valid": the food's top, not the table);
    x_c = (u - cx) z / fx, y_c = (v - cy) z / fy;
    angle: the ellipse angle if its (metric) width > height, else + 90 deg; below pi, + pi (toward the top of the
      image, where the participant sat). Orientation "pca" (seed 002) takes the major axis of the item mask's pixel
      covariance instead (and its centroid as (u, v)), with the same pi rule;
    camera <- food = Rx(pi) Rz(-angle), translation (x_c, y_c, z); world <- food = world <- camera * camera <- food;
    radius_major / radius_minor = the ellipse half axes * z / f; height = (z - first depth at the pixel) / 2
      (NaN where the depth has no reading).
No item at all: the plate circle as one item (method "plate", the reference's fallback ellipse ((u, v), (r, r), 0)).
No item and no plate: the trial is excluded (rule no_food_no_plate).
Target: the item whose origin is nearest the fork tip at contact (segments.pose_contact -> smoothed_poses.i; the
first sample after segments.t_contact when that column is missing). A trial without segments has no target
(is_target False everywhere).
A trial with no surfaces row (no plate) still gets its items, on a plane fitted to the whole depth image.
"""
from __future__ import annotations

import cv2
import numpy as np
import pandas as pd
from scipy.spatial.transform import Rotation

from stages.common import frames, vision
from stages.common.exclusions import exclusion
from stages.common.vision import first_image

_KEYS = ["crop_x_min", "crop_y_min", "cable_lo", "cable_hi", "glare_lo", "glare_hi", "background_k", "blue_ratio",
         "min_blue", "min_blue_proportion", "inpaint_radius", "border_band", "food_k", "food_k_hard", "hard_foods",
         "canny_low", "canny_high", "edge_dilate", "min_area", "max_area", "inpaint_scale", "band_fine_scale",
         "kmeans_stride", "kmeans_attempts", "kmeans_max_iter", "kmeans_eps", "seed", "hough_y_min",
         "table_outlier_sigma"]

STAGE = {
    "name": "segment_food",
    "inputs": ["images", "surfaces", "camera", "static_transforms", "trials", "segments", "smoothed_poses",
               "instance_masks"],
    "optional_inputs": ["instance_masks"],  # an empty table when no external masks exist
    "outputs": ["food_frames"],
    "params": {
        **{k: vision.VISION_DEFAULTS[k] for k in _KEYS},
        "orientation": "ellipse",   # "ellipse" | "pca"
        "depth": "plane",           # "plane" | "mean_valid"
        "depth_window": 5,          # px, half-size of the mean_valid window
        "masks": "none",            # "none" | "external"
        "image_path": "fast",       # "fast" | "reference" (the slow transcription, for agreement and speed checks)
        "camera_frame": "camera_color_optical_frame",
        "world_frame": "world",
    },
    "per_trial": True,
    "trials_from": "images",
}

COLUMNS = ["trial_id", "item", "is_target", "u", "v", "angle", "x", "y", "z", "qx", "qy", "qz", "qw", "rx", "ry",
           "rz", "radius_major", "radius_minor", "height", "method"]


def _first(images, kind):
    return first_image(images, kind)[1]


def _rows_of(table, tid):
    if table is None or len(table) == 0 or "trial_id" not in table:
        return pd.DataFrame() if table is None else table.iloc[:0]
    ids = table["trial_id"].to_numpy()
    if (ids == ids[0]).all():  # the runner already sliced it to one trial
        return table if ids[0] == tid else table.iloc[:0]
    return table[ids == tid]


def _camera_pose(static, p):
    if static.empty or "parent" not in static:
        return None
    sel = np.flatnonzero((static["parent"].to_numpy() == p["world_frame"])
                         & (static["child"].to_numpy() == p["camera_frame"]))
    if not len(sel):
        return None
    v = static[["x", "y", "z", "qx", "qy", "qz", "qw"]].to_numpy(dtype=float)[sel[0]]
    return frames.make_transforms(v[:3], Rotation.from_quat(v[3:]))[0]


def _items_from_colour(rgb, food_name, p):
    hard = any(h in food_name for h in p["hard_foods"])
    k = int(p["food_k_hard"] if hard else p["food_k"])
    return [(e[0], e[1], e[2], e[3]) for e in vision.food_ellipses(rgb, k, p, fast=p["image_path"] != "reference")]


def _items_from_labels(labels, shape):
    items = []
    for lab in np.unique(labels[labels > 0]):
        m = (labels == lab).astype(np.uint8)
        cs, _ = cv2.findContours(m, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)
        if not cs:
            continue
        c = max(cs, key=cv2.contourArea)
        e = vision.ellipse_of(c, shape)
        if e is not None:
            items.append((*e, c))
    return items


def _mask_of(contour, shape):
    m = np.zeros(shape[:2], np.uint8)
    cv2.drawContours(m, [contour], 0, 1, -1)
    return m


def food_frames_of_trial(tid, t, p):
    """(list of frame rows, exclusion or None) for one trial; t holds the trial's slices of the inputs."""
    trials = t["trials"]
    food = " ".join(str(trials.iloc[0].get(c, "")) for c in ("food", "food_raw")) if len(trials) else ""
    rgb, depth = _first(t["images"], "rgb"), _first(t["images"], "depth")
    if (rgb is None or rgb.ndim != 3 or depth is None or depth.ndim != 2 or depth.dtype != np.uint16
            or depth.shape != rgb.shape[:2]):
        return [], exclusion(tid, "no_image", "no decodable first RGB and depth image of one size")
    if t["camera"].empty:
        return [], exclusion(tid, "no_camera", "no camera intrinsics")
    cam = t["camera"].iloc[0]
    T_wc = _camera_pose(t["static_transforms"], p)
    if T_wc is None:
        return [], exclusion(tid, "no_camera_transform", f"no {p['world_frame']} -> {p['camera_frame']} transform")
    surf = t["surfaces"]
    plate = plane = None
    if len(surf) and bool(surf.iloc[0]["plate_found"]):
        s = surf.iloc[0]
        plate = (float(s["plate_u"]), float(s["plate_v"]), float(s["plate_r"]))
        plane = (float(s["plane_a"]), float(s["plane_b"]), float(s["plane_c"]))
    if plane is None:
        plane = vision.fit_table_plane(depth, None, p)

    if p["masks"] == "external":
        masks = t["instance_masks"]
        labels = vision.decode_png(masks.iloc[0]["png"], cv2.IMREAD_ANYDEPTH) if len(masks) else None
        items = _items_from_labels(labels, rgb.shape) if labels is not None and labels.shape == depth.shape else []
        source = "external"
    else:
        items = _items_from_colour(rgb, food, p)
        source = "colour"
    method = f"{source}+{p['orientation']}"
    if not items:
        if plate is None:
            return [], exclusion(tid, "no_food_no_plate", "no food item and no plate circle in the first image")
        items = [((plate[0], plate[1]), (plate[2], plate[2]), 0.0, None)]
        method = "plate"
    if plane is None and p["depth"] == "plane":
        return [], exclusion(tid, "no_table", "no valid depth to fit the table plane")

    fx, fy, cx, cy = (float(cam[c]) for c in ("fx", "fy", "cx", "cy"))
    h, w = depth.shape
    rows = []
    for (cu, cv_), (ew, eh), ang, contour in items:
        u, v = float(cu), float(cv_)
        use_pca = p["orientation"] == "pca" and contour is not None
        if use_pca:
            a_pca, u, v = vision.pca_angle(_mask_of(contour, rgb.shape))
        ui, vi = int(u), int(v)  # the reference's pixel for the depth look-up and back-projection
        if not (0 <= ui < w and 0 <= vi < h):
            continue
        if p["depth"] == "mean_valid":
            z = vision.mean_valid_depth(depth, ui, vi, int(p["depth_window"])) / 1000.0
        else:
            z = (plane[0] * ui + plane[1] * vi + plane[2]) / 1000.0
        if not np.isfinite(z) or z <= 0:
            continue
        size_w, size_h = ew * z / fx, eh * z / fy
        # a_pca is in [0, pi): the same +pi rule as the ellipse angle's
        rot = a_pca + np.pi if use_pca else vision.major_axis_angle(size_w, size_h, ang)
        food_depth = depth[vi, ui] / 1000.0
        T_cf = frames.make_transforms([(ui - cx) * z / fx, (vi - cy) * z / fy, z],
                                      Rotation.from_euler("x", np.pi) * Rotation.from_euler("z", -rot))[0]
        T_wf = T_wc @ T_cf
        R = Rotation.from_matrix(T_wf[:3, :3])
        rows.append({
            "trial_id": tid, "u": u, "v": v, "angle": float(rot),
            "x": T_wf[0, 3], "y": T_wf[1, 3], "z": T_wf[2, 3],
            **dict(zip(("qx", "qy", "qz", "qw"), R.as_quat())),
            **dict(zip(("rx", "ry", "rz"), frames.xyz_euler(R)[0])),
            "radius_major": max(size_w, size_h) / 2, "radius_minor": min(size_w, size_h) / 2,
            "height": (z - food_depth) / 2 if food_depth > 0 else np.nan, "method": method,
        })
    if not rows:
        return [], exclusion(tid, "no_food_depth", "no food item with a valid depth")
    # stable item numbering: by image position
    rows.sort(key=lambda r: (r["v"], r["u"]))
    for i, r in enumerate(rows):
        r["item"] = i
        r["is_target"] = False
    _mark_target(rows, tid, t)
    return rows, None


def _mark_target(rows, tid, t):
    seg, poses = t["segments"], t["smoothed_poses"]
    if seg.empty or poses.empty:
        return
    s = seg.iloc[0]
    pose = pd.DataFrame()
    if "pose_contact" in s and "i" in poses and pd.notna(s["pose_contact"]) and int(s["pose_contact"]) >= 0:
        pose = poses[poses["i"] == int(s["pose_contact"])]
    if pose.empty:
        t_contact = s["t_contact"] if "t_contact" in s else s["t_start"] + s["contact"]
        after = poses[poses["t"] > t_contact].sort_values("t")
        pose = after.iloc[:1] if len(after) else poses.sort_values("t").iloc[-1:]
    tip = pose[["x", "y", "z"]].to_numpy(float)[0]
    d = [np.linalg.norm(np.array([r["x"], r["y"], r["z"]]) - tip) for r in rows]
    rows[int(np.argmin(d))]["is_target"] = True


def run(tables: dict[str, pd.DataFrame], params: dict) -> dict[str, pd.DataFrame]:
    p = {**STAGE["params"], **(params or {})}
    images = tables["images"]
    names = ["images", "surfaces", "camera", "static_transforms", "trials", "segments", "smoothed_poses",
             "instance_masks"]
    rows, excl = [], []
    for tid in sorted(images["trial_id"].unique()) if len(images) else []:
        t = {n: _rows_of(tables.get(n), tid) for n in names}
        try:
            r, ex = food_frames_of_trial(tid, t, p)
        except (cv2.error, ValueError, KeyError, np.linalg.LinAlgError) as e:  # bad input never stops the run
            r, ex = [], exclusion(tid, "vision_error", f"{type(e).__name__}: {e}")
        rows += r
        if ex is not None:
            excl.append(ex)
    ff = pd.DataFrame(rows, columns=COLUMNS)
    if ff.empty:
        ff = ff.astype({"item": int, "is_target": bool})
    out = {"food_frames": ff}
    if excl:
        out["exclusions"] = pd.DataFrame(excl)
    return out
