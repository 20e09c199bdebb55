"""Writes SynthTrials in the published CSV/PNG/JPG layout (the published dataset's layout).

Headers are the ones the dataset's own export script writes; only their first cells are load-bearing.
"""
from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from stages.common.synth.model import Camera, SynthTrial

WRENCH_POSE_HEADER = [
    "Time (sec)", "Force X (N)", "Force Y (N)", "Force Z (N)", "Torque X (Nm)", "Torque Y (Nm)", "Torque Z (Nm)",
    "Forktip Pose X (m)", "Forktip Pose Y (m)", "Forktip Pose Z (m)",
    "Forktip Pose Roll (rad)", "Forktip Pose Pitch (rad)", "Forktip Pose Yaw (rad)",
]
STATIC_HEADER = ["Parent Frame", "Child Frame", "Transform X (m)", "Transform Y (m)", "Transform Z (m)",
                 "Transform Roll (rad)", "Transform Pitch (rad)", "Transform Yaw (rad)"]
CAMERA_HEADER = ["Frame ID", "Width", "Height", "Distortion Model", "Fx", "Fy", "Cx", "Cy"]
JPEG_QUALITY = 92
# Fast zlib level with run-length matching: the 16-bit noisy depth encodes in ~half the time of level 3 and smaller.
PNG_PARAMS = [cv2.IMWRITE_PNG_COMPRESSION, 1, cv2.IMWRITE_PNG_STRATEGY, cv2.IMWRITE_PNG_STRATEGY_RLE]


def _fmt(values: np.ndarray, spec: str) -> np.ndarray:
    out = np.char.mod(spec, values)
    out[~np.isfinite(values)] = ""
    return out


def write_camera(root: Path, cam: Camera) -> Path:
    path = Path(root) / "camera_intrinsics.csv"
    path.parent.mkdir(parents=True, exist_ok=True)
    row = [cam.frame_id, str(cam.width), str(cam.height), cam.distortion, repr(float(cam.fx)), repr(float(cam.fy)),
           repr(float(cam.cx)), repr(float(cam.cy))]
    path.write_text(",".join(CAMERA_HEADER) + "\n" + ",".join(row) + "\n")
    return path


def wrenches_poses_text(trial: SynthTrial) -> str:
    """Wrench rows (cols 1-6) and pose rows (cols 7-12) interleaved by time; a wrench goes first on a tie."""
    w, p = trial.wrenches, trial.poses
    nw, npo = len(w), len(p)
    t = np.concatenate([w["t"].to_numpy(float), p["t"].to_numpy(float)])
    data = np.full((nw + npo, 12), np.nan)
    data[:nw, :6] = w[["fx", "fy", "fz", "tx", "ty", "tz"]].to_numpy(float)
    data[nw:, 6:] = p[["x", "y", "z", "roll", "pitch", "yaw"]].to_numpy(float)
    kind = np.concatenate([np.zeros(nw), np.ones(npo)])
    order = np.lexsort((kind, t))
    cols = [_fmt(t[order], "%.6f")] + [_fmt(data[order, i], "%.9g") for i in range(12)]
    lines = [",".join(WRENCH_POSE_HEADER)]
    body = cols[0]
    for c in cols[1:]:
        body = np.char.add(np.char.add(body, ","), c)
    lines.extend(body.tolist())
    return "\n".join(lines) + "\n"


def static_text(trial: SynthTrial) -> str:
    s = trial.static
    lines = [",".join(STATIC_HEADER)]
    for r in s.itertuples(index=False):
        lines.append(",".join([r.parent, r.child] + ["%.9g" % v for v in (r.x, r.y, r.z, r.roll, r.pitch, r.yaw)]))
    return "\n".join(lines) + "\n"


def write_trial(root: Path, trial: SynthTrial) -> list[Path]:
    """root/subject{N}_{food}/{trial}_wrenches_poses.csv, {trial}_static_transforms.csv, {trial}/{stamp}_rgb.jpg|_depth.png"""
    folder = Path(root) / f"subject{trial.participant}_{trial.food}"
    img_dir = folder / str(trial.trial)
    img_dir.mkdir(parents=True, exist_ok=True)
    written = []
    p = folder / f"{trial.trial}_wrenches_poses.csv"
    p.write_text(wrenches_poses_text(trial))
    written.append(p)
    p = folder / f"{trial.trial}_static_transforms.csv"
    p.write_text(static_text(trial))
    written.append(p)
    for stamp, bgr, depth in trial.images:
        ok, buf = cv2.imencode(".jpg", bgr, [cv2.IMWRITE_JPEG_QUALITY, JPEG_QUALITY])
        assert ok
        p = img_dir / f"{int(stamp)}_rgb.jpg"
        p.write_bytes(buf.tobytes())
        written.append(p)
        ok, buf = cv2.imencode(".png", depth.astype(np.uint16), PNG_PARAMS)
        assert ok
        p = img_dir / f"{int(stamp)}_depth.png"
        p.write_bytes(buf.tobytes())
        written.append(p)
    return written
