"""Ingest: one trial's raw tables (from stages.common.raw, either layout) -> validated Parquet-ready tables.

Readers only parse; this stage decides. A trial with any fatal problem is excluded with the file, the rule and the value;
otherwise its poses are turned into the robot's fork-tip convention and every table gets the trial key. Every
exclusion names a file on disk: the reader's file for reader problems, else the trial's data file (the
wrenches_poses CSV or the .mcap), its static-transforms CSV, camera_intrinsics.csv or the image, whichever held the
offending value.

Rules, in order (the first that fires is the trial's one exclusion row):
  duplicate_trial       a second recording of a kept (participant, food, trial); value: the kept copy's file
  (reader rules)        unrecognised_layout, not_regular_file, missing_file, bad_header (naming the column), ...
                        (stages/common/raw/csv_layout.py, mcap_layout.py)
  nan_value, non_finite a NaN / an infinite sample in poses or wrenches
  repeated_timestamp    two consecutive samples with the same time but different values (which one is right is not
                        knowable). Consecutive samples repeated exactly (same time, same values: a row written twice)
                        are dropped instead, and the trial's `warnings` says how many ("repeated_samples: ...");
                        param repeated_samples = "exclude" makes them an exclusion (rule repeated_samples), "keep"
                        keeps every sample as recorded (as the paper's script read them), with the note.
  non_monotonic_time    time going backwards
  too_short             fewer fork-tip poses than the smoothing window / no wrench
  time_out_of_range     poses and wrenches spanning more than max_trial_duration_s
  force_out_of_range, torque_out_of_range   |F| or |tau| of a wrench sample beyond the F/T sensor's range
  outside_capture_volume  a fork-tip pose or a static transform outside the motion-capture volume
  fork_speed_out_of_range  the fork tip moving faster than max_fork_speed_m_s between consecutive poses
                        (time steps shorter than 10 ms count as 10 ms, so timing jitter cannot make a speed)
  bad_quaternion, missing_static_frame, missing_camera, missing_image
  unreadable_image      the first RGB or depth image's header does not read, a PNG chunk's CRC is wrong (a truncated
                        or damaged file), or the depth image is not 16-bit single-channel. The pixels are not decoded
                        here (first_frame decodes the two it uses): compressed data that is corrupt under valid CRCs
                        is first_frame's exclusion (rule no_image), naming the same file.

Physical ranges (parameters; defaults chosen so that no clean trial comes near them): the F/T range is
|F| <= 1000 N and |tau| <= 10 N*m per sample (the largest grasp-phase |F| in the paper's data is ~179 N, twice its
largest Grasp_Force_Threshold; its largest |tau| ~0.17 N*m; the synthetic sets peak at 134 N and 0.08 N*m); the capture
volume is +-5 m on every axis of the motion-capture world (fork tips and static frames there lie within 0.6 m of the
origin); the fork's speed is at most 10 m/s (the paper's fastest mean extraction speed is 0.76 m/s, the synthetic
sets' fastest sample-to-sample speed 1.0 m/s).
"""
from __future__ import annotations

from pathlib import PurePath

import numpy as np
import pandas as pd
from scipy.spatial.transform import Rotation

from stages.common import frames, signal
from stages.common.exclusions import exclusion
from stages.common.schema import normalise_food

STAGE = {
    "name": "ingest",
    "inputs": ["raw"],
    "outputs": ["trials", "poses", "wrenches", "static_transforms", "camera", "images", "image_index"],
    "params": {
        "topics": {},  # MCAP topic mapping overrides (defaults: stages/common/raw/topics.toml)
        # physical ranges: a sample outside them excludes the trial (see the module docstring for the defaults)
        "max_force_n": 1000.0,            # |F| per wrench sample (F/T sensor range)
        "max_torque_nm": 10.0,            # |tau| per wrench sample
        "capture_volume_m": [[-5.0, 5.0], [-5.0, 5.0], [-5.0, 5.0]],   # [min, max] of world x, y, z
        "max_fork_speed_m_s": 10.0,       # between consecutive fork-tip poses
        "max_trial_duration_s": 3600.0,   # span of the pose and wrench times
        # consecutive samples repeated exactly: "drop" (with a note in trials.warnings), "exclude" the trial
        # (rule repeated_samples), or "keep" them as recorded (what the paper's script did; noted too)
        "repeated_samples": "drop",
    },
    "fan_out_by": "trial_id",
    "partitioned": True,   # its tables grow with the trials: parts written by the workers
    "nonempty": {"trials": "no trial was accepted by ingest"},
    "choices": {"repeated_samples": ["drop", "exclude", "keep"]},
    # a trial needs world -> camera and world -> mouth (the stationary objects' poses)
    # expected_hz, window_hz: a trial with fewer poses than the smoothing window (signal.window_samples) is excluded
    "shared": ["world_frame", "camera_frame", "mouth_frame", "expected_hz", "window_hz"],
    # image header checks, raw MCAP images' PNG, MCAP decoding
    "versions": ["pillow", "opencv-python-headless", "mcap", "mcap-ros2-support"],
}

POSE_COLUMNS = ["trial_id", "t", "x", "y", "z", "qx", "qy", "qz", "qw", "rx", "ry", "rz"]
WRENCH_COLUMNS = ["trial_id", "t", "fx", "fy", "fz", "tx", "ty", "tz"]
OUTPUT_COLUMNS = {  # what each table holds, also when every trial was excluded
    "trials": ["trial_id", "participant", "food", "food_raw", "trial", "source", "path", "file", "n_poses", "n_wrenches",
               "n_rgb", "n_depth", "t_start", "t_end", "duration", "warnings"],
    "poses": POSE_COLUMNS,
    "wrenches": WRENCH_COLUMNS,
    "static_transforms": ["trial_id", "parent", "child", "x", "y", "z", "qx", "qy", "qz", "qw"],
    "camera": ["trial_id", "width", "height", "fx", "fy", "cx", "cy"],
    "images": ["trial_id", "kind", "stamp", "t", "width", "height", "encoded"],
    "image_index": ["trial_id", "kind", "stamp", "t", "ref"],
}


def _exclusion(trial_id, file, rule, value="", reason="", threshold=""):
    return {"exclusions": pd.DataFrame([exclusion(trial_id, rule, reason or rule.replace("_", " "), file, value,
                                                  threshold)])}


def _num(x) -> str:
    """A number as a person reads it (not np.float64(...))."""
    return f"{float(x):.6g}"


def _files(info) -> dict:
    """The file each table came from: the MCAP for everything, or the CSV layout's own files."""
    main = str(info.get("file", "") or info["path"])
    if info["source"] != "csv":
        return {"series": main, "static": main, "camera": main}
    static = main[: -len("_wrenches_poses.csv")] + "_static_transforms.csv" if main.endswith(
        "_wrenches_poses.csv") else main
    return {"series": main, "static": static, "camera": _beside(main, 2, "camera_intrinsics.csv")}


def _beside(file: str, up: int, name: str) -> str:
    """`name` in the folder `up` levels above `file`, a path or a URL (PurePath would fold a URL's "//")."""
    if "://" in file:
        return f"{file.rsplit('/', up)[0]}/{name}"
    parent = PurePath(file)
    for _ in range(up):
        parent = parent.parent
    return str(parent / name)


def _check_series(t: np.ndarray, name: str):
    """First problem with a time series, or None."""
    if len(t) == 0:
        return f"no_{name}", "0 samples"
    d = np.diff(t)
    if (d < 0).any():
        i = int(np.argmax(d < 0))
        return "non_monotonic_time", f"{name} sample {i + 1}: {_num(t[i + 1])} after {_num(t[i])}"
    return None


def _drop_repeats(values: np.ndarray, columns, name: str, mode: str = "drop"):
    """(values without exact consecutive repeats, note, problem): a row equal to the one before it is dropped (a
    row written twice; mode "drop"), or excludes the trial ("exclude"), or is kept ("keep"); equal times with
    different values are a problem (rule, value) unless mode is "keep"."""
    if len(values) < 2:
        return values, "", None
    same_t = values[1:, 0] == values[:-1, 0]
    if not same_t.any():
        return values, "", None
    same_row = (values[1:] == values[:-1]).all(axis=1)
    n = int(same_row.sum())
    if mode == "keep":
        return values, f"repeated_samples: {int(same_t.sum())} {name} rows share the time before them, kept", None
    clash = same_t & ~same_row
    if clash.any():
        i = int(np.argmax(clash)) + 1
        j = int(np.argmax(values[i] != values[i - 1]))
        return values, "", ("repeated_timestamp", f"{name} samples {i - 1} and {i} at t = {float(values[i, 0])!r} "
                            f"differ in {columns[j]}: {_num(values[i - 1, j])} vs {_num(values[i, j])}")
    if mode == "exclude":
        i = int(np.argmax(same_row)) + 1
        return values, "", ("repeated_samples", f"{n} {name} rows repeated exactly, first: sample {i} at "
                            f"t = {float(values[i, 0])!r}")
    keep = np.concatenate([[True], ~same_row])
    return values[keep], f"repeated_samples: {n} {name} rows repeated exactly, dropped", None


def _out_of_range(series: dict, static_values: np.ndarray, p: dict):
    """The first sample outside the physical ranges: (rule, which file key, value, threshold) or None."""
    w, ps = series["wrenches"], series["poses"]
    for rule, cols, bound in (("force_out_of_range", ("fx", "fy", "fz"), p["max_force_n"]),
                              ("torque_out_of_range", ("tx", "ty", "tz"), p["max_torque_nm"])):
        with np.errstate(over="ignore"):  # 1e308 squared is inf, which is out of range all the same
            mag = np.sqrt(sum(w[c] ** 2 for c in cols))
        if (mag > bound).any():
            i = int(np.argmax(mag > bound))
            parts = ", ".join(_num(w[c][i]) for c in cols)
            return rule, "series", (f"wrench sample {i} at t = {float(w['t'][i])!r}: "
                                    f"|{cols[0][0].upper()}| = {_num(mag[i])} ({', '.join(cols)} = {parts})"), \
                f"{bound:g}"
    lo, hi = np.asarray(p["capture_volume_m"], dtype=float).T
    for what, key, xyz in (("pose", "series", np.column_stack([ps["x"], ps["y"], ps["z"]])),
                           ("static transform", "static", static_values[:, :3])):
        out = ((xyz < lo) | (xyz > hi)).any(axis=1)
        if out.any():
            i = int(np.argmax(out))
            return "outside_capture_volume", key, f"{what} {i}: ({', '.join(_num(v) for v in xyz[i])}) m", \
                f"x, y, z in {p['capture_volume_m']}"
    if len(ps["t"]) > 1:
        step = np.sqrt(np.diff(ps["x"]) ** 2 + np.diff(ps["y"]) ** 2 + np.diff(ps["z"]) ** 2)
        speed = step / np.maximum(np.diff(ps["t"]), 0.01)
        if (speed > p["max_fork_speed_m_s"]).any():
            i = int(np.argmax(speed > p["max_fork_speed_m_s"]))
            return "fork_speed_out_of_range", "series", \
                f"poses {i} -> {i + 1}: {_num(speed[i])} m/s ({_num(step[i])} m in {_num(np.diff(ps['t'])[i])} s)", \
                f"{p['max_fork_speed_m_s']:g} m/s"
    return None


class _Excluded(Exception):
    """A check that excludes the trial: carries the exclusion row's fields (file, rule, value, reason, threshold)."""

    def __init__(self, file, rule, value="", reason="", threshold=""):
        super().__init__(rule)
        self.row = (file, rule, value, reason, threshold)


def _notes(problems: pd.DataFrame) -> list[str]:
    """"rule: value" of every reader problem, in order (the trial's warnings and a fatal problem's reason)."""
    if not len(problems):
        return []
    return [f"{r}: {v}" if str(v) else f"{r}: {f}" if str(f) else str(r)
            for r, v, f in zip(problems["rule"].to_numpy(), problems["value"].to_numpy(),
                               problems["file"].to_numpy())]


def _reader_exclusion(info, files: dict, problems: pd.DataFrame) -> None:
    """A second copy of a kept trial, or the reader's first fatal problem (the reason lists every fatal one)."""
    if info.get("duplicate_of", ""):
        raise _Excluded(files["series"], "duplicate_trial", info["duplicate_of"],
                        f"{files['series']} is the same (participant, food, trial) as {info['duplicate_of']}, "
                        "which is the copy read")
    if len(problems):
        fatal = problems[problems["fatal"].astype(bool)]
        if len(fatal):
            p = fatal.iloc[0]
            raise _Excluded(p["file"] or files["series"], p["rule"], p["value"], "; ".join(_notes(fatal)))


def _series(tables: dict, files: dict, mode: str) -> tuple[dict, list[str]]:
    """{"poses" | "wrenches": {column: float array}} and the repeated-sample notes; raises on a non-finite value, a
    repeated timestamp with other values, time going backwards or an empty series."""
    series, notes = {}, []
    for name in ("poses", "wrenches"):
        df = tables[f"raw_{name}"]
        values = df.to_numpy(dtype=float)
        if len(values) and not np.isfinite(values).all():
            r, c = np.argwhere(~np.isfinite(values))[0]
            raise _Excluded(files["series"], "nan_value" if np.isnan(values[r, c]) else "non_finite",
                            f"{name} sample {r}, column {df.columns[c]}: {float(values[r, c])!r}")
        values, note, clash = _drop_repeats(values, list(df.columns), name, mode)
        if clash:
            raise _Excluded(files["series"], clash[0], clash[1])
        if note:
            notes.append(note)
        series[name] = dict(zip(df.columns, values.T))
        bad = _check_series(series[name]["t"], name)
        if bad:
            raise _Excluded(files["series"], bad[0], bad[1])
    return series, notes


def _check_span(series: dict, files: dict, p: dict) -> None:
    """Enough fork-tip poses for the smoothing window, and a recording no longer than max_trial_duration_s."""
    poses, wrenches = series["poses"], series["wrenches"]
    n = len(poses["t"])
    need = signal.window_samples(p)
    if n < need:
        raise _Excluded(files["series"], "too_short", f"{n} poses",
                        f"{n} fork-tip poses, fewer than the {need} the smoothing window needs", str(need))
    lo = min(poses["t"].min(), wrenches["t"].min())
    hi = max(poses["t"].max(), wrenches["t"].max())
    if hi - lo > p["max_trial_duration_s"]:
        raise _Excluded(files["series"], "time_out_of_range", f"times {float(lo)!r} .. {float(hi)!r}",
                        threshold=f"{p['max_trial_duration_s']:g} s")


def _check_static(series: dict, static: pd.DataFrame, files: dict, p: dict) -> tuple[np.ndarray, np.ndarray]:
    """(static transform values x..qw, fork-tip quaternions) after the quaternion, static-frame and range checks."""
    poses = series["poses"]
    static_values = np.column_stack([static[c].to_numpy(dtype=float) for c in ("x", "y", "z", "qx", "qy", "qz", "qw")])
    pose_q = np.column_stack([poses[c] for c in ("qx", "qy", "qz", "qw")])
    for name, key, q in (("poses", "series", pose_q), ("static transforms", "static", static_values[:, 3:])):
        if len(q):
            zero = np.linalg.norm(q, axis=1) < 1e-9
            if zero.any():
                raise _Excluded(files[key], "bad_quaternion", f"{name} row {int(np.argmax(zero))}: zero-norm quaternion")
    have = set(static["child"].to_numpy()[static["parent"].to_numpy() == p["world_frame"]])
    missing = [f for f in (p["camera_frame"], p["mouth_frame"]) if f not in have]
    if missing:
        raise _Excluded(files["static"], "missing_static_frame", ",".join(missing))
    if not np.isfinite(static_values).all():
        r, c = np.argwhere(~np.isfinite(static_values))[0]
        raise _Excluded(files["static"], "nan_value" if np.isnan(static_values[r, c]) else "non_finite",
                        f"static transform {r} ({static['child'].iloc[r]}): {float(static_values[r, c])!r}")
    bad = _out_of_range(series, static_values, p)
    if bad:
        raise _Excluded(files[bad[1]], bad[0], bad[2], threshold=bad[3])
    return static_values, pose_q


def _check_camera(camera: pd.DataFrame, files: dict) -> dict:
    """The one intrinsics row as {column: array}; raises unless fx, fy, width and height are finite and positive."""
    cam = {c: camera[c].to_numpy(dtype=float) for c in ("width", "height", "fx", "fy", "cx", "cy")}
    if len(camera) != 1 or not all(((cam[c] > 0) & np.isfinite(cam[c])).all() for c in ("fx", "fy", "width", "height")):
        raise _Excluded(files["camera"], "missing_camera", f"{len(camera)} intrinsics rows")
    return cam


def _first_images(img: dict, info, files: dict) -> dict:
    """{kind: row of its earliest image} for rgb and depth; raises when one is missing or could not be read."""
    first = {}
    for kind in ("rgb", "depth"):
        rows = np.flatnonzero(img["kind"] == kind)
        if len(rows) == 0:
            raise _Excluded(files["series"] if info["source"] != "csv" else
                            str(files["series"])[: -len("_wrenches_poses.csv")], "missing_image", kind)
        i = rows[np.argmin(img["stamp"][rows])]  # the first of equal stamps, as a stable sort would give
        if img["error"][i] or img["encoded"][i] is None:
            # the image file itself (CSV layout), or the MCAP with the image's topic@log_time in the value
            ref = str(img["ref"][i])
            if info["source"] == "csv":
                raise _Excluded(_beside(files["camera"], 1, ref), "unreadable_image",
                                img["error"][i] or "no data")
            raise _Excluded(files["series"], "unreadable_image", f"{ref}: {img['error'][i] or 'no data'}")
        first[kind] = i
    return first


def _outputs(tid, info, files, series, notes, problems, static, static_values, pose_q, camera, cam, images, img,
             first) -> dict[str, pd.DataFrame]:
    """The seven tables of an accepted trial, each built once from numpy columns."""
    poses, wrenches = series["poses"], series["wrenches"]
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
        "food_raw": [info["food_raw"]], "trial": [int(info["trial"])], "source": [info["source"]],
        "path": [info["path"]], "file": [files["series"]],
        "n_poses": [len(pose_out)], "n_wrenches": [len(wrench_out)],
        "n_rgb": [int((img["kind"] == "rgb").sum())], "n_depth": [int((img["kind"] == "depth").sum())],
        "t_start": [t_start], "t_end": [t_end], "duration": [t_end - t_start],
        "warnings": ["; ".join(_notes(problems) + notes)],
    })
    static_out = pd.DataFrame({"trial_id": tid, "parent": static["parent"].to_numpy(),
                               "child": static["child"].to_numpy(),
                               **dict(zip(["x", "y", "z", "qx", "qy", "qz", "qw"], static_values.T))})
    # width and height were checked finite and positive: the integer cast cannot fail
    camera_out = pd.DataFrame({"trial_id": tid, "width": cam["width"].astype(int), "height": cam["height"].astype(int),
                               **{c: cam[c] for c in ("fx", "fy", "cx", "cy")}})
    rows = list(first.values())
    image_rows = pd.DataFrame({
        "trial_id": tid, "kind": list(first), "stamp": [int(img["stamp"][i]) for i in rows],
        "t": [float(img["t"][i]) for i in rows], "width": [int(img["width"][i]) for i in rows],
        "height": [int(img["height"][i]) for i in rows], "encoded": [bytes(img["encoded"][i]) for i in rows],
    })
    index = pd.DataFrame({"trial_id": tid, "kind": img["kind"], "stamp": images["stamp"].astype("int64").to_numpy(),
                          "t": img["t"].astype(float), "ref": img["ref"]})
    return {"trials": trial_row, "poses": pose_out, "wrenches": wrench_out, "static_transforms": static_out,
            "camera": camera_out, "images": image_rows, "image_index": index}


def run(tables: dict[str, pd.DataFrame], params: dict) -> dict[str, pd.DataFrame]:
    # The checks in the module docstring's order, each a step that raises _Excluded with the trial's one exclusion
    # row; then the outputs. Checks and outputs work on plain numpy columns, and every output is built once: pandas'
    # per-call overhead on these small tables, not the arithmetic, is what a trial costs here.
    info = tables["raw_trial"].iloc[0]
    tid = info["trial_id"]
    files = _files(info)
    problems = tables["raw_problems"]
    try:
        _reader_exclusion(info, files, problems)
        series, notes = _series(tables, files, params["repeated_samples"])
        _check_span(series, files, params)
        static = tables["raw_static"]
        static_values, pose_q = _check_static(series, static, files, params)
        camera = tables["raw_camera"]
        cam = _check_camera(camera, files)
        images = tables["raw_images"]
        img = {c: images[c].to_numpy() for c in ("kind", "stamp", "t", "ref", "encoded", "width", "height", "error")}
        first = _first_images(img, info, files)
    except _Excluded as ex:
        file, rule, value, reason, threshold = ex.row
        return _exclusion(tid, file, rule, value=value, reason=reason, threshold=threshold)
    return _outputs(tid, info, files, series, notes, problems, static, static_values, pose_q, camera, cam, images,
                    img, first)
