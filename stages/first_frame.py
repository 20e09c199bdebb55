"""First frame: everything read from a trial's first RGB-D frame, in one pass (extraction.md, "Surface and plate",
"Food frame"). Each image is decoded once; the stages after this one work on numbers.

Surface (artifact `surfaces`): the plate is the largest Hough circle below row 60 (the released script's rule); the
table plane depth = a*u + b*v + c is fitted over the ring r..r+50 px around it:
- plane "ransac" (default): scikit-learn's RANSAC (3 mm residual, seeded) on the valid ring pixels, refined by least
  squares on its inliers, so a hand on the rim, the fork, tape or depth holes in the ring do not tilt it;
- plane "lsq": the released script's 6x6 open/close and 2-sigma outlier removal, then least squares.
The surface depth is the first depth image clipped to that plane (zeros kept as "no reading"), then a 2x2 open/close.
A trial without a plate circle or table depth gets an exclusion (no_plate, no_table) and no surfaces row.

Food items (artifact `food_items`, in the camera's optical frame; segment_food puts them in the world):
- segmentation "robust" (default; stages.common.vision.plate_items): inside the plate circle, pixels that are neither
  plate blue nor glare; regions reaching the circle's edge (a hand, tape, a utensil across the rim) are dropped, so
  nothing on the hand, fork, tape or napkin is reported; touching pieces are split by OpenCV's watershed from separate
  cores (a thin valley of "foodness" between them, else the distance transform of a clearly non-convex region);
  the released script's min-area-rectangle bounds and ellipse fit;
- segmentation "colour": the released script's colour pipeline (background removal: crop x >= 160, y >= 60, inpaint
  cable and glare, k-means k = 3, blue plate hull, paint outside blue; then inpaint glare, k-means k = 3, or 4 for
  broccoli and jello, blue out, Canny 100/300 edges removed, contours whose min-area rectangle is 500..50000 px^2,
  fitted ellipses with the centre in the image);
- masks "external": the optional input table `instance_masks` (trial_id, png: uint16 label image, 0 = background)
  replaces the segmentation; each label is one item (its largest outer contour, no area filter).
Each item, as the reference's get_food_origin_frames:
    (u, v) the ellipse centre, truncated to a pixel as the reference does for the depth look-up and back-projection;
    z (m) at that pixel from the table plane (depth "plane": never missing, so an item is never dropped for a hole in
      the depth around it), or seed 002's mean of the non-zero depth pixels in a (2 depth_window + 1)^2 window
      (depth "mean_valid"; with no reading there, the item's own valid pixels, else the plane);
    cam_x = (u - cx) z / fx, cam_y = (v - cy) z / fy, cam_z = z;
    angle: the ellipse angle if its (metric) width > height, else + 90 deg; below pi, + pi (toward the top of the
      image, where the participant sat). Orientation "pca" (seed 002) takes the major axis of the item mask's pixel
      covariance instead (and its centroid as (u, v)), with the same pi rule;
    radius_major / radius_minor = the ellipse half axes * z / f; height = (table depth at the centre - the median of
      the item's own valid depth pixels) / 2 (its mask eroded 2 px; NaN when it has none). image_path "reference"
      keeps the released script's height, (z - first depth at the centre pixel) / 2.
No item at all: the plate circle as one item (method "plate", the reference's fallback ellipse ((u, v), (r, r), 0)).
No item and no plate: excluded (no_food_no_plate). Without a plate the items use a plane fitted to the whole depth.
Items are numbered by image position (v, then u). image_path "reference" runs the released script's image steps as a
slow, exact transcription (colour segmentation, lsq plane), for agreement and speed checks.

Deviation from the released script, on purpose: it fits the table plane in the row-60-cropped image's coordinates but
evaluates it in full-image coordinates (a bias of 60 * b mm); here the plane is fitted and used in full-image pixels.
"""
from __future__ import annotations

import cv2
import numpy as np
import pandas as pd

from stages.common import vision
from stages.common.exclusions import exclusion, image_file, trial_file
from stages.common.tables import by_trial, frame
from stages.common.vision import first_image

STAGE = {
    "name": "first_frame",
    "inputs": ["images", "camera", "trials", "instance_masks"],  # instance_masks: empty without --masks
    "outputs": ["surfaces", "food_items"],
    "params": {
        **vision.VISION_DEFAULTS,
        "orientation": "ellipse",   # "ellipse" | "pca"
        "depth": "plane",           # "plane" | "mean_valid"
        "depth_window": 5,          # px, half-size of the mean_valid window
        "masks": "none",            # "none" | "external"
        # "robust" (plate-circle segmentation, clutter dropped, touching pieces split) | "colour" (the released
        # script's k-means colour pipeline)
        "segmentation": "robust",
        "plane": "ransac",          # "ransac" | "lsq" (the released script's open/close + 2-sigma least squares)
        # "fast" | "reference": the released script's image steps as a slow, exact transcription (colour
        # segmentation, lsq plane), for agreement and speed checks
        "image_path": "fast",
    },
    "fan_out_by": "trial_id",
    "partitioned": True,   # its tables grow with the trials: parts written by the workers
    "fan_out_from": "images",
}

SURFACE_COLUMNS = ["trial_id", "plate_u", "plate_v", "plate_r", "plane_a", "plane_b", "plane_c", "surface_png",
                   "plate_found"]
ITEM_COLUMNS = ["trial_id", "item", "u", "v", "angle", "cam_x", "cam_y", "cam_z", "radius_major", "radius_minor",
                "height", "method"]
OUTPUT_COLUMNS = {"surfaces": SURFACE_COLUMNS, "food_items": ITEM_COLUMNS}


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


def _surface(tid, rgb, depth, files, p):
    """(surfaces row or None, plate or None, plane or None, exclusion or None); files names the two images."""
    plate = vision.find_plate(cv2.cvtColor(rgb, cv2.COLOR_BGR2GRAY), p)
    if plate is None:
        return None, None, None, exclusion(
            tid, "no_plate", "no Hough circle of plate radius in the first image", file=files[0],
            threshold=f"r in [{p['hough_min_radius']}, {p['hough_max_radius']}] px")
    if _reference(p) or p["plane"] == "lsq":
        plane = vision.fit_table_plane(depth, plate, p, fast=not _reference(p))
    else:
        plane = vision.fit_table_plane_ransac(depth, plate, p)
    if plane is None:
        return None, plate, None, exclusion(tid, "no_table", "no valid depth in the ring around the plate",
                                            file=files[1], value=str(plate))
    row = {"trial_id": tid, "plate_u": plate[0], "plate_v": plate[1], "plate_r": plate[2],
           "plane_a": plane[0], "plane_b": plane[1], "plane_c": plane[2],
           "surface_png": vision.encode_png(vision.surface_depth(depth, plane, p)), "plate_found": True}
    return row, plate, plane, None


def _reference(p) -> bool:
    return p["image_path"] == "reference"


def _items(tid, rgb, food, masks, plate, p):
    """[((u, v), (w, h), angle_deg, contour or None)] and the method's source name."""
    if p["masks"] == "external":
        labels = vision.decode_png(masks.iloc[0]["png"], cv2.IMREAD_ANYDEPTH) if len(masks) else None
        ok = labels is not None and labels.shape == rgb.shape[:2]
        return (_items_from_labels(labels, rgb.shape) if ok else []), "external"
    if p["segmentation"] == "robust" and not _reference(p):
        return (vision.plate_items(rgb, plate, p) if plate is not None else []), "robust"
    hard = any(h in food for h in p["hard_foods"])
    k = int(p["food_k_hard"] if hard else p["food_k"])
    return vision.food_ellipses(rgb, k, p, fast=p["image_path"] != "reference"), "colour"


def _item_rows(tid, items, method, depth, plane, cam, p):
    fx, fy, cx, cy = (float(cam[c]) for c in ("fx", "fy", "cx", "cy"))
    h, w = depth.shape
    rows = []
    for (cu, cv_), (ew, eh), ang, contour in items:
        u, v = float(cu), float(cv_)
        use_pca = p["orientation"] == "pca" and contour is not None
        if use_pca:
            a_pca, u, v = vision.pca_angle(_mask_of(contour, depth.shape))
        ui, vi = int(u), int(v)  # the reference's pixel for the depth look-up and back-projection
        if not (0 <= ui < w and 0 <= vi < h):
            continue
        z_table = (plane[0] * ui + plane[1] * vi + plane[2]) / 1000.0 if plane is not None else float("nan")
        z = z_table
        if p["depth"] == "mean_valid":
            z = vision.mean_valid_depth(depth, ui, vi, int(p["depth_window"])) / 1000.0
            if not np.isfinite(z) and contour is not None:   # no reading around the centre: the item's own pixels
                z = z_table - 2 * vision.item_height(depth, contour, z_table * 1000.0, p)
            if not np.isfinite(z):
                z = z_table
        if not np.isfinite(z) or z <= 0:
            continue
        size_w, size_h = ew * z / fx, eh * z / fy
        # a_pca is in [0, pi): the same +pi rule as the ellipse angle's
        rot = a_pca + np.pi if use_pca else vision.major_axis_angle(size_w, size_h, ang)
        if contour is not None and not _reference(p) and np.isfinite(z_table):
            height = vision.item_height(depth, contour, z_table * 1000.0, p)   # from the item's own valid pixels
        else:   # the released script's: half of (plane - depth at the centre pixel)
            food_depth = depth[vi, ui] / 1000.0
            height = (z - food_depth) / 2 if food_depth > 0 else np.nan
        rows.append({"trial_id": tid, "u": u, "v": v, "angle": float(rot),
                     "cam_x": (ui - cx) * z / fx, "cam_y": (vi - cy) * z / fy, "cam_z": z,
                     "radius_major": max(size_w, size_h) / 2, "radius_minor": min(size_w, size_h) / 2,
                     "height": height, "method": method})
    rows.sort(key=lambda r: (r["v"], r["u"]))  # stable item numbering: by image position
    for i, r in enumerate(rows):
        r["item"] = i
    return rows


def first_frame_of_trial(tid, images, camera, trials, masks, p):
    """(surfaces row or None, item rows, exclusions) for one trial."""
    rgb_stamp, rgb = first_image(images, "rgb")
    depth_stamp, depth = first_image(images, "depth")
    trial = trials.iloc[0] if len(trials) else None
    files = (image_file(trial, "rgb", rgb_stamp), image_file(trial, "depth", depth_stamp))  # what a row names
    if rgb is None or rgb.ndim != 3:
        return None, [], [exclusion(tid, "no_image", "no decodable first RGB image", file=files[0])]
    if depth is None or depth.ndim != 2 or depth.dtype != np.uint16:
        return None, [], [exclusion(tid, "no_image", "no decodable first uint16 depth image", file=files[1])]
    if depth.shape != rgb.shape[:2]:
        return None, [], [exclusion(tid, "image_size", "depth and colour images differ in size", file=files[1],
                                    value=f"{depth.shape} vs {rgb.shape[:2]}")]
    excl = []
    surface, plate, plane, ex = _surface(tid, rgb, depth, files, p)
    if ex is not None:
        excl.append(ex)
    if camera.empty:
        return surface, [], excl + [exclusion(tid, "no_camera", "no camera intrinsics", file=trial_file(trial))]
    food = " ".join(str(trials.iloc[0].get(c, "")) for c in ("food", "food_raw")) if len(trials) else ""
    items, source = _items(tid, rgb, food, masks, plate, p)
    method = f"{source}+{p['orientation']}"
    if not items:
        if plate is None:
            return surface, [], excl + [exclusion(tid, "no_food_no_plate",
                                                  "no food item and no plate circle in the first image",
                                                  file=files[0])]
        items, method = [((plate[0], plate[1]), (plate[2], plate[2]), 0.0, None)], "plate"
    if plane is None:
        plane = (vision.fit_table_plane(depth, None, p) if _reference(p) or p["plane"] == "lsq"
                 else vision.fit_table_plane_ransac(depth, None, p))
    if plane is None and p["depth"] == "plane":
        return surface, [], excl + [exclusion(tid, "no_table", "no valid depth to fit the table plane",
                                              file=files[1])]
    rows = _item_rows(tid, items, method, depth, plane, camera.iloc[0], p)
    if not rows:
        excl.append(exclusion(tid, "no_food_depth", "no food item with a valid depth", file=files[1]))
    return surface, rows, excl


def run(tables: dict[str, pd.DataFrame], params: dict) -> dict[str, pd.DataFrame]:
    p = params
    vision.single_threaded()  # k-means draws from thread-local RNGs: the thread count must not vary
    parts = {n: by_trial(tables.get(n)) for n in ("images", "camera", "trials", "instance_masks")}
    none = pd.DataFrame()
    surfaces, items, excl = [], [], []
    for tid in sorted(parts["images"]):
        t = {n: parts[n].get(tid, tables.get(n, none).iloc[:0]) for n in parts}
        try:
            s, r, ex = first_frame_of_trial(tid, t["images"], t["camera"], t["trials"], t["instance_masks"], p)
        except (cv2.error, ValueError, KeyError, np.linalg.LinAlgError) as e:  # a corrupt image must not stop the run
            trial = t["trials"].iloc[0] if len(t["trials"]) else None
            s, r, ex = None, [], [exclusion(tid, "vision_error", f"{type(e).__name__}: {e}", file=trial_file(trial))]
        if s is not None:
            surfaces.append(s)
        items += r
        excl += ex[:1]  # one row per trial: the first cause (a failed table fit would otherwise be reported twice)
    out = {"surfaces": frame(surfaces, SURFACE_COLUMNS), "food_items": frame(items, ITEM_COLUMNS)}
    if out["surfaces"].empty:
        out["surfaces"] = out["surfaces"].astype({"plate_u": int, "plate_v": int, "plate_r": int, "plate_found": bool})
    if out["food_items"].empty:
        out["food_items"] = out["food_items"].astype({"item": int})
    if excl:
        out["exclusions"] = pd.DataFrame(excl)
    return out
