"""Reader for the published dataset layout (the published dataset's layout).

RAW/camera_intrinsics.csv, RAW/subject{N}_{food}/{trial}_wrenches_poses.csv, {trial}_static_transforms.csv and
{trial}/{stamp}_rgb.jpg, {stamp}_depth.png. Parsing only: every deviation becomes a raw_problems row.
"""
from __future__ import annotations

import io
import struct
from pathlib import Path

import cv2
import numpy as np
import pandas as pd

from pipeline import fs
from stages.common.raw import IMAGE_FILE, TRIAL_FILE, Listed, is_regular, not_regular_kind, scan  # noqa: F401
from stages.common import frames

WRENCH_POSE_HEADER = "Time (sec)"
STATIC_HEADER = "Parent Frame"
INTRINSICS_HEADER = "Frame ID"
# Every header cell as the dataset's export script writes it (scripts/generate_dataset_final/main.py of the paper's
# code): columns are taken by position, so every cell is checked by name (case and spacing aside), and a file whose
# columns are swapped or renamed is excluded naming the column.
HEADERS = {
    WRENCH_POSE_HEADER: ["Time (sec)", "Force X (N)", "Force Y (N)", "Force Z (N)", "Torque X (Nm)", "Torque Y (Nm)",
                         "Torque Z (Nm)", "Forktip Pose X (m)", "Forktip Pose Y (m)", "Forktip Pose Z (m)",
                         "Forktip Pose Roll (rad)", "Forktip Pose Pitch (rad)", "Forktip Pose Yaw (rad)"],
    STATIC_HEADER: ["Parent Frame", "Child Frame", "Transform X (m)", "Transform Y (m)", "Transform Z (m)",
                    "Transform Roll (rad)", "Transform Pitch (rad)", "Transform Yaw (rad)"],
    INTRINSICS_HEADER: ["Frame ID", "Width", "Height", "Distortion Model", "Fx", "Fy", "Cx", "Cy"],
}


def _norm_cell(cell) -> str:
    return " ".join(str(cell).split()).lower()


def header_mismatch(cells, header: str) -> str | None:
    """The first header cell that differs from the documented layout ("column 5: 'Force X (N)', expected ..."), or
    None when every cell matches."""
    want = HEADERS[header]
    for j, (got, exp) in enumerate(zip(cells, want)):
        if _norm_cell(got) != _norm_cell(exp):
            return f"column {j + 1}: {str(got).strip()!r}, expected {exp!r}"
    return None
WRENCH_COLS = ["fx", "fy", "fz", "tx", "ty", "tz"]


def discover(raw_dir: Path) -> list[dict]:
    """Every trial of the CSV layout (see stages.common.raw.scan): an integer trial folder or per-trial CSV in a
    subject{N}_{food} folder."""
    return scan(raw_dir)["csv"]


def _csv_input(path):
    """What pandas reads a CSV from: the local path, or a listed object's bytes (fetched once, see Listed)."""
    return io.BytesIO(path.read_bytes()) if isinstance(path, Listed) else fs.pandas(path)


class _Problems(list):
    def add(self, file, rule, value="", fatal=True):
        self.append({"file": str(file), "rule": rule, "value": str(value)[:200], "fatal": bool(fatal)})


def _read_text_csv(path: Path, header: str, ncols: int, problems: _Problems) -> np.ndarray | None:
    """The CSV's data rows as a 2-D array of strings (empty cells ""), header row checked; None when the file cannot
    be used at all. Row r of the array is line r + 2 of the file."""
    if not path.exists():
        problems.add(path, "missing_file", f"{path.name} not found")
        return None
    if not is_regular(path):  # never opened: a FIFO would block forever
        problems.add(path, "not_regular_file", not_regular_kind(path))
        return None
    if path.stat().st_size == 0:
        problems.add(path, "empty_file")
        return None
    try:
        df = pd.read_csv(_csv_input(path), dtype=str, keep_default_na=False, header=None, skipinitialspace=True)
    except Exception as exc:  # pandas raises several types for unparsable text
        problems.add(path, "unparsable_csv", exc)
        return None
    if df.empty or df.iat[0, 0].strip() != header:
        problems.add(path, "bad_header", df.iat[0, 0] if not df.empty else "")
        return None
    if df.shape[1] != ncols:
        problems.add(path, "wrong_column_count", df.shape[1])
        return None
    bad = header_mismatch(df.iloc[0].tolist(), header)
    if bad:
        problems.add(path, "bad_header", bad)
        return None
    return df.to_numpy(dtype=object)[1:]


NAN_LITERALS = ["nan", "NaN", "NAN", "-nan", "+nan"]


def _numeric(cells: np.ndarray, path: Path, problems: _Problems) -> np.ndarray:
    """Float array (NaN where empty or not a number); a non-empty cell that is not a number is reported."""
    num = np.column_stack([pd.to_numeric(cells[:, j], errors="coerce") for j in range(cells.shape[1])]) \
        if len(cells) else np.zeros(cells.shape)
    num = num.astype(float)
    bad = np.isnan(num) & (cells != "") & ~np.isin(cells, NAN_LITERALS)
    if bad.any():
        line, col = np.argwhere(bad)[0]
        problems.add(path, "non_numeric", f"line {line + 2}: {cells[line, col]!r}")
    return num


def _plain_header(first: str, header: str, ncols: int) -> bool:
    """The header line exactly as documented, unquoted (what the fast paths accept; the careful path reports the rest)."""
    names = first.split(",")
    return '"' not in first and len(names) == ncols and not header_mismatch(names, header)


def _clean_csv(path: Path, header: str, ncols: int, text_cols=()) -> pd.DataFrame | None:
    """Fast path for a file exactly as expected: its data rows, every column but text_cols parsed as float (NaN only
    where empty). None for anything unusual (missing or empty file, header, column count, a cell that is not a
    number, ...): the careful path (_read_text_csv, _numeric) then finds and reports it. Both paths parse numbers with
    pandas' own float parser, so a clean file gives the same numbers either way."""
    try:
        if not is_regular(path):
            return None
        with path.open(encoding="utf-8") as f:
            first = f.readline()
        if not _plain_header(first.rstrip("\r\n"), header, ncols):
            return None
        if text_cols:  # per-column options cost a little more, so only when needed
            dtype = {j: object if j in text_cols else float for j in range(ncols)}
            na_values = {j: [""] for j in range(ncols) if j not in text_cols}
        else:
            dtype, na_values = float, [""]
        df = pd.read_csv(_csv_input(path), header=None, skiprows=1, skipinitialspace=True, keep_default_na=False,
                         na_values=na_values, dtype=dtype)
    except Exception:  # any problem at all: the careful path names it
        return None
    return df if df.shape[1] == ncols else None


def _small_clean_csv(path: Path, header: str, ncols: int, text_cols) -> tuple[list, np.ndarray] | None:
    """The fast path for a file of a few rows (the static transforms): ([text columns], float rows of the others),
    every number parsed by pd.to_numeric, the careful path's parser, in one call (pandas' CSV reader costs ~0.9 ms
    for three rows). None for anything unusual, as _clean_csv: the careful path then finds and reports it."""
    try:
        if not is_regular(path):
            return None
        lines = path.read_text(encoding="utf-8").splitlines()
    except (OSError, UnicodeDecodeError):
        return None
    if not lines or not _plain_header(lines[0], header, ncols) or any('"' in line for line in lines):
        return None
    data = [line for line in lines[1:] if line != ""]  # empty lines are skipped, as pandas' reader skips them
    rows = [line.split(",") for line in data]
    if not rows or any(len(r) != ncols for r in rows) or any(not line.strip() for line in data):
        return None
    cells = np.array([[c.strip() for c in r] for r in rows], dtype=object)
    num_cols = [j for j in range(ncols) if j not in text_cols]
    flat = cells[:, num_cols].ravel()
    num = pd.to_numeric(flat, errors="coerce").astype(float)
    if (~np.isfinite(num) & (flat != "")).any():  # not a plain number: the careful path decides
        return None
    return [cells[:, j] for j in text_cols], num.reshape(len(rows), len(num_cols))


def _row_kinds(filled: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(is_wrench, is_pose) per row: all six wrench cells and no pose cell filled, or the other way round."""
    w_full, w_empty = filled[:, 1:7].all(axis=1), ~filled[:, 1:7].any(axis=1)
    p_full, p_empty = filled[:, 7:13].all(axis=1), ~filled[:, 7:13].any(axis=1)
    return w_full & p_empty, p_full & w_empty


def _wrenches_poses(path: Path, problems: _Problems):
    clean = _clean_csv(path, WRENCH_POSE_HEADER, 13)
    num = None if clean is None else clean.to_numpy(dtype=float)
    if num is not None:
        is_wrench, is_pose = _row_kinds(~np.isnan(num))
        if not (is_wrench | is_pose).all():
            num = None  # the careful path reports the row
    if num is None:
        cells = _read_text_csv(path, WRENCH_POSE_HEADER, 13, problems)
        if cells is None:
            return None, None
        is_wrench, is_pose = _row_kinds(cells != "")
        neither = ~(is_wrench | is_pose)
        if neither.any():
            i = int(np.argmax(neither))
            problems.add(path, "row_neither_wrench_nor_pose", f"line {i + 2}: {','.join(cells[i])}")
        num = _numeric(cells, path, problems)
    wrenches = pd.DataFrame(num[is_wrench][:, :7], columns=["t"] + WRENCH_COLS)
    p = num[is_pose]
    q = frames.rotation_from_file_euler(p[:, 10], p[:, 11], p[:, 12]).as_quat() if len(p) else np.zeros((0, 4))
    poses = pd.DataFrame(np.column_stack([p[:, [0, 7, 8, 9]], q]), columns=["t", "x", "y", "z", "qx", "qy", "qz", "qw"])
    return poses, wrenches


def _static(path: Path, problems: _Problems) -> pd.DataFrame:
    cols = ["parent", "child", "x", "y", "z", "qx", "qy", "qz", "qw"]
    clean = _small_clean_csv(path, STATIC_HEADER, 8, text_cols=(0, 1))
    if clean is not None:  # an empty numeric cell is NaN on both paths, and not reported here (ingest excludes it)
        (parent, child), num = clean
    else:
        cells = _read_text_csv(path, STATIC_HEADER, 8, problems)
        if cells is None:
            return pd.DataFrame(columns=cols)
        parent, child, num = cells[:, 0], cells[:, 1], _numeric(cells[:, 2:], path, problems)
    q = frames.rotation_from_file_euler(num[:, 3], num[:, 4], num[:, 5]).as_quat() if len(num) else np.zeros((0, 4))
    return pd.DataFrame({
        "parent": [str(c).strip() for c in parent], "child": [str(c).strip() for c in child],
        "x": num[:, 0], "y": num[:, 1], "z": num[:, 2], "qx": q[:, 0], "qy": q[:, 1], "qz": q[:, 2], "qw": q[:, 3],
    })


_CAMERAS: dict[tuple, tuple[pd.DataFrame, tuple]] = {}


def _camera(path: Path, problems: _Problems) -> pd.DataFrame:
    """The intrinsics, parsed once per process for each content of the file (one file serves every trial). The
    content is known by its bytes, or on a store by the checksum and size its listing gave (S3's ETag: other bytes
    have another one, see pipeline.fs.checksum), so it is not fetched again for every trial."""
    try:
        if not is_regular(path):
            raise OSError("not a regular file")
        tag = path.checksum() if isinstance(path, Listed) else None
        content = ("checksum", tag, path.stat().st_size) if tag else path.read_bytes()
    except OSError:
        return _read_camera(path, problems)  # reports the missing or irregular file
    key = (str(path), content)   # the same content at the same path gives the same table and problems
    if key not in _CAMERAS:
        found = _Problems()
        if len(_CAMERAS) >= 8:
            _CAMERAS.clear()
        _CAMERAS[key] = _read_camera(path, found), tuple(found)
    frame, found = _CAMERAS[key]
    problems.extend(dict(p) for p in found)
    return frame.copy()


def _read_camera(path: Path, problems: _Problems) -> pd.DataFrame:
    cols = ["frame_id", "width", "height", "fx", "fy", "cx", "cy"]
    clean = _clean_csv(path, INTRINSICS_HEADER, 8, text_cols=(0, 3))
    vals = clean.iloc[0, [1, 2, 4, 5, 6, 7]].to_numpy(dtype=float) if clean is not None and len(clean) else None
    if vals is not None and not np.isnan(vals).any():
        frame_id = clean.iat[0, 0]
    else:  # the careful path reports a missing row or a cell that is not a number
        cells = _read_text_csv(path, INTRINSICS_HEADER, 8, problems)
        if cells is None or len(cells) == 0:
            if cells is not None:
                problems.add(path, "no_intrinsics_row")
            return pd.DataFrame(columns=cols)
        row = cells[0]
        vals = pd.to_numeric(row[[1, 2, 4, 5, 6, 7]], errors="coerce").astype(float)
        if np.isnan(vals).any():
            problems.add(path, "non_numeric", ",".join(row))
        frame_id = row[0]
    return pd.DataFrame([{"frame_id": str(frame_id).strip(), "width": vals[0], "height": vals[1], "fx": vals[2],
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


# Lossless and fast: light deflate, no per-row filter search (OpenCV's default adaptive filtering costs ~2x the time).
_PNG_FAST = [cv2.IMWRITE_PNG_COMPRESSION, 1, cv2.IMWRITE_PNG_FILTER, cv2.IMWRITE_PNG_FILTER_NONE]


def encode_png(img: np.ndarray) -> bytes:
    """PNG bytes of pixels that arrived unencoded (MCAP's raw Image messages)."""
    ok, buf = cv2.imencode(".png", img, _PNG_FAST)
    return buf.tobytes() if ok else b""


# Pillow's modes of a single-channel 16-bit image (what OpenCV decodes as uint16 2-D)
_DEPTH_MODES = ("I;16", "I;16B", "I;16L", "I;16N")


def image_header(data: bytes, kind: str) -> tuple[tuple[int, int], str]:
    """((width, height), error or ""): the image checked from its header and, for a PNG, every chunk's CRC (Pillow's
    verify), without decoding its pixels (first_frame decodes the one it uses)."""
    from PIL import Image, UnidentifiedImageError   # lazily: only reading images needs it
    if not data:
        return (0, 0), "cannot decode"
    try:
        with Image.open(io.BytesIO(data)) as im:
            size, mode = im.size, im.mode
            im.verify()
    except (UnidentifiedImageError, OSError, SyntaxError, ValueError, struct.error) as e:
        return (0, 0), f"cannot decode ({type(e).__name__}: {e})"[:200]
    if kind == "depth" and mode not in _DEPTH_MODES:
        return (0, 0), f"depth is {mode}, expected a 16-bit single-channel image"
    return size, ""


def _read_bytes(path: Path) -> bytes:
    try:
        if not is_regular(path):  # never opened: a FIFO would block forever
            return b""
        return path.read_bytes()
    except OSError:
        return b""


def _image_files(img_dir: Path, problems: _Problems) -> list[tuple[str, int, str]]:
    """A trial's images as (kind, stamp, file name), sorted by kind, then stamp (ties in the folder's order)."""
    found = []
    for f in sorted(img_dir.iterdir()):
        if (m := IMAGE_FILE.match(f.name)):
            if int(m.group(1)) >= 2 ** 63:  # a stamp no int64 column holds: not one of this trial's images
                problems.add(f, "image_stamp_out_of_range", m.group(1), fatal=False)
                continue
            found.append(("rgb" if m.group(2).startswith("rgb") else "depth", int(m.group(1)), f.name))
    return sorted(found, key=lambda r: (r[0], r[1]))


def _first_of_each_kind(kinds: list[str]) -> list[int]:
    """Only the first image of each kind is used downstream, so only it is read and checked."""
    return [kinds.index(kind) for kind in ("rgb", "depth") if kind in kinds]


def files_read(root: Path, rel: str) -> list[str]:
    """The files read() reads for the trial at rel (relative to root, posix), as far as the layout on disk tells
    (raw.prefetch fetches them together ahead of it); the intrinsics are left out (parsed once per process)."""
    sub, trial = rel.rsplit("/", 1)
    out = [f"{sub}/{trial}_wrenches_poses.csv", f"{sub}/{trial}_static_transforms.csv"]
    img_dir = root / sub / str(trial)
    if img_dir.is_dir():
        found = _image_files(img_dir, _Problems())
        out += [f"{rel}/{found[i][2]}" for i in _first_of_each_kind([f[0] for f in found])]
    return [f for f in out if (root / f).is_file()]


def _images(img_dir: Path, rel: str, t_ref: float | None, problems: _Problems) -> pd.DataFrame:
    cols = ["kind", "stamp", "t", "ref", "encoded", "width", "height", "error"]
    if not img_dir.is_dir():
        problems.add(img_dir, "missing_image_dir")
        return pd.DataFrame(columns=cols)
    found = _image_files(img_dir, problems)
    if not found:
        return pd.DataFrame(columns=cols)
    kinds, stamps, names = (list(c) for c in zip(*found))
    n = len(found)
    encoded, width, height, error = [None] * n, [0] * n, [0] * n, [""] * n
    for i in _first_of_each_kind(kinds):
        kind = kinds[i]
        # The file's own bytes are kept (JPEG for colour, PNG for depth) and checked from the header (0.03 ms against
        # 1-4 ms for a 640x480 decode); first_frame decodes them, once.
        data = _read_bytes(img_dir / names[i])
        if not is_regular(img_dir / names[i]):
            error[i] = not_regular_kind(img_dir / names[i])
            problems.add(img_dir / names[i], "not_regular_file", error[i])
            continue
        size, error[i] = image_header(data, kind)
        if not error[i]:
            encoded[i], (width[i], height[i]) = data, size
    stamp = pd.Series(stamps).to_numpy()  # the dtype pandas gives a column of Python ints (int64)
    unit = stem_unit(stamp, t_ref)
    return pd.DataFrame({
        "kind": kinds, "stamp": stamp, "t": stamp.astype(float) * unit, "ref": [f"{rel}/{x}" for x in names],
        "encoded": pd.Series(encoded, dtype=object), "width": width, "height": height, "error": error,
    })


def read(source: dict, params: dict | None = None) -> dict[str, pd.DataFrame]:
    root = fs.path(source["root"])
    sub, trial = source["path"].rsplit("/", 1)
    if "listing" in source:   # on a store: what discovery's listing said of the trial's files (no request)
        root = Listed(root, "", source["listing"], source.get("fetched"))
    problems = _Problems()
    poses, wrenches = _wrenches_poses(root / sub / f"{trial}_wrenches_poses.csv", problems)
    if poses is None:
        poses = pd.DataFrame(columns=["t", "x", "y", "z", "qx", "qy", "qz", "qw"])
        wrenches = pd.DataFrame(columns=["t"] + WRENCH_COLS)
    t_ref = float(poses["t"].iloc[0]) if len(poses) else (float(wrenches["t"].iloc[0]) if len(wrenches) else None)
    return {  # and raw_trial, which raw.read makes from the source for every layout
        "raw_poses": poses,
        "raw_wrenches": wrenches,
        "raw_static": _static(root / sub / f"{trial}_static_transforms.csv", problems),
        "raw_camera": _camera(root / "camera_intrinsics.csv", problems),
        "raw_images": _images(root / sub / str(trial), f"{sub}/{trial}", t_ref, problems),
        "raw_problems": pd.DataFrame(problems, columns=["file", "rule", "value", "fatal"]),
    }
