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

    poses, wrenches = tables["raw_poses"], tables["raw_wrenches"]
    for name, df in (("poses", poses), ("wrenches", wrenches)):
        values = df.drop(columns=[]).to_numpy(dtype=float)
        if len(values) and not np.isfinite(values).all():
            r, c = np.argwhere(~np.isfinite(values))[0]
            return _exclusion(tid, path, "nan_value", value=f"{name} sample {r}, column {df.columns[c]}")
        bad = _check_series(df["t"].to_numpy(dtype=float), name)
        if bad:
            return _exclusion(tid, path, bad[0], value=bad[1])

    for name, df in (("poses", poses), ("static transforms", tables["raw_static"])):
        q = df[["qx", "qy", "qz", "qw"]].to_numpy(dtype=float)
        if len(q) and (np.linalg.norm(q, axis=1) < 1e-9).any():
            i = int(np.argmax(np.linalg.norm(q, axis=1) < 1e-9))
            return _exclusion(tid, path, "bad_quaternion", value=f"{name} row {i}: zero-norm quaternion")

    static = tables["raw_static"]
    have = set(static.loc[static["parent"] == params["static_parent"], "child"])
    missing = [f for f in params["required_static_frames"] if f not in have]
    if missing:
        return _exclusion(tid, path, "missing_static_frame", value=",".join(missing))
    if not np.isfinite(static[["x", "y", "z", "qx", "qy", "qz", "qw"]].to_numpy(dtype=float)).all():
        return _exclusion(tid, path, "nan_value", value="static transforms")

    camera = tables["raw_camera"]
    if len(camera) != 1 or not (camera[["fx", "fy", "width", "height"]].to_numpy(dtype=float) > 0).all():
        return _exclusion(tid, path, "missing_camera", value=f"{len(camera)} intrinsics rows")

    images = tables["raw_images"]
    first = {}
    for kind in ("rgb", "depth"):
        of_kind = images[images["kind"] == kind]
        if of_kind.empty:
            return _exclusion(tid, path, "missing_image", value=kind)
        row = of_kind.sort_values("stamp", kind="stable").iloc[0]
        if row["error"] or row["encoded"] is None:
            return _exclusion(tid, path, "unreadable_image", file=row["ref"], value=row["error"] or "no data")
        first[kind] = row

    # Robot fork-tip convention: R_robot = R_file * Rz(+90 deg); keep XYZ Euler too (the reference filters those).
    rot = frames.robot_fork_rotation(Rotation.from_quat(poses[["qx", "qy", "qz", "qw"]].to_numpy(dtype=float)))
    q, e = rot.as_quat(), frames.xyz_euler(rot)
    pose_out = pd.DataFrame({
        "trial_id": tid, "t": poses["t"].to_numpy(dtype=float),
        "x": poses["x"].to_numpy(dtype=float), "y": poses["y"].to_numpy(dtype=float),
        "z": poses["z"].to_numpy(dtype=float),
        "qx": q[:, 0], "qy": q[:, 1], "qz": q[:, 2], "qw": q[:, 3], "rx": e[:, 0], "ry": e[:, 1], "rz": e[:, 2],
    })
    wrench_out = wrenches.astype(float).assign(trial_id=tid)[WRENCH_COLUMNS]
    first_img_t = min(float(first["rgb"]["t"]), float(first["depth"]["t"]))
    t_start = min(float(poses["t"].iloc[0]), float(wrenches["t"].iloc[0]), first_img_t)
    t_end = max(float(poses["t"].iloc[-1]), float(wrenches["t"].iloc[-1]), float(images["t"].max()))
    trial_row = pd.DataFrame([{
        "trial_id": tid, "participant": int(info["participant"]), "food": normalise_food(info["food_raw"]),
        "food_raw": info["food_raw"], "trial": int(info["trial"]), "source": info["source"], "path": path,
        "n_poses": len(pose_out), "n_wrenches": len(wrench_out),
        "n_rgb": int((images["kind"] == "rgb").sum()), "n_depth": int((images["kind"] == "depth").sum()),
        "t_start": t_start, "t_end": t_end, "duration": t_end - t_start,
        "warnings": "; ".join(f"{r.rule}: {r.value}" for r in problems.itertuples()) if len(problems) else "",
    }])
    static_out = static.assign(trial_id=tid)[["trial_id", "parent", "child", "x", "y", "z", "qx", "qy", "qz", "qw"]]
    camera_out = camera.assign(trial_id=tid)[["trial_id", "width", "height", "fx", "fy", "cx", "cy"]].astype(
        {"width": int, "height": int, "fx": float, "fy": float, "cx": float, "cy": float})
    image_rows = pd.DataFrame([{
        "trial_id": tid, "kind": k, "stamp": int(r["stamp"]), "t": float(r["t"]), "width": int(r["width"]),
        "height": int(r["height"]), "encoded": bytes(r["encoded"]),
    } for k, r in first.items()])
    index = images.assign(trial_id=tid)[["trial_id", "kind", "stamp", "t", "ref"]].astype({"stamp": "int64",
                                                                                         "t": float})
    return {"trials": trial_row, "poses": pose_out, "wrenches": wrench_out, "static_transforms": static_out,
            "camera": camera_out, "images": image_rows, "image_index": index}
