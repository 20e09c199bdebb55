"""Image helpers for the plate/table/food stages (the released extraction script's plate and food-frame rules).

The rules and numbers are the paper's released extraction script's. The image work is done differently so that
it costs a small fraction of the reference's (which spends ~1.4 s per trial in four full-image Telea inpaints and
10-attempt k-means over every pixel, twice):

- inpainting (cable, glare, the plate-border band) runs on a downscaled copy of the mask's bounding box and is
  pasted back only into the masked pixels, whose exact values matter only for which colour cluster they fall in;
  the border band is redone finer only where food or glare is within its reach (elsewhere it is blue on both sides);
- k-means is fitted on a regular pixel subsample, then every pixel takes its nearest centre;
- the table-ring morphology runs on the ring's bounding box (exact: everything outside the ring is zero).

`fast=False` selects a straightforward transcription of the reference's image steps (full-image Telea inpaint,
10-attempt k-means on every pixel); it exists only to measure agreement and speed (tests, benchmarks).
Colours: images are OpenCV BGR; the documented thresholds are RGB and are reversed here.
"""
from __future__ import annotations

import cv2
import numpy as np

# One OpenCV thread: k-means draws from thread-local RNGs, so a different thread count (a dask.distributed worker
# sets OMP_NUM_THREADS=1, a local process does not) would change results. Parallelism comes from the per-trial fan-out.
def single_threaded() -> None:
    """Called by the image stages when they run (not at import): one OpenCV thread for this process."""
    if cv2.getNumThreads() != 1:
        cv2.setNumThreads(1)

# Documented defaults (RGB where colours); every stage exposes them as params.
VISION_DEFAULTS = {
    # plate circle (cv2.HoughCircles, HOUGH_GRADIENT, on the grey first image)
    "hough_y_min": 60,           # px: the plate is searched below this image row (the rows above are cut off)
    "hough_dp": 1.5,             # HoughCircles dp: inverse ratio of the accumulator's resolution to the image's
    "hough_min_dist": 100,       # px, smallest distance between two circle centres
    "hough_param1": 100,         # HoughCircles param1: the upper threshold of its Canny edge detector
    "hough_param2": 70,          # HoughCircles param2: accumulator threshold for a centre (smaller: more circles)
    "hough_min_radius": 103,     # px, smallest plate radius (no circle in range: no_plate)
    "hough_max_radius": 140,     # px, largest plate radius
    # table plane
    "table_buffer": 50,          # px, width of the ring r..r+table_buffer around the plate that the plane is fit on
    "table_kernel": 6,           # px, square kernel of the ring's open/close (plane "lsq")
    "table_iterations": 3,       # iterations of the ring's open and of its close (plane "lsq")
    "table_outlier_sigma": 2.0,  # ring depths more than this many std devs from the ring mean dropped (plane "lsq")
    "surface_kernel": 2,         # px, square kernel of the open/close of the surface depth (clipped to the plane)
    "surface_iterations": 2,     # iterations of the surface depth's open and of its close
    # background removal (segmentation "colour")
    "crop_x_min": 160,           # px: the colour pipeline crops the image to columns x >= this
    "crop_y_min": 60,            # px: the colour pipeline crops the image to rows y >= this
    "cable_lo": [0, 0, 0],       # RGB 0-255, lowest colour of a cable pixel (inpainted before clustering)
    "cable_hi": [100, 100, 100],  # RGB 0-255, highest colour of a cable pixel
    "glare_lo": [2, 110, 185],   # RGB 0-255, lowest colour of a glare pixel (inpainted; never food in "robust")
    "glare_hi": [255, 255, 255],  # RGB 0-255, highest colour of a glare pixel
    "background_k": 3,           # k-means colour clusters for removing the background
    "blue_ratio": 1.75,          # plate blue: B > min_blue and B > blue_ratio * R and * G (colours 0-255)
    "min_blue": 85,              # plate blue: the B (0-255) it must exceed
    "min_blue_proportion": 0.5,  # share of a blue region's hull outline that must be blue for it to be the plate
    "inpaint_radius": 3,         # px, Telea inpaint radius for cable and glare
    "border_band": 20,           # px, thickness of the band along the painted plate border inpainted to smooth it
    # food items (segmentation "colour"; the area range also "robust")
    "food_k": 3,                 # k-means colour clusters for the food segmentation
    "food_k_hard": 4,            # k-means colour clusters for the food segmentation of a hard_foods food
    "hard_foods": ["broc", "jello"],  # a trial whose food name contains one of these uses food_k_hard
    "canny_low": 100,            # Canny lower hysteresis threshold of the edges cut out of the food mask
    "canny_high": 300,           # Canny upper hysteresis threshold
    "edge_dilate": 2,            # px, square kernel the Canny edges are dilated by (0: not dilated)
    "min_area": 500,             # px^2, smallest min-area-rectangle area of a food item
    "max_area": 50000,           # px^2, largest min-area-rectangle area of a food item
    # cost controls (fast path)
    "inpaint_scale": 4,          # the fast inpaint runs on a copy downscaled by this factor
    "band_fine_scale": 3,        # the border band near food or glare is re-inpainted on a copy downscaled by this
    "kmeans_stride": 6,          # the fast k-means is fitted on every this-th pixel in both directions
    "kmeans_attempts": 3,        # k-means attempts on the fast path (the reference's path: 10)
    "kmeans_max_iter": 10,       # k-means stops after this many iterations (or at kmeans_eps)
    "kmeans_eps": 1.0,           # k-means stops when its centres move less than this (colour levels)
    "seed": 0,                   # seed of the k-means (OpenCV's RNG) and of the RANSAC table plane
    # robust table plane (RANSAC over the ring around the plate: hands, the fork, tape and holes are outliers)
    "ransac_threshold": 3.0,     # mm of depth residual within which a ring pixel is an inlier (plane "ransac")
    "ransac_trials": 100,        # most RANSAC trials (fewer once the 0.99 stop probability is reached)
    "ransac_points": 2000,       # RANSAC runs on every (n // this)-th of the n valid ring pixels: about this many
    # robust food segmentation (inside the plate circle: not plate blue, not glare; clutter reaching the rim dropped;
    # touching pieces split by a distance transform + watershed)
    "plate_margin": 3,           # px the plate region (the convex hull of its blue) is eroded by
    "plate_reach": 20,           # px beyond the Hough radius searched for the plate's blue region
    "item_blue_ratio": 1.4,      # not food: B > item_min_blue and B > item_blue_ratio * R and * G (colours 0-255)
    "item_min_blue": 60,         # not food: the B (0-255) it must exceed
    "item_open": 3,              # px, square kernel of the open that removes speckle from the food mask (<= 1: none)
    "rim_touch_px": 6,           # a region with this many px on the plate region's edge lies across the rim: dropped
    "split_solidity": 0.93,      # a region less solid (area / hull area) is split at its distance-transform cores
    "split_levels": [0.5, 0.6, 0.7],  # core thresholds tried in order, as fractions of the distance transform's max
    "split_min_marker": 12,      # px, smallest core that counts as a separate piece
    "height_erode": 2,           # px the item mask is eroded by before its median depth gives the item's height
    "valley_kernel": 7,          # px, elliptical kernel of the black top-hat that finds valleys of max(R, G) - B
    "valley_depth": 20.0,        # colour levels of that top-hat above which a pixel is in a valley (not a core)
    "core_dist": 3.0,            # px: colour-core pixels lie at least this far from a valley or the food mask's edge
    "core_share": 0.08,          # a colour core counts from max(split_min_marker, this * the region's area) px
}


def decode_png(data, flags=cv2.IMREAD_UNCHANGED):
    """Decoded image or None (missing / undecodable bytes never raise)."""
    if data is None or len(data) == 0:
        return None
    try:
        img = cv2.imdecode(np.frombuffer(bytes(data), np.uint8), flags)
    except cv2.error:
        return None
    return img


def first_image(images, kind: str):
    """(stamp, decoded array) of the first (smallest stamp) image of a kind with pixels in an `images` table of one
    trial, or (None, None)."""
    if images is None or images.empty or not {"kind", "encoded", "stamp"} <= set(images.columns):
        return None, None
    png = images["encoded"].to_numpy()
    ok = (images["kind"].to_numpy() == kind) & np.array([isinstance(b, (bytes, bytearray)) and len(b) > 0 for b in png], bool)
    if not ok.any():
        return None, None
    stamps = images["stamp"].to_numpy()
    i = np.flatnonzero(ok)[np.argmin(stamps[ok])]
    flags = cv2.IMREAD_COLOR if kind == "rgb" else cv2.IMREAD_ANYDEPTH
    return stamps[i], decode_png(png[i], flags)


# Fast lossless PNG: light deflate, no per-row filter search (OpenCV's adaptive filtering costs ~6x the time here).
_PNG_FAST = [cv2.IMWRITE_PNG_COMPRESSION, 1] + (
    [cv2.IMWRITE_PNG_FILTER, cv2.IMWRITE_PNG_FILTER_NONE] if hasattr(cv2, "IMWRITE_PNG_FILTER") else [])


def encode_png(img) -> bytes:
    ok, buf = cv2.imencode(".png", img, _PNG_FAST)
    if not ok:
        raise ValueError("PNG encoding failed")
    return buf.tobytes()


def _bgr(rgb) -> np.ndarray:
    return np.asarray(rgb, dtype=np.uint8)[::-1].copy()


# ---------------------------------------------------------------------------------------------------- plate, table


def find_plate(gray: np.ndarray, p: dict):
    """Largest Hough circle below row hough_y_min: (u, v, r) in full-image pixels, or None."""
    y0 = int(p["hough_y_min"])
    circles = cv2.HoughCircles(
        np.ascontiguousarray(gray[y0:]), cv2.HOUGH_GRADIENT, p["hough_dp"], p["hough_min_dist"],
        param1=p["hough_param1"], param2=p["hough_param2"],
        minRadius=int(p["hough_min_radius"]), maxRadius=int(p["hough_max_radius"]))
    if circles is None or len(circles[0]) == 0:
        return None
    c = np.round(circles[0]).astype(int)
    best = c[np.argmax(c[:, 2])]  # first of the largest, as the reference's strict '>' scan
    return int(best[0]), int(best[1]) + y0, int(best[2])


def fit_table_plane(depth: np.ndarray, plate, p: dict, fast: bool = True):
    """Least-squares plane depth = a*u + b*v + c (mm, full-image pixels) over the ring r..r+buffer around the plate.

    The ring is cleaned with a k x k open then close (iterations each) and depths more than sigma standard
    deviations from the ring mean are dropped. The morphology runs on the ring's bounding box only (fast) or, as the
    reference, on the whole float image below row hough_y_min (the results are identical).
    With plate None the whole valid depth image is used (a fallback for trials without a plate).
    Returns (a, b, c) or None when no depth survives.
    """
    h, w = depth.shape
    if plate is None:
        vs, us = np.nonzero(depth)
        d = depth[vs, us].astype(float)
    else:
        u0, v0, r = plate
        outer = int(r + p["table_buffer"])
        pad = outer + 2 + int(p["table_kernel"]) * int(p["table_iterations"]) * 2
        x0, x1 = max(0, u0 - pad), min(w, u0 + pad + 1)
        y0, y1 = max(int(p["hough_y_min"]), v0 - pad), min(h, v0 + pad + 1)
        if not fast:
            x0, x1, y0, y1 = 0, w, int(p["hough_y_min"]), h
        if x1 <= x0 or y1 <= y0:
            return None
        ring = np.zeros((y1 - y0, x1 - x0), np.uint8)
        cv2.circle(ring, (u0 - x0, v0 - y0), outer, 1, -1)
        cv2.circle(ring, (u0 - x0, v0 - y0), int(r), 0, -1)
        sub = depth[y0:y1, x0:x1] * ring  # uint16: min/max morphology is exact on integers
        if not fast:
            sub = sub.astype(float)
        k = np.ones((int(p["table_kernel"]),) * 2, np.uint8)
        it = int(p["table_iterations"])
        sub = cv2.morphologyEx(sub, cv2.MORPH_OPEN, k, iterations=it)
        sub = cv2.morphologyEx(sub, cv2.MORPH_CLOSE, k, iterations=it)
        vs, us = np.nonzero(sub)
        d = sub[vs, us].astype(float)
        vs, us = vs + y0, us + x0
    if d.size < 3:
        return None
    keep = np.abs(d - d.mean()) <= p["table_outlier_sigma"] * d.std()
    if keep.sum() < 3:
        return None
    # least squares through the normal equations, in centred pixels (well conditioned; an SVD of the whole ring's
    # n x 3 matrix costs 20x more for the same plane). Plain sums, not BLAS dot products: a multi-threaded BLAS
    # spins its threads against the per-trial worker processes.
    u, v, z = us[keep].astype(float), vs[keep].astype(float), d[keep]
    mu, mv, mz = u.mean(), v.mean(), z.mean()
    u, v, z = u - mu, v - mv, z - mz
    uu, uv, vv = (u * u).sum(), (u * v).sum(), (v * v).sum()
    a, b = np.linalg.solve([[uu, uv], [uv, vv]], [(u * z).sum(), (v * z).sum()])
    return float(a), float(b), float(mz - a * mu - b * mv)


def _lsq_plane(u, v, z):
    # least squares through the normal equations in centred pixels (plain sums: see fit_table_plane)
    mu, mv, mz = u.mean(), v.mean(), z.mean()
    u, v, z = u - mu, v - mv, z - mz
    uu, uv, vv = (u * u).sum(), (u * v).sum(), (v * v).sum()
    a, b = np.linalg.solve([[uu, uv], [uv, vv]], [(u * z).sum(), (v * z).sum()])
    return float(a), float(b), float(mz - a * mu - b * mv)


def ransac_line_fit(X: np.ndarray, y: np.ndarray, threshold: float, max_trials: int, seed: int):
    """(coef, intercept): exactly what scikit-learn's RANSACRegressor(LinearRegression(), min_samples=n_features + 1,
    residual_threshold=threshold, max_trials=max_trials, random_state=seed).fit(X, y).estimator_ holds, without its
    per-iteration input validation (which is most of its cost on a few thousand points).

    The same steps on the same arrays, so the same bits: the same subsets (sklearn's sample_without_replacement from
    a RandomState(seed)), each fitted as LinearRegression does (centred, scipy.linalg.lstsq with cond 1e-6), the same
    prediction X @ coef + intercept and absolute residuals, the same best-set rules (more inliers; on a tie, the R^2
    on the inliers, by sklearn's r2_score, computed only when a tie needs it) and the dynamic trial count for a 0.99
    stop probability, then the same final fit on the best inliers. tests/test_first_frame.py compares it with
    RANSACRegressor. Raises ValueError when no subset has an inlier (as RANSACRegressor)."""
    from scipy import linalg
    from sklearn.metrics import r2_score
    from sklearn.utils import check_random_state
    from sklearn.utils.random import sample_without_replacement

    X = np.asarray(X, dtype=np.float64)
    y = np.asarray(y, dtype=np.float64)
    if not np.isfinite(y).all():   # RANSACRegressor's input check
        raise ValueError("Input y contains NaN or infinity.")
    n_samples, min_samples = X.shape[0], X.shape[1] + 1
    if min_samples > n_samples:
        raise ValueError(f"`min_samples` may not be larger than number of samples: n_samples = {n_samples}.")
    rng = check_random_state(seed)

    def fit(Xs, ys):   # LinearRegression(fit_intercept=True).fit, as its _preprocess_data and lstsq do it
        x_off = np.mean(Xs, axis=0)
        y_off = np.mean(ys, axis=0)
        coef = linalg.lstsq(Xs - x_off, ys - y_off, cond=1e-6)[0]
        coef = np.ravel(coef)
        return coef, y_off - x_off @ coef

    def score(fitted, idx):   # RegressorMixin.score on the inliers
        coef, icpt = fitted
        Xi = X[idx]
        return r2_score(y[idx], Xi @ coef + icpt)

    eps = np.spacing(1)
    n_best, best, best_idx, best_score = 1, None, None, None   # best_score computed lazily (only ties need it)
    trials, limit = 0, max_trials
    sample_idxs = np.arange(n_samples)
    while trials < limit:
        trials += 1
        subset = sample_without_replacement(n_samples, min_samples, random_state=rng)
        fitted = fit(X[subset], y[subset])
        inliers = np.abs(y - (X @ fitted[0] + fitted[1])) <= threshold
        n_in = np.sum(inliers)
        if n_in < n_best:
            continue
        idx = sample_idxs[inliers]
        if n_in == n_best and best is not None:
            if best_score is None:
                best_score = score(best, best_idx)
            s_new = score(fitted, idx)
            if s_new < best_score:
                continue
            best_score = s_new
        else:
            best_score = None
        n_best, best, best_idx = n_in, fitted, idx
        ratio = n_best / float(n_samples)
        nom, denom = max(eps, 1 - 0.99), max(eps, 1 - ratio ** min_samples)
        dyn = 0 if nom == 1 else (float("inf") if denom == 1 else abs(float(np.ceil(np.log(nom) / np.log(denom)))))
        limit = min(limit, dyn)
    if best is None:
        raise ValueError("RANSAC could not find a valid consensus set.")
    return fit(X[best_idx], y[best_idx])


def fit_table_plane_ransac(depth: np.ndarray, plate, p: dict):
    """Table plane depth = a*u + b*v + c (mm, full-image pixels) robust to occluders and holes: scikit-learn's RANSAC
    (residual ransac_threshold mm, seeded; as ransac_line_fit computes it) on an even subsample of the valid ring
    r..r+buffer around the plate (the whole valid image without a plate), then least squares over every ring pixel
    within the threshold of it. Returns (a, b, c) or None with fewer than 3 valid pixels or no consensus."""
    h, w = depth.shape
    if plate is None:
        m = depth > 0
        y0, x0 = 0, 0
    else:
        u0, v0, r = plate
        outer = int(r + p["table_buffer"])
        x0, x1 = max(0, u0 - outer), min(w, u0 + outer + 1)
        y0, y1 = max(0, v0 - outer), min(h, v0 + outer + 1)
        if x1 <= x0 or y1 <= y0:
            return None
        ring = np.zeros((y1 - y0, x1 - x0), np.uint8)
        cv2.circle(ring, (u0 - x0, v0 - y0), outer, 1, -1)
        cv2.circle(ring, (u0 - x0, v0 - y0), int(r), 0, -1)
        m = (ring > 0) & (depth[y0:y1, x0:x1] > 0)
    vs, us = np.nonzero(m)
    if vs.size < 3:
        return None
    z = depth[y0:, x0:][vs, us].astype(float)
    us, vs = us + x0, vs + y0
    step = max(1, vs.size // int(p["ransac_points"]))
    X = np.column_stack([us[::step], vs[::step]]).astype(float)
    if len(X) < 3:
        return None
    thr = float(p["ransac_threshold"])
    try:
        (a, b), c = ransac_line_fit(X, z[::step], thr, int(p["ransac_trials"]), int(p["seed"]))
    except ValueError:   # no consensus set
        return None
    res = a * us   # |a u + b v + c - z| in place, in that order (the same numbers as the one expression)
    res += b * vs
    res += c
    res -= z
    inl = np.abs(res, out=res) <= thr
    if inl.sum() < 3:
        return None
    return _lsq_plane(us[inl].astype(float), vs[inl].astype(float), z[inl])


def plate_items(bgr: np.ndarray, plate, p: dict) -> list:
    """Food items on the plate, robust to clutter: [((u, v), (w, h), angle_deg, contour)].

    On the plate (the convex hull of its blue region near the Hough circle, less plate_margin px), a pixel is food when
    it is neither plate blue (B > item_min_blue, B > item_blue_ratio * R and * G) nor glare; a small open removes
    speckle. A connected region reaching the plate's edge over rim_touch_px pixels or more is something lying across
    the rim (a hand, tape, a utensil) and is dropped.
    A region that is clearly not convex (solidity below split_solidity) is split where its distance transform has
    separate cores (the first of split_levels x its maximum that gives two or more cores of split_min_marker px),
    by OpenCV's watershed on the colour image from those cores. Items keep the released script's min-area-rectangle
    bounds (min_area..max_area px^2) and its ellipse fit.
    """
    h, w = bgr.shape[:2]
    u0, v0, r = plate
    # the plate region: the convex hull of the plate's own blue (the released script's rule, B > min_blue and
    # > blue_ratio x R and G) near the Hough circle, which follows the plate even where the circle is a few px off;
    # the Hough disk when no blue region is found
    reach = int(r) + int(p["plate_reach"])
    x0, x1, y0, y1 = max(0, u0 - reach), min(w, u0 + reach + 1), max(0, v0 - reach), min(h, v0 + reach + 1)
    if x1 - x0 < 3 or y1 - y0 < 3:
        return []
    sub = bgr[y0:y1, x0:x1]
    disk = np.zeros(sub.shape[:2], np.uint8)
    cv2.circle(disk, (u0 - x0, v0 - y0), reach, 255, -1)
    plate_blue = cv2.bitwise_and(simple_blue(sub, p), disk)
    nb, lb, sb, _ = cv2.connectedComponentsWithStats(plate_blue, connectivity=8)
    region = np.zeros_like(disk)
    if nb > 1 and sb[1:, cv2.CC_STAT_AREA].max() > 0.25 * np.pi * r * r:
        big = 1 + int(np.argmax(sb[1:, cv2.CC_STAT_AREA]))
        cs, _ = cv2.findContours((lb == big).astype(np.uint8), cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_SIMPLE)
        cv2.fillConvexPoly(region, cv2.convexHull(max(cs, key=cv2.contourArea)), 255)
    else:
        cv2.circle(region, (u0 - x0, v0 - y0), int(r), 255, -1)
    m = int(p["plate_margin"])
    if m > 0:
        region = cv2.erode(region, cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * m + 1, 2 * m + 1)))
    k = float(p["item_blue_ratio"])
    M = np.float32([[1, 0, 0, -float(p["item_min_blue"])], [1, 0, -k, 0], [1, -k, 0, 0]])
    blue = cv2.inRange(cv2.transform(sub.astype(np.float32), M), (1e-6,) * 3, (np.inf,) * 3)
    glare = cv2.inRange(sub, _bgr(p["glare_lo"]), _bgr(p["glare_hi"]))
    food = cv2.bitwise_and(region, cv2.bitwise_not(cv2.bitwise_or(blue, glare)))
    o = int(p["item_open"])
    if o > 1:
        food = cv2.morphologyEx(food, cv2.MORPH_OPEN, np.ones((o, o), np.uint8))
    edge = cv2.subtract(region, cv2.erode(region, np.ones((3, 3), np.uint8)))   # the region's 1-2 px border
    n, lab, stats, _ = cv2.connectedComponentsWithStats(food, connectivity=8)
    touch = np.bincount(lab[edge > 0], minlength=n)
    # cores: food pixels off any narrow valley of "foodness" (max(R, G) - B): the blend of plate and food in a thin
    # gap between two pieces is such a valley (a black top-hat of the score), so pieces merged across it keep
    # separate cores
    f32 = sub.astype(np.float32)
    score = cv2.max(f32[..., 1], f32[..., 2]) - f32[..., 0]
    kv = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (int(p["valley_kernel"]),) * 2)
    valley = cv2.morphologyEx(score, cv2.MORPH_BLACKHAT, kv) > float(p["valley_depth"])
    core = cv2.bitwise_and(food, np.where(valley, 0, 255).astype(np.uint8))
    # and at least core_dist px inside: a neck narrower than 2 core_dist where the valley is broken does not join them
    core = np.where(cv2.distanceTransform(core, cv2.DIST_L2, 3) >= float(p["core_dist"]), 255, 0).astype(np.uint8)
    out = []
    for i in range(1, n):
        if touch[i] >= int(p["rim_touch_px"]):
            continue
        bx, by, bw, bh, area = stats[i]
        comp = (lab[by:by + bh, bx:bx + bw] == i).astype(np.uint8)
        for part in _split(comp, sub[by:by + bh, bx:bx + bw], core[by:by + bh, bx:bx + bw], area, p):
            cs, _ = cv2.findContours(part, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)
            if not cs:
                continue
            c = max(cs, key=cv2.contourArea) + np.array([x0 + bx, y0 + by], np.int32)
            (_, _), (rw, rh), _ = cv2.minAreaRect(c)
            if not (p["min_area"] <= rw * rh <= p["max_area"]):
                continue
            e = ellipse_of(c, bgr.shape)
            if e is not None:
                out.append((*e, c))
    return out


def _watershed(comp: np.ndarray, bgr: np.ndarray, cores: list) -> list:
    """Split a region (0/1 mask in its box) by OpenCV's watershed on the colour image from the given core masks."""
    pad = 2
    comp_p = cv2.copyMakeBorder(comp, pad, pad, pad, pad, cv2.BORDER_CONSTANT, value=0)
    markers = np.zeros(comp_p.shape, np.int32)
    for m_id, m in enumerate(cores, start=1):
        markers[pad:-pad, pad:-pad][m] = m_id
    markers[comp_p == 0] = len(cores) + 1          # the background is its own basin
    img = cv2.copyMakeBorder(np.ascontiguousarray(bgr), pad, pad, pad, pad, cv2.BORDER_REPLICATE)
    cv2.watershed(img, markers)
    parts = [((markers == m_id) & (comp_p > 0)).astype(np.uint8)[pad:-pad, pad:-pad] for m_id in range(1, len(cores) + 1)]
    return [q for q in parts if q.any()]


def _split(comp: np.ndarray, bgr: np.ndarray, core: np.ndarray, area: int, p: dict) -> list:
    """One region's parts (uint8 0/1 masks in its box): itself, or its watershed split from separate cores: first the
    colour cores (clearly-food pixels), else, for a clearly non-convex region, the distance transform's cores."""
    n, lab, stats, _ = cv2.connectedComponentsWithStats(core & comp, connectivity=8)
    need = max(int(p["split_min_marker"]), float(p["core_share"]) * area)
    big = [lab == j for j in range(1, n) if stats[j, cv2.CC_STAT_AREA] >= need]
    if len(big) >= 2:
        return _watershed(comp, bgr, big)
    cs, _ = cv2.findContours(comp, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)
    if not cs:
        return []
    c = max(cs, key=cv2.contourArea)
    hull = cv2.contourArea(cv2.convexHull(c))
    if hull <= 0 or cv2.contourArea(c) / hull >= float(p["split_solidity"]):
        return [comp]
    dist = cv2.distanceTransform(comp, cv2.DIST_L2, 5)
    for level in p["split_levels"]:
        cores = (dist >= float(level) * dist.max()).astype(np.uint8)
        n, lab, stats, _ = cv2.connectedComponentsWithStats(cores, connectivity=8)
        big = [lab == j for j in range(1, n) if stats[j, cv2.CC_STAT_AREA] >= int(p["split_min_marker"])]
        if len(big) >= 2:
            return _watershed(comp, bgr, big)
    return [comp]


def item_height(depth: np.ndarray, contour, z_table_mm: float, p: dict) -> float:
    """(table depth - the item's top) / 2 in m, the top being the median of the item's own valid depth pixels (mask
    eroded by height_erode px, so its blurred edge is left out); NaN when the item has no valid depth pixel."""
    x, y, bw, bh = cv2.boundingRect(contour)
    m = np.zeros((bh, bw), np.uint8)
    cv2.drawContours(m, [contour - np.array([x, y], np.int32)], 0, 1, -1)
    e = int(p["height_erode"])
    if e > 0:
        er = cv2.erode(m, np.ones((2 * e + 1, 2 * e + 1), np.uint8))
        m = er if er.any() else m
    d = depth[y:y + bh, x:x + bw][m > 0]
    d = d[d > 0]
    if d.size == 0:
        return float("nan")
    return float((z_table_mm - np.median(d)) / 2000.0)


def plane_image(plane, shape, dtype=np.float64) -> np.ndarray:
    a, b, c = plane
    h, w = shape
    return np.add.outer(b * np.arange(h, dtype=dtype) + dtype(c), a * np.arange(w, dtype=dtype))


def surface_depth(depth: np.ndarray, plane, p: dict) -> np.ndarray:
    """Depth with everything deeper than the table clipped to it, zeros kept as no reading, then a small open/close."""
    table = plane_image(plane, depth.shape, np.float32)
    table = np.clip(table, 0, 65535, out=table).astype(np.uint16)   # in place: the same values, one image less
    out = np.minimum(depth, table)
    out[depth == 0] = 0
    k = np.ones((int(p["surface_kernel"]),) * 2, np.uint8)
    it = int(p["surface_iterations"])
    out = cv2.morphologyEx(out, cv2.MORPH_OPEN, k, iterations=it)
    return cv2.morphologyEx(out, cv2.MORPH_CLOSE, k, iterations=it)


# ---------------------------------------------------------------------------------------------------- colour steps


def fill_masked(img: np.ndarray, mask: np.ndarray, radius: float, p: dict, fast: bool = True,
                scale: int | None = None, majority: bool = False) -> np.ndarray:
    """Telea-inpaint the masked pixels. Fast: on a downscaled copy of the mask's bounding box, pasted back into the
    masked pixels only. A small pixel is unknown when any of its pixels is masked (cable, glare: their colour must
    not leak), or with majority when most are (the border band: its neighbours' colours are what it is made of)."""
    if cv2.countNonZero(mask) == 0:
        return img
    if not fast:
        return cv2.inpaint(img, mask, radius, cv2.INPAINT_TELEA)
    s = int(p["inpaint_scale"] if scale is None else scale)
    h, w = mask.shape
    bx, by, bw, bh = cv2.boundingRect(mask)
    m = int(radius) + 2 * s  # the inpaint reads this far around the mask
    y0, y1, x0, x1 = max(0, by - m), min(h, by + bh + m), max(0, bx - m), min(w, bx + bw + m)
    sub, msub = img[y0:y1, x0:x1], mask[y0:y1, x0:x1]
    sh, sw = max(1, (y1 - y0) // s), max(1, (x1 - x0) // s)
    small = cv2.resize(sub, (sw, sh), interpolation=cv2.INTER_AREA)
    msmall = cv2.threshold(cv2.resize(msub, (sw, sh), interpolation=cv2.INTER_AREA), 127 if majority else 0, 255,
                           cv2.THRESH_BINARY)[1]
    small = cv2.inpaint(small, msmall, max(1.0, radius / s), cv2.INPAINT_TELEA)
    up = cv2.resize(small, (x1 - x0, y1 - y0), interpolation=cv2.INTER_LINEAR)
    out = img.copy()
    cv2.copyTo(up, msub, out[y0:y1, x0:x1])
    return out


def colour_clusters(img: np.ndarray, k: int, p: dict, fast: bool = True):
    """k-means colour centres: (float centres (k, 3), labels (H, W) or None).

    Fast: fitted on every kmeans_stride-th pixel in both directions with kmeans_attempts attempts; labels are left
    to blue_pixels, which assigns every pixel its nearest centre. Slow: the reference's 10 attempts over every pixel.
    """
    cv2.setRNGSeed(int(p["seed"]))  # OpenCV's k-means++ seeding draws from the (thread-local) cv RNG
    crit = (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_MAX_ITER, int(p["kmeans_max_iter"]), float(p["kmeans_eps"]))
    if not fast:
        X = np.float32(img.reshape(-1, 3))
        _, labels, centres = cv2.kmeans(X, min(k, len(X)), None, crit, 10, cv2.KMEANS_PP_CENTERS)
        return centres, labels.reshape(img.shape[:2])
    s = int(p["kmeans_stride"])
    sample = np.float32(img[s // 2::s, s // 2::s].reshape(-1, 3))
    _, _, centres = cv2.kmeans(sample, min(k, len(sample)), None, crit, int(p["kmeans_attempts"]),
                               cv2.KMEANS_PP_CENTERS)
    return centres, None


def blue_centres(centres: np.ndarray, p: dict):
    """Which centres count as blue, and the blue range's mid colour (BGR uint8, None when no centre is blue).

    As the reference: a centre (as uint8) is blue when B > min_blue, B > ratio*R and B > ratio*G; the blue range is the
    bounding box (+-1) of the blue centres, and every centre inside that box is masked as blue.
    """
    c = np.uint8(centres).astype(int)
    b, g, r = c[:, 0], c[:, 1], c[:, 2]
    is_blue = (b > p["min_blue"]) & (b > p["blue_ratio"] * r) & (b > p["blue_ratio"] * g)
    if not is_blue.any():
        return np.zeros(len(c), bool), None
    bc = c[is_blue]
    lo = np.clip(bc.min(0) - 1, 0, 255)
    hi = np.clip(bc.max(0) + 1, 0, 255)
    return np.all((c >= lo) & (c <= hi), axis=1), ((lo + hi) / 2).astype(np.uint8)


def blue_pixels(img: np.ndarray, centres: np.ndarray, in_box: np.ndarray, labels=None) -> np.ndarray:
    """uint8 0/255 mask of the pixels whose (nearest) centre is blue."""
    if labels is not None:
        return np.where(in_box, 255, 0).astype(np.uint8)[labels]
    if in_box.all() or not in_box.any():
        return np.full(img.shape[:2], 255 if in_box.all() else 0, np.uint8)
    # x is nearer blue centre b than centre n iff |x-b|^2 - |x-n|^2 = -2 x.(b-n) + |b|^2 - |n|^2 < 0: affine in x,
    # so one cv2.transform per blue centre gives its margins against every other centre, and inRange ANDs them
    c = centres.astype(np.float64)
    x = img.astype(np.float32)
    others = c[~in_box]
    out = None
    for b in c[in_box]:
        M = np.hstack([-2.0 * (b - others), ((b ** 2).sum() - (others ** 2).sum(1))[:, None]]).astype(np.float32)
        m = cv2.inRange(cv2.transform(x, M), (-np.inf,) * len(others), (0.0,) * len(others))
        out = m if out is None else cv2.bitwise_or(out, m)
    return out


def simple_blue(img: np.ndarray, p: dict) -> np.ndarray:
    """uint8 0/255 mask of pixels that are blue by the centre rule itself (B > min_blue, B > ratio*R, B > ratio*G)."""
    k = float(p["blue_ratio"])
    M = np.float32([[1, 0, 0, -float(p["min_blue"])], [1, 0, -k, 0], [1, -k, 0, 0]])
    return cv2.inRange(cv2.transform(img.astype(np.float32), M), (1e-6,) * 3, (np.inf,) * 3)


def _plate_hull(blue: np.ndarray, p: dict):
    """Largest convex hull of a blue region whose 1-px outline is at least min_blue_proportion blue.

    With none qualifying, the hull whose outline is bluest. Outlines are drawn in each hull's bounding box only.
    """
    contours, _ = cv2.findContours(blue, cv2.RETR_CCOMP, cv2.CHAIN_APPROX_NONE)
    best, best_key = None, None
    for c in contours:
        hull = cv2.convexHull(c)
        x, y, w, h = cv2.boundingRect(hull)
        outline = np.zeros((h, w), np.uint8)
        cv2.drawContours(outline, [hull - [x, y]], 0, 255, 1)
        on = outline > 0
        size = int(on.sum())
        prop = float(np.count_nonzero(blue[y:y + h, x:x + w][on])) / max(size, 1)
        key = (prop >= p["min_blue_proportion"], size if prop >= p["min_blue_proportion"] else prop)
        if best_key is None or key > best_key:
            best, best_key = hull, key
    return best


def remove_background(bgr: np.ndarray, p: dict, fast: bool = True):
    """The first image with everything outside the plate painted blue (the reference's remove_background).

    Returns (image, hull in full-image pixels, blue mid colour) or (None, None, None) when no blue region is found.
    """
    x0, y0 = int(p["crop_x_min"]), int(p["crop_y_min"])
    crop = bgr[y0:, x0:]
    if crop.size == 0:
        return None, None, None
    cable = cv2.inRange(crop, _bgr(p["cable_lo"]), _bgr(p["cable_hi"]))
    img = fill_masked(crop, cable, p["inpaint_radius"], p, fast)
    glare = cv2.inRange(img, _bgr(p["glare_lo"]), _bgr(p["glare_hi"]))
    img = fill_masked(img, glare, p["inpaint_radius"], p, fast)
    centres, labels = colour_clusters(img, int(p["background_k"]), p, fast)
    in_box, mid = blue_centres(centres, p)
    if mid is None:
        return None, None, None
    hull = _plate_hull(blue_pixels(img, centres, in_box, labels), p)
    if hull is None:
        return None, None, None
    hull = hull + np.array([x0, y0], dtype=hull.dtype)
    inside = np.zeros(bgr.shape[:2], np.uint8)
    cv2.fillPoly(inside, [hull], 255)
    out = cv2.merge([np.full(bgr.shape[:2], int(c), np.uint8) for c in mid])  # 10x numpy's broadcast fill
    cv2.copyTo(bgr, inside, out)
    band = np.zeros(bgr.shape[:2], np.uint8)
    cv2.drawContours(band, [hull], 0, 255, int(p["border_band"]))
    out = _soften_border(out, band, p, fast)
    return out, hull, mid


def _soften_border(img: np.ndarray, band: np.ndarray, p: dict, fast: bool) -> np.ndarray:
    """Inpaint the band along the painted border (radius border_band), as the reference does to smooth it.

    Fast: the band is filled on a 1/inpaint_scale copy, which is all it needs where both sides of it are blue (any
    blend of blues is blue); only where a non-blue pixel (food at the rim, glare) is within reach is it redone finer
    (1/band_fine_scale), so food near the rim smears into the band about as the reference's full-size fill smears it.
    """
    r = int(p["border_band"])
    if not fast:
        return fill_masked(img, band, r, p, fast)
    out = fill_masked(img, band, r, p, fast, majority=True)
    h, w = band.shape
    bx, by, bw, bh = cv2.boundingRect(band)
    oy, ox = max(0, by - r), max(0, bx - r)
    roi = (slice(oy, min(h, by + bh + r)), slice(ox, min(w, bx + bw + r)))  # all that can reach the band
    band_roi = band[roi]
    sources = cv2.bitwise_not(cv2.bitwise_or(simple_blue(img[roi], p), band_roi))
    if cv2.countNonZero(sources) == 0:
        return out
    # band pixels within r of a non-blue source (a distance transform: linear time, unlike a 41x41 dilation)
    near = cv2.distanceTransform(cv2.bitwise_not(sources), cv2.DIST_L2, 3) <= r
    need = np.zeros((h, w), np.uint8)
    need[roi] = np.where(near & (band_roi > 0), 255, 0)
    n, _, stats, _ = cv2.connectedComponentsWithStats(need[roi], connectivity=8)
    for bx, by, bw, bh, _ in stats[1:]:  # each patch in its own window: Telea's cost grows with radius^2 per pixel
        bx, by = bx + ox, by + oy
        y0, y1, x0, x1 = max(0, by - 2 * r), min(h, by + bh + 2 * r), max(0, bx - 2 * r), min(w, bx + bw + 2 * r)
        # the whole band of the window is unknown, as in the reference; only the patch is pasted back
        win = fill_masked(np.ascontiguousarray(img[y0:y1, x0:x1]), np.ascontiguousarray(band[y0:y1, x0:x1]), r, p,
                          fast, scale=p["band_fine_scale"], majority=True)
        cv2.copyTo(win, need[y0:y1, x0:x1], out[y0:y1, x0:x1])
    return out


def food_contours(img: np.ndarray, k: int, p: dict, fast: bool = True, hull=None, mid=None):
    """Contours of the non-blue items (the reference's get_food_bounding_box up to its ellipse fit).

    Glare is inpainted, colours clustered, blue masked out, Canny edges removed from the food mask so touching
    pieces separate; the items are the holes of the blue-or-edge region whose min-area rectangle is within
    [min_area, max_area]. Returns a list of contours (full-image pixels).
    Fast, given the plate hull and the paint colour outside it: k-means still sees the whole image (the paint's
    share of the pixels shapes the centres), but pixels are labelled, edged and traced only in the hull's box;
    outside it the image is the uniform paint, whose label is computed once.
    """
    glare = cv2.inRange(img, _bgr(p["glare_lo"]), _bgr(p["glare_hi"]))
    clean = fill_masked(img, glare, p["inpaint_radius"], p, fast)
    centres, labels = colour_clusters(clean, k, p, fast)
    in_box, _ = blue_centres(centres, p)
    h, w = img.shape[:2]
    x0, y0, x1, y1 = 0, 0, w, h
    if fast and hull is not None and mid is not None:
        bx, by, bw, bh = cv2.boundingRect(hull)
        m = int(p["border_band"]) + 8
        x0, y0, x1, y1 = max(0, bx - m), max(0, by - m), min(w, bx + bw + m), min(h, by + bh + m)
    sub = clean[y0:y1, x0:x1]
    blue = blue_pixels(sub, centres, in_box, None if labels is None else labels[y0:y1, x0:x1])
    food_only = cv2.bitwise_or(sub, cv2.cvtColor(blue, cv2.COLOR_GRAY2BGR))  # blue (0/255) -> white
    edges = cv2.Canny(cv2.cvtColor(food_only, cv2.COLOR_BGR2GRAY), p["canny_low"], p["canny_high"])
    d = int(p["edge_dilate"])
    if d > 0:
        edges = cv2.dilate(edges, np.ones((d, d), np.uint8), iterations=1)
    background = cv2.bitwise_or(blue, edges)
    if (x0, y0, x1, y1) != (0, 0, w, h):
        # the paint outside the box: blue or not as its own nearest centre says
        paint = blue_pixels(np.uint8(mid).reshape(1, 1, 3), centres, in_box)[0, 0]
        full = np.full((h, w), paint, np.uint8)
        full[y0:y1, x0:x1] = background
        background = full
    contours, _ = cv2.findContours(background, cv2.RETR_CCOMP, cv2.CHAIN_APPROX_NONE)
    keep = []
    for c in contours:
        (_, _), (rw, rh), _ = cv2.minAreaRect(c)
        if p["min_area"] <= rw * rh <= p["max_area"]:
            keep.append(c)
    return keep


def ellipse_of(contour, shape):
    """cv2.fitEllipse of a contour of more than 5 points whose centre is inside the image, else None."""
    if len(contour) <= 5:
        return None
    (cu, cv_), (w, h), ang = cv2.fitEllipse(contour)
    if not (np.isfinite(cu) and np.isfinite(cv_) and 0 <= cu < shape[1] and 0 <= cv_ < shape[0]):
        return None
    return (float(cu), float(cv_)), (float(w), float(h)), float(ang)


def food_ellipses(bgr: np.ndarray, k: int, p: dict, fast: bool = True):
    """Food ellipses of the first image: [((u, v), (w, h), angle_deg, contour)]; [] when nothing is found."""
    img, hull, mid = remove_background(bgr, p, fast)
    if img is None:
        return []
    out = []
    for c in food_contours(img, k, p, fast, hull, mid):
        e = ellipse_of(c, bgr.shape)
        if e is not None:
            out.append((*e, c))
    return out


# ---------------------------------------------------------------------------------------------------- orientation


def major_axis_angle(w: float, h: float, angle_deg: float) -> float:
    """The reference's angle rule: ellipse angle if width > height else +90 deg, then +pi if below pi."""
    rot = np.deg2rad(angle_deg) if w > h else np.deg2rad(angle_deg) + np.pi / 2
    return float(rot + np.pi) if rot < np.pi else float(rot)


def pca_angle(mask: np.ndarray) -> tuple[float, float, float]:
    """Seed 002: orientation of a mask from the principal eigenvector of its pixel covariance.

    Returns (angle in [0, pi) of the major axis in image coordinates, u right / v down; centroid u; centroid v).
    """
    vs, us = np.nonzero(mask)
    pts = np.column_stack([us, vs]).astype(float)
    mu = pts.mean(0)
    evals, evecs = np.linalg.eigh(np.cov((pts - mu).T))
    vx, vy = evecs[:, np.argmax(evals)]
    return float(np.arctan2(vy, vx) % np.pi), float(mu[0]), float(mu[1])


def mean_valid_depth(depth: np.ndarray, u: int, v: int, radius: int) -> float:
    """Seed 002: mean of the non-zero depth pixels in a (2 radius + 1)^2 window around (u, v); NaN if none."""
    h, w = depth.shape
    win = depth[max(0, v - radius):min(h, v + radius + 1), max(0, u - radius):min(w, u + radius + 1)]
    vals = win[win > 0]
    return float(vals.mean()) if vals.size else float("nan")

