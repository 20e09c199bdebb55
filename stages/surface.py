"""Surface: the plate circle, the table plane and the initial surface depth of each trial (extraction.md, "Surface
and plate").

From the trial's first RGB and first depth image: the plate is the largest Hough circle below row 60; the table is
the least-squares plane over the ring r..r+50 px around it (after a 6x6 open/close and 2-sigma outlier removal); the
surface depth is the first depth image clipped to that plane (zeros kept as "no reading"), then a 2x2 open/close.
A trial without a decodable first image, a plate circle or table depth is excluded (rules no_image, no_plate,
no_table) and has no surfaces row.

Deviation from the released script, on purpose: it fits the plane in the row-60-cropped image's coordinates but
evaluates it in full-image coordinates (a bias of 60 * b mm); here the plane is fitted and used in full-image pixels.
"""
from __future__ import annotations

import cv2
import numpy as np
import pandas as pd

from stages.common import vision
from stages.common.exclusions import exclusion
from stages.common.vision import first_image

_KEYS = ["hough_y_min", "hough_dp", "hough_min_dist", "hough_param1", "hough_param2", "hough_min_radius",
         "hough_max_radius", "table_buffer", "table_kernel", "table_iterations", "table_outlier_sigma",
         "surface_kernel", "surface_iterations"]

STAGE = {
    "name": "surface",
    "inputs": ["images", "camera"],
    "outputs": ["surfaces"],
    "params": {**{k: vision.VISION_DEFAULTS[k] for k in _KEYS},
               "image_path": "fast"},  # "fast" | "reference" (the reference's full-image morphology, for benchmarks)
    "per_trial": True,
    "trials_from": "images",
}

COLUMNS = ["trial_id", "plate_u", "plate_v", "plate_r", "plane_a", "plane_b", "plane_c", "surface_png", "plate_found"]


def surface_of_trial(tid: str, images: pd.DataFrame, p: dict):
    """(surfaces row, None) or (None, exclusion row)."""
    rgb_stamp, rgb = first_image(images, "rgb")
    depth_stamp, depth = first_image(images, "depth")
    if rgb is None or rgb.ndim != 3:
        return None, exclusion(tid, "no_image", "no decodable first RGB image", file="rgb")
    if depth is None or depth.ndim != 2 or depth.dtype != np.uint16:
        return None, exclusion(tid, "no_image", "no decodable first uint16 depth image", file="depth")
    if depth.shape != rgb.shape[:2]:
        return None, exclusion(tid, "image_size", "depth and colour images differ in size",
                               value=f"{depth.shape} vs {rgb.shape[:2]}")
    plate = vision.find_plate(cv2.cvtColor(rgb, cv2.COLOR_BGR2GRAY), p)
    if plate is None:
        return None, exclusion(tid, "no_plate", "no Hough circle of plate radius in the first image",
                               file=f"{rgb_stamp}_rgb",
                               threshold=f"r in [{p['hough_min_radius']}, {p['hough_max_radius']}] px")
    plane = vision.fit_table_plane(depth, plate, p, fast=p["image_path"] != "reference")
    if plane is None:
        return None, exclusion(tid, "no_table", "no valid depth in the ring around the plate",
                               file=f"{depth_stamp}_depth", value=str(plate))
    surf = vision.surface_depth(depth, plane, p)
    row = {"trial_id": tid, "plate_u": plate[0], "plate_v": plate[1], "plate_r": plate[2],
           "plane_a": plane[0], "plane_b": plane[1], "plane_c": plane[2],
           "surface_png": vision.encode_png(surf), "plate_found": True}
    return row, None


def run(tables: dict[str, pd.DataFrame], params: dict) -> dict[str, pd.DataFrame]:
    p = {**STAGE["params"], **(params or {})}
    images = tables["images"]
    rows, excl = [], []
    for tid, group in images.groupby("trial_id", sort=True):
        try:
            row, ex = surface_of_trial(tid, group, p)
        except (cv2.error, ValueError, KeyError, np.linalg.LinAlgError) as e:  # a corrupt image must not stop the run
            row, ex = None, exclusion(tid, "vision_error", f"{type(e).__name__}: {e}")
        if row is not None:
            rows.append(row)
        else:
            excl.append(ex)
    surfaces = pd.DataFrame(rows, columns=COLUMNS)
    if surfaces.empty:
        surfaces = surfaces.astype({"plate_u": int, "plate_v": int, "plate_r": int, "plate_found": bool})
    out = {"surfaces": surfaces}
    if excl:
        out["exclusions"] = pd.DataFrame(excl)
    return out
