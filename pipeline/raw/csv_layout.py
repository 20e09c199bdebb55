"""Reader for the published dataset layout (see ../shared/docs/dataset-format.md).

RAW/camera_intrinsics.csv, RAW/subject{N}_{food}/{trial}_wrenches_poses.csv, {trial}_static_transforms.csv and
{trial}/{stamp}_rgb.jpg, {stamp}_depth.png. Parsing only: every deviation becomes a raw_problems row.
"""
from __future__ import annotations

import re
from pathlib import Path

import cv2
import numpy as np
import pandas as pd

from stages.common import frames

WRENCH_POSE_HEADER = "Time (sec)"
STATIC_HEADER = "Parent Frame"
INTRINSICS_HEADER = "Frame ID"
WRENCH_COLS = ["fx", "fy", "fz", "tx", "ty", "tz"]
POSE_COLS = ["x", "y", "z", "roll", "pitch", "yaw"]
SUBJECT_DIR = re.compile(r"^subject(\d+)_([^_]+)$")
TRIAL_FILE = re.compile(r"^(\d+)_(wrenches_poses|static_transforms)\.csv$")
IMAGE_FILE = re.compile(r"^(\d+)_(rgb\.jpg|depth\.png)$")


def discover(raw_dir: Path) -> list[dict]:
    """Every trial of the CSV layout: any integer trial folder or per-trial CSV in a subject{N}_{food} folder."""
    raw_dir = Path(raw_dir)
    found = []
    for sub in sorted(p for p in raw_dir.iterdir() if p.is_dir()):
        m = SUBJECT_DIR.match(sub.name)
        if not m:
            continue
        trials = set()
        for entry in sub.iterdir():
            if entry.is_dir() and entry.name.isdigit():
                trials.add(int(entry.name))
            elif (fm := TRIAL_FILE.match(entry.name)):
                trials.add(int(fm.group(1)))
        for trial in sorted(trials):
            found.append({
                "trial_id": f"subject{int(m.group(1))}_{m.group(2)}/{trial}",
                "participant": int(m.group(1)), "food_raw": m.group(2), "trial": trial,
                "source": "csv", "path": f"{sub.name}/{trial}", "root": str(raw_dir),
            })
    return found


class _Problems(list):
    def add(self, file, rule, value="", fatal=True):
        self.append({"file": str(file), "rule": rule, "value": str(value)[:200], "fatal": bool(fatal)})


def _read_text_csv(path: Path, header: str, ncols: int, problems: _Problems) -> pd.DataFrame | None:
    """The CSV as strings (empty cells ""), header row checked; None when the file cannot be used at all."""
    if not path.exists():
        problems.add(path, "missing_file")
        return None
    if path.stat().st_size == 0:
        problems.add(path, "empty_file")
        return None
    try:
        df = pd.read_csv(path, dtype=str, keep_default_na=False, header=None, skip_blank_lines=True)
    except Exception as exc:  # pandas raises several types for unparsable text
        problems.add(path, "unparsable_csv", exc)
        return None
    if df.empty or df.iat[0, 0].strip() != header:
        problems.add(path, "bad_header", df.iat[0, 0] if not df.empty else "")
        return None
    if df.shape[1] != ncols:
        problems.add(path, "wrong_column_count", df.shape[1])
        return None
    body = df.iloc[1:].reset_index(drop=True)
    body.index = body.index + 2  # 1-based file line numbers, for messages
    return body


def _numeric(text: pd.DataFrame, path: Path, problems: _Problems) -> pd.DataFrame:
    """Float columns; a non-empty cell that is not a number is reported with its line."""
    stripped = text.apply(lambda c: c.str.strip())
    num = stripped.apply(pd.to_numeric, errors="coerce")
    bad = num.isna() & (stripped != "") & ~stripped.apply(lambda c: c.str.lower().isin(["nan", "-nan", "+nan"]))
    if bad.any().any():
        line, col = np.argwhere(bad.to_numpy())[0]
        problems.add(path, "non_numeric", f"line {bad.index[line]}: {stripped.iat[line, col]!r}")
    return num


def _wrenches_poses(path: Path, problems: _Problems):
    text = _read_text_csv(path, WRENCH_POSE_HEADER, 13, problems)
    if text is None:
        return None, None
    cells = text.apply(lambda c: c.str.strip())
    filled = cells != ""
    w_full, w_empty = filled.iloc[:, 1:7].all(axis=1), ~filled.iloc[:, 1:7].any(axis=1)
    p_full, p_empty = filled.iloc[:, 7:13].all(axis=1), ~filled.iloc[:, 7:13].any(axis=1)
    is_wrench, is_pose = w_full & p_empty, p_full & w_empty
    neither = ~(is_wrench | is_pose)
    if neither.any():
        line = neither.index[np.argmax(neither.to_numpy())]
        problems.add(path, "row_neither_wrench_nor_pose", f"line {line}: {','.join(text.loc[line])}")
    num = _numeric(text, path, problems)
    num.columns = ["t"] + WRENCH_COLS + POSE_COLS
    wrenches = num.loc[is_wrench, ["t"] + WRENCH_COLS].reset_index(drop=True)
    p = num.loc[is_pose, ["t"] + POSE_COLS].reset_index(drop=True)
    q = frames.rotation_from_file_euler(p["roll"].to_numpy(), p["pitch"].to_numpy(), p["yaw"].to_numpy()).as_quat() \
        if len(p) else np.zeros((0, 4))
    poses = p[["t", "x", "y", "z"]].assign(qx=q[:, 0], qy=q[:, 1], qz=q[:, 2], qw=q[:, 3])
    return poses, wrenches


def _static(path: Path, problems: _Problems) -> pd.DataFrame:
    cols = ["parent", "child", "x", "y", "z", "qx", "qy", "qz", "qw"]
    text = _read_text_csv(path, STATIC_HEADER, 8, problems)
    if text is None:
        return pd.DataFrame(columns=cols)
    num = _numeric(text.iloc[:, 2:], path, problems).to_numpy()
    q = frames.rotation_from_file_euler(num[:, 3], num[:, 4], num[:, 5]).as_quat() if len(num) else np.zeros((0, 4))
    return pd.DataFrame({
        "parent": text.iloc[:, 0].str.strip().to_numpy(), "child": text.iloc[:, 1].str.strip().to_numpy(),
        "x": num[:, 0], "y": num[:, 1], "z": num[:, 2], "qx": q[:, 0], "qy": q[:, 1], "qz": q[:, 2], "qw": q[:, 3],
    })


def _camera(path: Path, problems: _Problems) -> pd.DataFrame:
    cols = ["frame_id", "width", "height", "fx", "fy", "cx", "cy"]
    text = _read_text_csv(path, INTRINSICS_HEADER, 8, problems)
    if text is None or text.empty:
        if text is not None:
            problems.add(path, "no_intrinsics_row")
        return pd.DataFrame(columns=cols)
    row = text.iloc[0]
    vals = pd.to_numeric(row.iloc[[1, 2, 4, 5, 6, 7]].str.strip(), errors="coerce").to_numpy()
    if np.isnan(vals).any():
        problems.add(path, "non_numeric", ",".join(row))
    return pd.DataFrame([{"frame_id": row.iloc[0].strip(), "width": vals[0], "height": vals[1], "fx": vals[2],
                          "fy": vals[3], "cx": vals[4], "cy": vals[5]}])


def stem_unit(stamps: np.ndarray, t_ref: float | None) -> float:
    """Seconds per stem unit (1, 1e-3, 1e-6 or 1e-9), the one that puts the stems nearest the pose clock."""
    if t_ref is None or not np.isfinite(t_ref) or t_ref <= 0 or len(stamps) == 0:
        return 1.0
    units = np.array([1.0, 1e-3, 1e-6, 1e-9])
    s = float(np.min(stamps))
    if s <= 0:
        return 1.0
    return float(units[np.argmin(np.abs(np.log10(s * units / t_ref)))])


def encode_png(img: np.ndarray) -> bytes:
    ok, buf = cv2.imencode(".png", img)
    return buf.tobytes() if ok else b""


def _images(img_dir: Path, rel: str, t_ref: float | None, problems: _Problems) -> pd.DataFrame:
    cols = ["kind", "stamp", "t", "ref", "png", "width", "height", "error"]
    if not img_dir.is_dir():
        problems.add(img_dir, "missing_image_dir")
        return pd.DataFrame(columns=cols)
    rows = []
    for f in img_dir.iterdir():
        if (m := IMAGE_FILE.match(f.name)):
            rows.append({"kind": "rgb" if m.group(2).startswith("rgb") else "depth", "stamp": int(m.group(1)),
                         "ref": f"{rel}/{f.name}", "path": f})
    if not rows:
        return pd.DataFrame(columns=cols)
    df = pd.DataFrame(rows).sort_values(["kind", "stamp"], kind="stable").reset_index(drop=True)
    unit = stem_unit(df["stamp"].to_numpy(), t_ref)
    df["t"] = df["stamp"].to_numpy(dtype=float) * unit
    df["png"], df["width"], df["height"], df["error"] = None, 0, 0, ""
    for kind, flag in (("rgb", cv2.IMREAD_COLOR), ("depth", cv2.IMREAD_UNCHANGED)):
        idx = df.index[df["kind"] == kind]
        if len(idx) == 0:
            continue
        i = idx[0]  # only the first image of each kind is used downstream, so only it is decoded
        img = cv2.imread(str(df.at[i, "path"]), flag)
        if img is None:
            df.at[i, "error"] = "cannot decode"
        elif kind == "depth" and (img.dtype != np.uint16 or img.ndim != 2):
            df.at[i, "error"] = f"depth is {img.dtype} with {img.ndim} dims, expected uint16 2-D"
        else:
            df.at[i, "png"], df.at[i, "height"], df.at[i, "width"] = encode_png(img), img.shape[0], img.shape[1]
    return df[cols]


def read(source: dict, params: dict | None = None) -> dict[str, pd.DataFrame]:
    root = Path(source["root"])
    sub, trial = source["path"].rsplit("/", 1)
    problems = _Problems()
    poses, wrenches = _wrenches_poses(root / sub / f"{trial}_wrenches_poses.csv", problems)
    if poses is None:
        poses = pd.DataFrame(columns=["t", "x", "y", "z", "qx", "qy", "qz", "qw"])
        wrenches = pd.DataFrame(columns=["t"] + WRENCH_COLS)
    t_ref = float(poses["t"].iloc[0]) if len(poses) else (float(wrenches["t"].iloc[0]) if len(wrenches) else None)
    return {
        "raw_trial": pd.DataFrame([{k: source[k] for k in ("trial_id", "participant", "food_raw", "trial", "source",
                                                           "path")}]),
        "raw_poses": poses,
        "raw_wrenches": wrenches,
        "raw_static": _static(root / sub / f"{trial}_static_transforms.csv", problems),
        "raw_camera": _camera(root / "camera_intrinsics.csv", problems),
        "raw_images": _images(root / sub / str(trial), f"{sub}/{trial}", t_ref, problems),
        "raw_problems": pd.DataFrame(problems, columns=["file", "rule", "value", "fatal"]),
    }
