"""Context features for online action selection (the paper's Experiment 2), and the bandit policies' linear algebra.

Visual context (before acting), from a top-down RGB-D image of the plate rendered in PyBullet:
  The paper crops a manually annotated bounding box and runs SPANet; no pretrained weights can be downloaded here, so
  the features are computed from the image directly. The food mask is the renderer's segmentation buffer restricted to
  the food's bodies (the simulated counterpart of the paper's manual annotation). Features, in this order:
    mean_r, mean_g, mean_b  mean colour of the mask, 0..255 (ada_feeding's ColorContext, method "mean")
    area_cm2                mask area on the plate, from the pixel footprint at the plate's depth
    elongation              1 - minor/major axis of the mask's second moments (0 round .. 1 a line; cv2.moments)
    height_mm               95th percentile of the food's height above the plate floor, from the depth buffer
    height_spread_mm        standard deviation of that height over the mask (granular piles and layers are rough)
    blobs                   connected components of the mask (cv2), a pile of grains is many
  Added for a linear learner and the food classifier (OpenCV, CIELAB: a perceptual colour space):
    lab_l, lab_a, lab_b, lab_l_sd  mean L*, a*, b* of the mask and the spread of L* (shading of a rough surface)
    lab_{l,a,b}_h0..5       the mask's histogram of each CIELAB channel, 6 bins over the 8-bit range, shares of the mask
    grad_mean               mean Sobel gradient magnitude of L* inside the eroded mask (texture: grains, strands)
    edge_density            Canny edge pixels per pixel of the eroded mask
    solidity, compactness   mask area / its convex hull's; perimeter^2 / (4 pi area) (1 for a disc)
    height_p10_mm, height_p50_mm, height_max_mm, flat_fraction  the depth profile: height percentiles over the mask,
                            its maximum, and the share of the mask under 2 mm (a leaf lies flat)
  A food's appearance (its colour) is not physics, so it lives here (APPEARANCE), not in the food models; a model
  that carries a "color" [r, g, b] (0..1) uses its own.

Haptic post hoc context (after acting), from the F/T trace right after first contact during the approach:
  rollouts carry `contact_trace`, rows (t, fx, fy, fz, tx, ty, tz) flattened, t in s since first contact. As the paper
  does (after HapticNet's crop: a z-force threshold), the window starts where |fz| first exceeds z_threshold N, and
  lasts `window` s. Features, in this order:
    peak_force      max |F| in the window (N)
    rise_slope      (|F| at its peak - |F| at the window start) / time to the peak (N/s)
    torque_ratio    max |T| / max |F| in the window (m), how off-axis the load is
    mean_fz         mean |fz| in the window (N)
    fz_fraction     mean |fz| / mean |F|: a load along the tines (piercing) against a sideways one (sliding)
    duration        how long the window actually is (s): a trace cut short by a threshold is short
  A trace with no contact, or never above the threshold, gives zeros and `contact` False.

Policies (ada_feeding_action_select's LinearPolicy family, in numpy): loss = 1 - success, modelled linearly per
action, loss_a ~ theta_a . x. Without post hoc context theta_a is ridge regression with lambda. With it, the post hoc
features z of every trial join through ada_feeding's closed form (loss ~ theta_a . x = phi_a . z, solved jointly):
    D_a = Z_a'Z_a + lambda_p I,  P = sum_a D_a,  C = sum_t x_t z_t'
    theta_a = (X_a'X_a + lambda I + C P^-1 D_a P^-1 C')^-1 (X_a'l_a + C P^-1 Z_a'l_a)
LinUCB picks the lowest lower confidence bound theta_a . x - alpha sqrt(x' S_a x), S_a the inverse of the matrix
above (times 2 with post hoc, as ada_feeding does); epsilon-greedy the lowest theta_a . x with probability 1 - eps.
"""
from __future__ import annotations

import numpy as np

BASIC_VISUAL = ["mean_r", "mean_g", "mean_b", "area_cm2", "elongation", "height_mm", "height_spread_mm", "blobs"]
HIST_BINS = 6
LAB_HIST = [f"lab_{c}_h{i}" for c in "lab" for i in range(HIST_BINS)]
TEXTURE_DEPTH = ["grad_mean", "edge_density", "solidity", "compactness", "height_p10_mm", "height_p50_mm",
                 "flat_fraction", "height_max_mm"]
VISUAL_FEATURES = BASIC_VISUAL + ["lab_l", "lab_a", "lab_b", "lab_l_sd"] + TEXTURE_DEPTH + LAB_HIST
# What a policy sees (online.context): "basic" the 8 hand-made features as z-scores; "lab_texture_depth" the CIELAB
# histograms with texture and depth profile, min-max scaled to [0, 1] over the pool (not centred, so that two foods'
# contexts share a positive part and a failure on one food informs the others, as raw one-hot food indicators do).
CONTEXT_SETS = {"basic": (BASIC_VISUAL, "zscore"), "lab_texture_depth": (LAB_HIST + TEXTURE_DEPTH, "minmax")}
HAPTIC_FEATURES = ["peak_force", "rise_slope", "torque_ratio", "mean_fz", "fz_fraction", "duration"]
TRACE_COLUMNS = ["t", "fx", "fy", "fz", "tx", "ty", "tz"]

# Typical colours (RGB, 0..1) of the paper's 14 test foods; rendering only.
APPEARANCE = {
    "fries": [0.93, 0.78, 0.38], "broccoli": [0.25, 0.50, 0.18], "mashed_potatoes": [0.95, 0.91, 0.76],
    "spinach": [0.18, 0.40, 0.14], "jello": [0.85, 0.12, 0.18], "donut_holes": [0.96, 0.95, 0.93],
    "rice": [0.97, 0.97, 0.94], "sandwich": [0.90, 0.78, 0.55], "noodles": [0.94, 0.86, 0.60],
    "carrot": [0.95, 0.50, 0.10], "grape": [0.55, 0.75, 0.30], "strawberry": [0.85, 0.15, 0.15],
    "banana": [0.97, 0.92, 0.70], "kiwi": [0.55, 0.70, 0.20],
}
DEFAULT_COLOR = [0.8, 0.6, 0.3]


# ---------------------------------------------------------------- visual features

def depth_to_metres(depth_buffer: np.ndarray, near: float, far: float) -> np.ndarray:
    """PyBullet's nonlinear depth buffer (0..1) as distance along the optical axis (m)."""
    d = np.asarray(depth_buffer, dtype=float)
    return far * near / (far - (far - near) * d)


def visual_features(rgb: np.ndarray, depth_m: np.ndarray, mask: np.ndarray, plate_depth_m: float,
                    pixel_m: float) -> np.ndarray:
    """The visual feature vector (VISUAL_FEATURES order) of one top-down RGB-D image.

    rgb (H, W, 3) uint8; depth_m (H, W) metres along the optical axis; mask (H, W) bool, the food's pixels;
    plate_depth_m: depth of the plate floor; pixel_m: a pixel's footprint at that depth (m).
    """
    import cv2

    m = np.asarray(mask, dtype=bool)
    n = int(m.sum())
    if n == 0:
        return np.zeros(len(VISUAL_FEATURES))
    colour = rgb[m].astype(float).mean(axis=0)
    area_cm2 = n * (pixel_m * 100.0) ** 2
    mom = cv2.moments(m.astype(np.uint8), binaryImage=True)
    mu20, mu02, mu11 = mom["mu20"] / n, mom["mu02"] / n, mom["mu11"] / n
    common = np.sqrt(max(0.0, ((mu20 - mu02) / 2) ** 2 + mu11 ** 2))
    lam1, lam2 = (mu20 + mu02) / 2 + common, max(0.0, (mu20 + mu02) / 2 - common)
    elongation = 1.0 - np.sqrt(lam2 / lam1) if lam1 > 0 else 0.0
    h = np.clip(plate_depth_m - depth_m[m], 0.0, None) * 1000.0
    m8 = m.astype(np.uint8)
    blobs, _ = cv2.connectedComponents(m8, connectivity=8)
    basic = [*colour, area_cm2, elongation, float(np.percentile(h, 95)), float(h.std()), float(blobs - 1)]
    lab8 = cv2.cvtColor(np.ascontiguousarray(rgb, dtype=np.uint8), cv2.COLOR_RGB2LAB)   # L*255/100, a+128, b+128
    lab = lab8[m].astype(float)
    L = lab8[..., 0].astype(float) * (100.0 / 255.0)
    hist = [cv2.calcHist([lab8], [c], m8, [HIST_BINS], [0, 256]).ravel() / n for c in range(3)]
    inner = cv2.erode(m8, np.ones((3, 3), np.uint8)).astype(bool)   # the mask's rim is an edge of the silhouette
    grad = np.hypot(cv2.Sobel(L, cv2.CV_64F, 1, 0, ksize=3), cv2.Sobel(L, cv2.CV_64F, 0, 1, ksize=3))
    edges = cv2.Canny(np.ascontiguousarray(rgb, dtype=np.uint8), 30, 90) > 0
    n_in = int(inner.sum())
    contours, _ = cv2.findContours(m8, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_SIMPLE)
    hull = cv2.contourArea(cv2.convexHull(np.vstack(contours)))
    perimeter = sum(cv2.arcLength(c, True) for c in contours)
    extra = [lab[:, 0].mean() * 100.0 / 255.0, lab[:, 1].mean() - 128.0, lab[:, 2].mean() - 128.0,
             float(L[m].std()),
             float(grad[inner].mean()) if n_in else 0.0, float((edges & inner).sum() / n_in) if n_in else 0.0,
             n / max(hull, 1.0), perimeter ** 2 / (4 * np.pi * n),
             float(np.percentile(h, 10)), float(np.percentile(h, 50)), float((h < 2.0).mean()), float(h.max())]
    # rounded: the last bits of a float sum are noise, not information, and must not change the artifact's bytes
    return np.round(np.array(basic + extra + list(np.concatenate(hist))), 6)


# ---------------------------------------------------------------- haptic post hoc features

def trace_array(flat) -> np.ndarray:
    """A contact_trace cell (flattened rows of TRACE_COLUMNS) as an (N, 7) array; (0, 7) when empty or missing."""
    if flat is None:
        return np.zeros((0, 7))
    a = np.asarray(flat, dtype=float).ravel()
    if a.size == 0 or a.size % 7:
        return np.zeros((0, 7))
    return a.reshape(-1, 7)


def haptic_features(trace: np.ndarray, z_threshold: float = 0.5, window: float = 0.2) -> tuple[np.ndarray, bool]:
    """The post hoc feature vector (HAPTIC_FEATURES order) of one (N, 7) F/T trace, and whether contact was found.

    The window starts at the first sample with |fz| > z_threshold (the paper's z-force cut) and lasts `window` s.
    """
    tr = np.asarray(trace, dtype=float)
    if tr.ndim != 2 or tr.shape[0] == 0 or tr.shape[1] != 7 or not np.isfinite(tr).all():
        return np.zeros(len(HAPTIC_FEATURES)), False
    above = np.flatnonzero(np.abs(tr[:, 3]) > z_threshold)
    if not len(above):
        return np.zeros(len(HAPTIC_FEATURES)), False
    return _window_features(tr[above[0]:], window), True


def _window_features(tr: np.ndarray, window: float) -> np.ndarray:
    """HAPTIC_FEATURES of the first `window` s of a trace that starts at contact."""
    t0 = tr[0, 0]
    w = tr[tr[:, 0] <= t0 + window]
    f = np.linalg.norm(w[:, 1:4], axis=1)
    tq = np.linalg.norm(w[:, 4:7], axis=1)
    k = int(np.argmax(f))
    dt = w[k, 0] - w[0, 0]
    slope = (f[k] - f[0]) / dt if dt > 0 else 0.0
    fz = np.abs(w[:, 3])
    mean_f = float(f.mean())
    return np.array([float(f[k]), float(slope), float(tq.max() / f[k]) if f[k] > 0 else 0.0, float(fz.mean()),
                     float(fz.mean() / mean_f) if mean_f > 0 else 0.0, float(w[-1, 0] - w[0, 0])])


def hapticnet_crop(fz, force_thresh: float = 0.1, force_inc: float = 0.01, min_len: int = 20,
                   recurse_pad: int = 10, lookahead: tuple = (15, 30), start: int = 0):
    """ada_feeding's HapticNet crop of an F/T trace's z force: (first index, end) or None when the crop fails.

    A port of crop() in personalrobotics/ada_feeding, ada_feeding_action_select/ada_feeding_action_select/adapters/
    models/hapticnet.py (commit c92db46; CropConfig lines 38-50, crop() lines 53-129; from posthoc_learn's
    haptic.py, after Bhattacharjee et al. 2019): the contact threshold is force_thresh (10%) of the trace's peak
    |fz| (line 81); the crop starts one sample before |fz| first exceeds it and ends where it falls back below with
    no return within the lookahead samples; a crop of min_len samples or fewer is searched again with the threshold
    raised by force_inc (the loop keeps its state between passes, as there); no crossing at all is a failed crop
    ("cropping failed", lines 117-119: None, which HapticNetAdapter.get_posthoc turns into an empty feature vector and
    policy_service.py's report_callback into "Bad Posthoc", the policy not updated); a crop whose |fz| range is under
    half the trace's is noise and the search goes on recurse_pad samples after it (lines 121-125). The crop kept runs
    from its start to the end of the trace (lines 127-129).
    Three repairs: a trace with no crossing longer than min_len samples fails the crop (the original raises the
    threshold for ever); the original's recursion passes start_idx to enumerate(), which renumbers the samples instead of
    skipping them (here the search starts at `start`); and a crossing at the very first sample starts the crop there
    (the original's idx - 1 = -1 reads as "no crop": a robot's trace has its approach before contact, the simulated
    trace starts at contact)."""
    z = np.abs(np.asarray(fz, dtype=float))
    if z.size == 0 or start >= z.size:
        return None
    zmax, zmin = float(z.max()), float(z.min())
    thr = force_thresh * zmax
    flag, init, end = False, -1, -1
    while abs(end - init) <= min_len:
        # one pass of the original's sample loop, vectorised: the state (flag, init, end) carries over
        above = z > thr
        ahead = np.zeros(z.size, bool)
        for la in lookahead:
            if la < z.size:
                ahead[:z.size - la] |= z[la:] >= thr
        falls = ~above & ~ahead                        # below, and no return within the lookahead: a true dip
        lo = start                                     # a crop still open from the last pass can end anywhere
        if not flag:
            up = np.flatnonzero(above[start:])
            lo = None
            if len(up):
                i0 = start + int(up[0])
                init, flag, lo = max(i0 - 1, start), True, i0 + 1
        if flag and lo is not None:
            dips = np.flatnonzero(falls[lo:])
            if len(dips):
                end, flag = lo + int(dips[0]), False
        if init < 0:
            break
        thr += force_inc
        if thr >= zmax:        # no crossing longer than min_len samples: the original loops for ever here
            return None
    if init < 0:
        return None
    seg = z[init:end] if end > init else z[init:]     # end -1: the crop ran to the end of the trace
    if seg.size and float(seg.max() - seg.min()) < 0.5 * (zmax - zmin):
        if end <= init:                                   # noise to the very end: nothing further to search
            return None
        return hapticnet_crop(z, force_thresh, force_inc, min_len, recurse_pad, lookahead, end + recurse_pad)
    return init, int(z.size)


def posthoc_features(trace: np.ndarray, window: float = 0.2) -> tuple[np.ndarray, bool]:
    """The post hoc features (HAPTIC_FEATURES) of the trace cropped as ada_feeding crops HapticNet's input, and
    whether the crop succeeded (False: ada_feeding refuses the report, "Bad Posthoc")."""
    tr = np.asarray(trace, dtype=float)
    if tr.ndim != 2 or tr.shape[0] == 0 or tr.shape[1] != 7 or not np.isfinite(tr).all():
        return np.zeros(len(HAPTIC_FEATURES)), False
    cut = hapticnet_crop(tr[:, 3])
    if cut is None:
        return np.zeros(len(HAPTIC_FEATURES)), False
    return _window_features(tr[cut[0]:], window), True


# ---------------------------------------------------------------- scaling

def standardiser(values: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Column means and scales for z-scores; a constant column gets scale 1 (it becomes 0)."""
    v = np.asarray(values, dtype=float)
    mu = v.mean(axis=0) if len(v) else np.zeros(v.shape[1])
    sd = v.std(axis=0) if len(v) else np.ones(v.shape[1])
    return mu, np.where(sd > 1e-12, sd, 1.0)


# ---------------------------------------------------------------- linear bandit state (ada_feeding's LinearPolicy)

class LinearModel:
    """Per-action ridge regression of the loss on the context, optionally joined by post hoc context."""

    def __init__(self, n_actions: int, dim: int, posthoc_dim: int = 0, lam: float = 1000.0, lam_posthoc: float = 1.0,
                 use_posthoc: bool = False):
        self.k, self.d, self.p = n_actions, dim, posthoc_dim
        self.lam, self.lam_p, self.use_posthoc = float(lam), float(lam_posthoc), bool(use_posthoc and posthoc_dim)
        self.A = np.zeros((n_actions, dim, dim))
        self.b = np.zeros((n_actions, dim))
        self.Ap = np.zeros((n_actions, posthoc_dim, posthoc_dim))
        self.bp = np.zeros((n_actions, posthoc_dim))
        self.C = np.zeros((dim, posthoc_dim))
        self.theta = np.zeros((n_actions, dim))
        self.cov = np.repeat(np.eye(dim)[None] / self.lam, n_actions, axis=0)

    def update(self, arm: int, x: np.ndarray, loss: float, z: np.ndarray | None = None, prob: float = 1.0) -> None:
        """Record one trial (context x, post hoc z, loss of the chosen arm, probability it was chosen) and re-solve."""
        x = np.asarray(x, dtype=float)
        self.A[arm] += np.outer(x, x) / prob
        self.b[arm] += loss * x / prob
        if self.p:
            z = np.zeros(self.p) if z is None else np.asarray(z, dtype=float)
            self.Ap[arm] += np.outer(z, z) / prob
            self.bp[arm] += loss * z / prob
            self.C += np.outer(x, z)
        self._solve(arm)

    def _solve(self, arm: int) -> None:
        eye = np.eye(self.d) * self.lam
        if not self.use_posthoc:
            M = self.A[arm] + eye
            self.theta[arm] = np.linalg.solve(M, self.b[arm])
            self.cov[arm] = np.linalg.inv(M)
            return
        # post hoc data of any arm changes every arm's solution (through P and C): solve them all
        D = self.Ap + self.lam_p * np.eye(self.p)[None]
        Pinv = np.linalg.pinv(D.sum(axis=0))
        CP = self.C @ Pinv
        M = self.A + eye[None] + CP[None] @ D @ CP.T[None]
        rhs = self.b + (CP @ self.bp.T).T
        self.theta = np.linalg.solve(M, rhs[..., None])[..., 0]
        self.cov = 2.0 * np.linalg.inv(M)

    def predicted_loss(self, x: np.ndarray) -> np.ndarray:
        return self.theta @ np.asarray(x, dtype=float)

    def lcb(self, x: np.ndarray, alpha: float) -> np.ndarray:
        x = np.asarray(x, dtype=float)
        width = np.sqrt(np.maximum(np.einsum("i,aij,j->a", x, self.cov, x), 0.0))
        return self.predicted_loss(x) - alpha * width


def choose(policy: str, model: LinearModel, x: np.ndarray, rng: np.random.Generator, alpha: float = 0.01,
           epsilon: float = 0.1) -> tuple[int, float]:
    """(arm, probability it had) of a linear policy: "linucb" / "linucb_posthoc" (lowest LCB of the loss),
    "epsilon_greedy" (lowest predicted loss, uniform with probability epsilon) or "random"."""
    K = model.k
    if policy in ("linucb", "linucb_posthoc"):
        return argmin_random(model.lcb(x, alpha), rng), 1.0
    if policy == "epsilon_greedy":
        g = argmin_random(model.predicted_loss(x), rng)
        j = int(rng.integers(K)) if rng.random() < epsilon else g
        return j, epsilon / K + (1.0 - epsilon) * (j == g)
    if policy == "random":
        return int(rng.integers(K)), 1.0 / K
    raise ValueError(f"not a linear policy: {policy!r}")


def argmin_random(values: np.ndarray, rng: np.random.Generator, tol: float = 1e-12) -> int:
    """Index of the minimum, ties broken uniformly at random (a fresh model ties every arm)."""
    v = np.asarray(values, dtype=float)
    best = np.flatnonzero(v <= v.min() + tol)
    return int(best[0] if len(best) == 1 else rng.choice(best))
