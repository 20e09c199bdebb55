"""Smooth: median-filter the fork-tip poses of one trial (Appendix B "Pre-processing", as the released extraction script does it).

Output `smoothed_poses`, one row per recorded pose of the trial, in time order:
    trial_id
    i                  sample index within the trial (0..n-1); segments' i_* / pose_* columns point at it
    t                  UNIX s (unchanged)
    x, y, z            median-filtered fork-tip position, world frame (+Y up), m
    rx, ry, rz         median-filtered intrinsic XYZ Euler angles (robot fork-tip convention); rx and rz were made
                       continuous first, so they may leave (-pi, pi]: they are the reference's working angles
    qx, qy, qz, qw     the rotation of (rx, ry, rz), for consumers that prefer quaternions
    raw_x, raw_y, raw_z, raw_rx, raw_ry, raw_rz   the pose as recorded (angles not made continuous), for the
                       distance to the mouth (the reference uses raw positions there) and for plots

The reference filters each of x, y, z, roll, pitch, yaw separately with scipy.ndimage.median_filter over
int(expected_hz / window_hz) samples (16 at 50 Hz, mode "reflect"), counting samples, not seconds, after
undoing 2 pi wraps of roll and yaw with its own rule (frames.unwrap_jumps).
"""
from __future__ import annotations

import numpy as np
import pandas as pd

from stages.common import frames, signal
from stages.common.tables import matrix, sort_order

STAGE = {
    "name": "smooth",
    "inputs": ["poses", "trials"],
    "outputs": ["smoothed_poses"],
    "params": {
    },
    "fan_out_by": "trial_id",
    "partitioned": True,   # its tables grow with the trials: parts written by the workers
    "fan_out_from": "trials",
    "shared": ["expected_hz", "window_hz", "continuity_threshold"],   # window = int(expected_hz / window_hz)
    "versions": ["scipy"],
}

COLUMNS = ["trial_id", "i", "t", "x", "y", "z", "rx", "ry", "rz", "qx", "qy", "qz", "qw",
           "raw_x", "raw_y", "raw_z", "raw_rx", "raw_ry", "raw_rz"]


def smooth_pose_arrays(xyz: np.ndarray, euler: np.ndarray, window: int, threshold: float) -> tuple:
    """(N, 3) positions and (N, 3) XYZ Euler angles -> filtered positions and filtered continuous angles."""
    ang = np.array(euler, dtype=float, copy=True)
    ang[:, 0] = frames.unwrap_jumps(ang[:, 0], threshold)
    ang[:, 2] = frames.unwrap_jumps(ang[:, 2], threshold)
    return median_columns(np.asarray(xyz, dtype=float), window), median_columns(ang, window)


def median_columns(a: np.ndarray, window: int) -> np.ndarray:
    """median_filter(a, size=(window, 1)): each column on its own, exactly one 1-D median filter per coordinate.

    scipy's 1-D routine (taken for 1-D input) is ~5x faster than the n-D one, and picks the same sample except on
    a tie of 0.0 with -0.0 or around NaN: a column holding either keeps the n-D call, so results never depend on it.
    Boundaries are scipy's "reflect", also for an input shorter than the window (stages.common.signal.median).
    """
    out = np.empty_like(a)
    for k in range(a.shape[1]):  # the coordinates, not the samples
        col = np.ascontiguousarray(a[:, k])
        if np.isnan(col).any() or np.signbit(col[col == 0]).any():
            out[:, k] = signal.median(col[:, None], window)[:, 0]
        else:
            out[:, k] = signal.median(col, window)
    return out


def run(tables: dict[str, pd.DataFrame], params: dict) -> dict[str, pd.DataFrame]:
    trial_id = tables["trials"]["trial_id"].iloc[0]
    poses = tables["poses"]
    if poses.empty:
        return {"smoothed_poses": pd.DataFrame(columns=COLUMNS),
                "exclusions": pd.DataFrame([{"trial_id": trial_id, "rule": "no_poses",
                                             "file": _path(tables), "value": "0", "threshold": "",
                                             "reason": "no fork-tip poses to smooth"}])}
    t = poses["t"].to_numpy(dtype=float)
    order = sort_order(t)  # time order (stable), nearly always already so
    t = t[order]
    xyz, euler = matrix(poses, ["x", "y", "z"], order=order), matrix(poses, ["rx", "ry", "rz"], order=order)
    sx, se = smooth_pose_arrays(xyz, euler, signal.window_samples(params), params["continuity_threshold"])
    q = frames.from_xyz_euler(se).as_quat()
    out = pd.DataFrame({  # in COLUMNS order
        "trial_id": trial_id, "i": np.arange(len(t)), "t": t,
        "x": sx[:, 0], "y": sx[:, 1], "z": sx[:, 2], "rx": se[:, 0], "ry": se[:, 1], "rz": se[:, 2],
        "qx": q[:, 0], "qy": q[:, 1], "qz": q[:, 2], "qw": q[:, 3],
        "raw_x": xyz[:, 0], "raw_y": xyz[:, 1], "raw_z": xyz[:, 2],
        "raw_rx": euler[:, 0], "raw_ry": euler[:, 1], "raw_rz": euler[:, 2],
    })
    return {"smoothed_poses": out}


def _path(tables) -> str:
    trials = tables["trials"]
    return str(trials["path"].iloc[0]) if "path" in trials else ""
