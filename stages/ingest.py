"""Ingest: one trial's raw tables (from pipeline.raw, either layout) -> validated Parquet-ready tables.

Readers only parse; this stage decides. A trial with any fatal problem is excluded with the file, the rule and the value;
otherwise its poses are turned into the robot's fork-tip convention and every table gets the trial key.
"""
from __future__ import annotations

import numpy as np
import pandas as pd
from scipy.spatial.transform import Rotation

from stages.common import frames
from stages.common.exclusions import exclusion
from stages.common.schema import normalise_food

STAGE = {
    "name": "ingest",
    "inputs": ["raw"],
    "outputs": ["trials", "poses", "wrenches", "static_transforms", "camera", "images", "image_index"],
    "params": {
        "required_static_frames": ["camera_color_optical_frame", "MouthBody"],
        "static_parent": "world",
        "topics": {},  # MCAP topic mapping overrides (defaults: pipeline/raw/topics.toml)
    },
    "per_trial": True,
}

POSE_COLUMNS = ["trial_id", "t", "x", "y", "z", "qx", "qy", "qz", "qw", "rx", "ry", "rz"]
WRENCH_COLUMNS = ["trial_id", "t", "fx", "fy", "fz", "tx", "ty", "tz"]
OUTPUT_COLUMNS = {  # what each table holds, also when every trial was excluded
    "trials": ["trial_id", "participant", "food", "food_raw", "trial", "source", "path", "n_poses", "n_wrenches",
               "n_rgb", "n_depth", "t_start", "t_end", "duration", "warnings"],
    "poses": POSE_COLUMNS,
    "wrenches": WRENCH_COLUMNS,
    "static_transforms": ["trial_id", "parent", "child", "x", "y", "z", "qx", "qy", "qz", "qw"],
    "camera": ["trial_id", "width", "height", "fx", "fy", "cx", "cy"],
    "images": ["trial_id", "kind", "stamp", "t", "width", "height", "encoded"],
    "image_index": ["trial_id", "kind", "stamp", "t", "ref"],
}


def _exclusion(trial_id, path, rule, file="", value="", reason=""):
    return {"exclusions": pd.DataFrame([exclusion(trial_id, rule, reason or rule.replace("_", " "), file or path, value)])}


def _check_series(t: np.ndarray, name: str):
    """First problem with a time series, or None."""
    if len(t) == 0:
        return f"no_{name}", "0 samples"
    d = np.diff(t)
    if (d < 0).any():
        i = int(np.argmax(d < 0))
        return "non_monotonic_time", f"{name} sample {i + 1}: {t[i + 1]!r} after {t[i]!r}"
    return None


def run(tables: dict[str, pd.DataFrame], params: dict) -> dict[str, pd.DataFrame]:
    # Checks and outputs work on plain numpy columns, and every output is built once: pandas' per-call overhead on
    # these small tables, not the arithmetic, is what a trial costs here.
    info = tables["raw_trial"].iloc[0]
    tid, path = info["trial_id"], info["path"]
    if info.get("duplicate_of", ""):
        return _exclusion(tid, path, "duplicate_trial", value=info["duplicate_of"],
                          reason=f"same trial already read from {info['duplicate_of']}")
    problems = tables["raw_problems"]
    fatal = problems[problems["fatal"].astype(bool)] if len(problems) else problems
    if len(fatal):
        p = fatal.iloc[0]
        return _exclusion(tid, path, p["rule"], file=p["file"], value=p["value"],
                          reason="; ".join(f"{r.rule}: {r.value}" for r in fatal.itertuples()))

    series = {}  # name -> {column: float array}
    for name in ("poses", "wrenches"):
        df = tables[f"raw_{name}"]
        values = df.to_numpy(dtype=float)
        if len(values) and not np.isfinite(values).all():
            r, c = np.argwhere(~np.isfinite(values))[0]
            return _exclusion(tid, path, "nan_value", value=f"{name} sample {r}, column {df.columns[c]}")
        series[name] = dict(zip(df.columns, values.T))
        bad = _check_series(series[name]["t"], name)
        if bad:
            return _exclusion(tid, path, bad[0], value=bad[1])
    poses, wrenches = series["poses"], series["wrenches"]

    static = tables["raw_static"]
    static_values = np.column_stack([static[c].to_numpy(dtype=float) for c in ("x", "y", "z", "qx", "qy", "qz", "qw")])
    pose_q = np.column_stack([poses[c] for c in ("qx", "qy", "qz", "qw")])
    for name, q in (("poses", pose_q), ("static transforms", static_values[:, 3:])):
        if len(q) and (np.linalg.norm(q, axis=1) < 1e-9).any():
            i = int(np.argmax(np.linalg.norm(q, axis=1) < 1e-9))
            return _exclusion(tid, path, "bad_quaternion", value=f"{name} row {i}: zero-norm quaternion")

    have = set(static["child"].to_numpy()[static["parent"].to_numpy() == params["static_parent"]])
    missing = [f for f in params["required_static_frames"] if f not in have]
    if missing:
        return _exclusion(tid, path, "missing_static_frame", value=",".join(missing))
    if not np.isfinite(static_values).all():
        return _exclusion(tid, path, "nan_value", value="static transforms")

    camera = tables["raw_camera"]
    cam = {c: camera[c].to_numpy(dtype=float) for c in ("width", "height", "fx", "fy", "cx", "cy")}
    if len(camera) != 1 or not all(((cam[c] > 0) & np.isfinite(cam[c])).all() for c in ("fx", "fy", "width", "height")):
        return _exclusion(tid, path, "missing_camera", value=f"{len(camera)} intrinsics rows")

    images = tables["raw_images"]
    img = {c: images[c].to_numpy() for c in ("kind", "stamp", "t", "ref", "encoded", "width", "height", "error")}
    first = {}  # kind -> row of its earliest image
    for kind in ("rgb", "depth"):
        rows = np.flatnonzero(img["kind"] == kind)
        if len(rows) == 0:
            return _exclusion(tid, path, "missing_image", value=kind)
        i = rows[np.argmin(img["stamp"][rows])]  # the first of equal stamps, as a stable sort would give
        if img["error"][i] or img["encoded"][i] is None:
            return _exclusion(tid, path, "unreadable_image", file=img["ref"][i], value=img["error"][i] or "no data")
        first[kind] = i

    # Robot fork-tip convention: R_robot = R_file * Rz(+90 deg); keep XYZ Euler too (the reference filters those).
    rot = frames.robot_fork_rotation(Rotation.from_quat(pose_q))
    q, e = rot.as_quat(), frames.xyz_euler(rot)
    pose_out = pd.DataFrame({
        "trial_id": tid, "t": poses["t"], "x": poses["x"], "y": poses["y"], "z": poses["z"],
        "qx": q[:, 0], "qy": q[:, 1], "qz": q[:, 2], "qw": q[:, 3], "rx": e[:, 0], "ry": e[:, 1], "rz": e[:, 2],
    })
    wrench_out = pd.DataFrame({"trial_id": tid, **{c: wrenches[c] for c in WRENCH_COLUMNS[1:]}})
    first_img_t = min(float(img["t"][first["rgb"]]), float(img["t"][first["depth"]]))
    t_start = min(float(poses["t"][0]), float(wrenches["t"][0]), first_img_t)
    t_end = max(float(poses["t"][-1]), float(wrenches["t"][-1]), float(images["t"].max()))
    trial_row = pd.DataFrame({
        "trial_id": [tid], "participant": [int(info["participant"])], "food": [normalise_food(info["food_raw"])],
        "food_raw": [info["food_raw"]], "trial": [int(info["trial"])], "source": [info["source"]], "path": [path],
        "n_poses": [len(pose_out)], "n_wrenches": [len(wrench_out)],
        "n_rgb": [int((img["kind"] == "rgb").sum())], "n_depth": [int((img["kind"] == "depth").sum())],
        "t_start": [t_start], "t_end": [t_end], "duration": [t_end - t_start],
        "warnings": ["; ".join(f"{r.rule}: {r.value}" for r in problems.itertuples()) if len(problems) else ""],
    })
    static_out = pd.DataFrame({"trial_id": tid, "parent": static["parent"].to_numpy(),
                               "child": static["child"].to_numpy(),
                               **dict(zip(["x", "y", "z", "qx", "qy", "qz", "qw"], static_values.T))})
    camera_out = pd.DataFrame({"trial_id": tid, "width": camera["width"].astype(int).to_numpy(),
                               "height": camera["height"].astype(int).to_numpy(),
                               **{c: cam[c] for c in ("fx", "fy", "cx", "cy")}})
    image_rows = pd.DataFrame({
        "trial_id": tid, "kind": list(first), "stamp": [int(img["stamp"][i]) for i in first.values()],
        "t": [float(img["t"][i]) for i in first.values()], "width": [int(img["width"][i]) for i in first.values()],
        "height": [int(img["height"][i]) for i in first.values()],
        "encoded": [bytes(img["encoded"][i]) for i in first.values()],
    })
    index = pd.DataFrame({"trial_id": tid, "kind": img["kind"], "stamp": images["stamp"].astype("int64").to_numpy(),
                          "t": img["t"].astype(float), "ref": img["ref"]})
    return {"trials": trial_row, "poses": pose_out, "wrenches": wrench_out, "static_transforms": static_out,
            "camera": camera_out, "images": image_rows, "image_index": index}
