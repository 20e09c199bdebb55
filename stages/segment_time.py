"""Segment time: the four significant times of one trial (Appendix B "Significant Timestamps").

Rules and numbers are the released reference script's (its timestamp rules), vectorised.
Everything works on `smoothed_poses`; "height" is world y.

1. Crop at the sample closest to the mouth (distance from the *raw* fork-tip position to the MouthBody origin).
2. Fork-to-surface distance over *all* smoothed samples: project the tip into the image; keep samples inside the
   image, inside the plate circle and on a non-zero surface depth; distance = surface depth - camera z; then the
   same 16-sample median filter over the kept samples. None kept: the trial is excluded ("never picked up the fork").
3. Contact: the first kept sample with distance <= 0. The reference takes argmax(distance <= 0) and treats an index
   of 0 as "none", so a trial whose first kept sample is already below the surface also falls back to the minimum.
4. Start: windows [i, j) before contact, every sample >= 5 cm above the lowest (cropped) point and > 35 cm from the
   mouth, j the first sample with t_j - t_i > 0.5 s and j - i > 2; a window qualifies when all its points are within
   5 cm of its mean; the start is t_j of the qualifying window with the highest point (the last one on a tie). If none
   qualifies, the window that moved least (the first on a tie); if there is no window at all, the trial start.
5. End: the last cropped sample after contact within 7 cm of the lowest point (the last cropped sample if none).
6. Extraction: among cropped samples after contact, within 7 cm of the lowest point and at most 2 s before the end,
   the latest within 1 cm of their minimum height (the last cropped sample if there are none, as in the reference).

Time base: every time is seconds since the trial start `trials.t_start` (min of first wrench, first pose, first
image), which is also the paper CSV's Trial_Start_Time. (The reference measures its relative times from the first
wrench or pose and then adds the trial start back; the two agree whenever the first image is not the earliest
record, and the absolute times used for the schema are the recorded sample times either way.)

Output `segments`, one row per segmented trial:
    trial_id, t_start (UNIX s)
    start, contact, extraction, end        s since t_start
    t_action_start, t_contact, t_extraction, t_action_end      the same in UNIX s (recorded sample times)
    i_start, i_contact, i_extraction, i_end    smoothed_poses.i of the sample each time was read from
                                              (i_start = -1 when the start fell back to the trial start)
    i_crop                                 sample closest to the mouth (last sample the timing looks at)
    pose_contact_window, pose_contact, pose_extraction, pose_end
                                           smoothed_poses.i of the pose the schema reads "at" contact - 0.5 s, contact,
                                           extraction and end: the reference takes the first sample strictly after
                                           the time (for the end: the last sample if there is none; otherwise -1).
                                           The fork tip "at contact" (target food choice) is row pose_contact.
    start_rule       "stationary" | "least_motion" | "trial_start"
    start_motion     largest distance from the mean within the chosen window, m (NaN for trial_start)
    contact_rule     "below_surface" | "closest_to_surface"
    contact_distance filtered fork-to-surface distance at contact, m
    n_surface_samples  samples that projected into the plate on a valid depth
    warnings         "; "-separated notes (zero or negative phase durations, fallbacks), "" when none
Exclusions: plate_not_found (a surfaces row with plate_found false), no_surface (unreadable surface_png),
never_over_plate. A trial without a surfaces row was excluded by the first_frame stage, and one without the
world -> camera / world -> MouthBody transforms is left to the `exclude` stage: both write their own rows, so none is
written here.
"""
from __future__ import annotations

import numpy as np
import pandas as pd

from stages.common import frames, signal
from stages.common.tables import frame, matrix, sort_order
from stages.common.vision import decode_png
from stages.common.exclusions import trial_exclusion

STAGE = {
    "name": "segment_time",
    "inputs": ["smoothed_poses", "surfaces", "camera", "static_transforms", "trials"],
    "outputs": ["segments"],
    "params": {
        "stationary_duration": 0.5,          # s, a start window must be longer than this
        "min_window_samples": 2,             # ... and span more than this many samples (j - i > 2)
        "height_threshold": 0.05,            # m above the lowest point, for start windows
        "distance_to_mouth_threshold": 0.35,  # m from the mouth, for start windows
        "distance_threshold": 0.05,          # m, every window point within this of the window mean
        "distance_from_min_height": 0.07,    # m, end / extraction candidates
        "time_from_liftoff": 2.0,            # s before the end, extraction candidates
        "extraction_epsilon": 0.01,          # m above the minimum, extraction
        "schema_window": 0.5,                # s before contact, for the initial-transform direction pose
    },
    "fan_out_by": "trial_id",
    "partitioned": True,   # its tables grow with the trials: parts written by the workers
    "fan_out_from": "trials",
    "shared": ["expected_hz", "window_hz", "world_frame", "camera_frame", "mouth_frame"],   # the distance filter's
    # window is the poses' smoothing window (signal.window_samples)
    "versions": ["scipy", "opencv-python-headless"],
}

COLUMNS = [
    "trial_id", "t_start", "start", "contact", "extraction", "end",
    "t_action_start", "t_contact", "t_extraction", "t_action_end",
    "i_start", "i_contact", "i_extraction", "i_end", "i_crop",
    "pose_contact_window", "pose_contact", "pose_extraction", "pose_end",
    "start_rule", "start_motion", "contact_rule", "contact_distance", "n_surface_samples", "warnings",
]


def fork_surface_distance(pos: np.ndarray, T_world_camera: np.ndarray, camera: dict, plate: tuple,
                          surface_mm: np.ndarray, window: int) -> tuple[np.ndarray, np.ndarray]:
    """Indices of the samples over the plate with a valid surface depth, and their filtered distances (m)."""
    uvz = frames.project_to_pixels(T_world_camera, camera["fx"], camera["fy"], camera["cx"], camera["cy"], pos)
    u, v, z = uvz.T
    h, w = surface_mm.shape
    with np.errstate(invalid="ignore"):
        # the reference skips u < 0 or u > width (so u == width passes, then indexes out of range: we drop it)
        inside = (u >= 0) & (u < w) & (v >= 0) & (v < h)
        inside &= np.hypot(u - plate[0], v - plate[1]) <= plate[2]
    idx = np.flatnonzero(inside)
    depth = surface_mm[v[idx].astype(int), u[idx].astype(int)] / 1000.0
    keep = depth > 0
    idx, dist = idx[keep], depth[keep] - z[idx[keep]]
    if len(dist):
        dist = signal.median(dist, window)
    return idx, dist


def start_windows(rel_t: np.ndarray, pos: np.ndarray, valid: np.ndarray, duration: float, min_samples: int):
    """Every start-window candidate [i, j): i, j, largest distance from the window mean, highest y.

    The reference scans j forward from each valid i and succeeds at the first j with t_j - t_i > duration and
    j - i > min_samples, provided every sample i..j is valid (it stops at the first invalid one).
    """
    m = len(rel_t)
    i = np.arange(m)
    j = np.maximum(np.searchsorted(rel_t, rel_t + duration, side="right"), i + min_samples + 1)
    # first invalid index at or after each i
    nxt = np.minimum.accumulate(np.where(valid, m, i)[::-1])[::-1]
    ok = valid & (j < m) & (nxt > np.minimum(j, m - 1))
    i, j = i[ok], j[ok]
    if len(i) == 0:
        return i, j, np.zeros(0), np.zeros(0)
    lengths = j - i
    offs = np.arange(lengths.max())
    member = offs[None, :] < lengths[:, None]
    pts = pos[np.minimum(i[:, None] + offs[None, :], m - 1)]           # (W, L, 3), padded
    mean = np.where(member[..., None], pts, 0.0).sum(axis=1) / lengths[:, None]
    dist = np.linalg.norm(pts - mean[:, None, :], axis=2)
    max_dist = np.where(member, dist, -np.inf).max(axis=1)
    max_y = np.where(member, pts[..., 1], -np.inf).max(axis=1)
    return i, j, max_dist, max_y


def segment_times(rel_t: np.ndarray, pos: np.ndarray, mouth_dist: np.ndarray, surf_idx: np.ndarray,
                  surf_dist: np.ndarray, params: dict) -> dict:
    """The four times of one trial from its smoothed samples (rel_t: s since trial start, strictly the sample order).

    Returns sample indices (into the full arrays) and the rules that decided them.
    """
    crop = int(np.argmin(mouth_dist))
    t, p, md = rel_t[:crop + 1], pos[:crop + 1], mouth_dist[:crop + 1]
    y = p[:, 1]
    min_h = y.min()

    below = surf_dist <= 0
    k = int(np.argmax(below))
    contact_rule = "below_surface"
    if k == 0:  # the reference's test: index 0 means "never below" (even when sample 0 is below)
        k = int(np.argmin(surf_dist))
        contact_rule = "closest_to_surface"
    i_contact = int(surf_idx[k])
    t_contact = rel_t[i_contact]

    valid = (t < t_contact) & (y >= min_h + params["height_threshold"]) & (md > params["distance_to_mouth_threshold"])
    wi, wj, wdist, wy = start_windows(t, p, valid, params["stationary_duration"], params["min_window_samples"])
    qual = np.flatnonzero(wdist <= params["distance_threshold"])
    if len(qual):
        best = qual[len(qual) - 1 - int(np.argmax(wy[qual][::-1]))]   # highest; the last one on a tie (>=)
        start_rule = "stationary"
    elif len(wi):
        best = int(np.argmin(wdist))                                  # least motion; the first on a tie (<)
        start_rule = "least_motion"
    else:
        best, start_rule = None, "trial_start"
    i_start = int(wj[best]) if best is not None else -1
    start_motion = float(wdist[best]) if best is not None else float("nan")

    close = (y <= min_h + params["distance_from_min_height"]) & (t > t_contact)
    i_end = len(close) - 1 - int(np.argmax(close[::-1]))
    t_end = t[i_end]
    liftoff = (t >= t_end - params["time_from_liftoff"]) & close & (t > t_contact)
    masked = np.where(liftoff, y, np.inf)
    low = masked.min()
    near = (masked >= low) & (masked <= low + params["extraction_epsilon"])  # all True when nothing qualifies
    i_extraction = len(near) - 1 - int(np.argmax(near[::-1]))
    return {
        "i_start": i_start, "i_contact": i_contact, "i_extraction": int(i_extraction), "i_end": int(i_end),
        "i_crop": crop, "start_rule": start_rule, "start_motion": start_motion, "contact_rule": contact_rule,
        "contact_distance": float(surf_dist[k]),
    }


def pose_after(t: np.ndarray, times, last_if_none: bool = False) -> np.ndarray:
    """Index of the first sample strictly after each time (-1, or the last sample, when there is none)."""
    idx = np.searchsorted(t, np.atleast_1d(np.asarray(times, dtype=float)), side="right")
    return np.where(idx < len(t), idx, len(t) - 1 if last_if_none else -1)


def _decode_depth(png) -> np.ndarray | None:
    img = decode_png(png)
    return img if img is not None and img.ndim == 2 else None


def _empty() -> dict:
    return {"segments": pd.DataFrame(columns=COLUMNS)}  # built only when needed: it costs more than a row


def run(tables: dict[str, pd.DataFrame], params: dict) -> dict[str, pd.DataFrame]:
    trial = tables["trials"].iloc[0]
    sp = tables["smoothed_poses"]
    static = tables["static_transforms"]
    T_wc, T_wm = frames.static_poses(static, params["world_frame"], [params["camera_frame"], params["mouth_frame"]])
    if T_wc is None or T_wm is None or sp.empty:
        return _empty()  # the exclude stage records missing static frames; smooth records missing poses
    surfaces = tables["surfaces"]
    if surfaces.empty or tables["camera"].empty:
        return _empty()  # the first_frame stage (or ingest) excluded this trial and wrote its row
    surf = surfaces.iloc[0]
    if not bool(surf["plate_found"]):
        return {**_empty(), "exclusions": trial_exclusion(trial, "plate_not_found", "no circle", "",
                                                  "no plate circle in the first colour image")}
    surface_mm = _decode_depth(surf["surface_png"])
    if surface_mm is None:
        return {**_empty(), "exclusions": trial_exclusion(trial, "no_surface", "unreadable surface_png", "",
                                                  "surface depth image missing or unreadable")}
    cam = tables["camera"].iloc[0]
    window = signal.window_samples(params)

    order = sort_order(sp["i"].to_numpy())  # sample order, nearly always already so
    t_abs = sp["t"].to_numpy(dtype=float)[order]
    pos = matrix(sp, ["x", "y", "z"], order=order)
    raw = matrix(sp, ["raw_x", "raw_y", "raw_z"], order=order)
    mouth_dist = np.linalg.norm(raw - T_wm[:3, 3], axis=1)   # |T_mouth^-1 p| = |p - mouth origin|
    plate = (float(surf["plate_u"]), float(surf["plate_v"]), float(surf["plate_r"]))
    surf_idx, surf_dist = fork_surface_distance(pos, T_wc, cam, plate, surface_mm, window)
    if len(surf_idx) == 0:
        return {**_empty(), "exclusions": trial_exclusion(
            trial, "never_over_plate", 0, "> 0 samples",
            "the fork tip never projects into the plate circle with a valid depth (never picked up the fork)")}

    t0 = float(trial["t_start"])
    rel = t_abs - t0
    seg = segment_times(rel, pos, mouth_dist, surf_idx, surf_dist, params)
    times = {"start": 0.0 if seg["i_start"] < 0 else rel[seg["i_start"]],
             "contact": rel[seg["i_contact"]], "extraction": rel[seg["i_extraction"]], "end": rel[seg["i_end"]]}
    # absolute times are the recorded sample times (t0 + rel(t) == t exactly: t - t0 is exact in floating point)
    absolute = {k: t0 + v if seg[f"i_{k}"] < 0 else t_abs[seg[f"i_{k}"]] for k, v in times.items()}
    pc_window, pc, pe = pose_after(t_abs, [absolute["contact"] - params["schema_window"], absolute["contact"],
                                           absolute["extraction"]])
    pend = pose_after(t_abs, absolute["end"], last_if_none=True)[0]

    warnings = []
    if seg["start_rule"] != "stationary":
        warnings.append(f"no stationary window: start from {seg['start_rule']}")
    if seg["i_contact"] > seg["i_crop"]:
        warnings.append("contact after the closest approach to the mouth")
    for name, a, b in (("approach", "start", "contact"), ("grasp", "contact", "extraction"),
                       ("extraction", "extraction", "end")):
        d = times[b] - times[a]
        if d <= 0:
            warnings.append(f"{'zero' if d == 0 else 'negative'} {name} duration")
    row = {
        "trial_id": trial["trial_id"], "t_start": t0, **times,
        "t_action_start": absolute["start"], "t_contact": absolute["contact"],
        "t_extraction": absolute["extraction"], "t_action_end": absolute["end"],
        **{k: seg[k] for k in ("i_start", "i_contact", "i_extraction", "i_end", "i_crop")},
        "pose_contact_window": int(pc_window), "pose_contact": int(pc), "pose_extraction": int(pe),
        "pose_end": int(pend),
        "start_rule": seg["start_rule"], "start_motion": seg["start_motion"], "contact_rule": seg["contact_rule"],
        "contact_distance": seg["contact_distance"], "n_surface_samples": int(len(surf_idx)),
        "warnings": "; ".join(warnings),
    }
    return {"segments": frame([row], COLUMNS)}
