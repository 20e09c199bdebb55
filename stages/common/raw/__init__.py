"""Reading raw recordings (the I/O edge of the ingest stage).

`discover(raw_dir)` lists every trial found on disk, in the documented places only (never a recursive walk):
- the published CSV/PNG/JPG layout, see csv_layout.py:
      RAW/camera_intrinsics.csv
      RAW/subject{N}_{food}/{trial}_wrenches_poses.csv, {trial}_static_transforms.csv, {trial}/{stamp}_rgb.jpg|_depth.png
- ROS 2 MCAP recordings (see mcap_layout.py), one trial per file: RAW/*.mcap and RAW/subject{N}_{food}/*.mcap.
Nothing deeper is looked at, so `--raw /tmp` never reads other programs' files in their own folders.

How names are read (decided here, documented in the README):
- `subject{N}_{food}`: N is a decimal integer of at most 9 digits (leading zeros allowed: subject01 is participant 1); "subject" is matched
  in any case (Subject6_rice is participant 6); the food is everything after the first underscore, underscores
  included (subject7_sweet_potato is food "sweet_potato"). trial_id is always "subject{N}_{food}/{trial}" with N and
  trial as plain integers, the food as spelled on disk.
- Anything under the raw root that looks like part of a recording but does not fit the layout is listed as a source
  of kind "unrecognised" and excluded by ingest with rule `unrecognised_layout` and its path: a top-level folder whose
  name starts with "subject" but does not parse (subjectX_chicken, subject3), a non-integer entry in a subject folder
  (1x, abc, notes.txt), a trial file at the top level. Hidden entries (".*") and other top-level folders
  (ground_truth/, other programs' folders) are not looked into.
- Two recordings of the same (participant, food after normalisation, trial) - the same trial as CSV and as MCAP,
  subject01_chicken beside subject1_chicken - are one trial: the first in (source, spelling, path) order (CSV before MCAP, the
  canonical spelling subject{N}_{food}/{trial} before others) is read, every further copy is excluded by ingest with rule `duplicate_trial`, naming both files. The copy's trial_id is
  its own path, so it stays distinct from the trial that was kept.
- Entries that are not regular files (FIFO, socket, device, a folder named like a CSV) are never opened: the reader
  reports `not_regular_file` for them (fatal for a trial's CSV, MCAP or first image).

`input_files(raw_dir)` lists exactly what discovery and the readers look at (the raw input's hash covers this list).

`read(source)` reads one trial into *raw tables*, a dict of DataFrames with the columns below. Readers only parse and
report what they could not parse; the ingest stage (stages/ingest.py) decides what excludes a trial.

    raw_trial     1 row:  trial_id, participant, food_raw, trial, source ("csv" | "mcap" | "unrecognised"), path,
                          file (the trial's main data file: the wrenches_poses CSV or the .mcap, raw root joined),
                          duplicate_of (the kept copy's file, or "")
    raw_poses     t, x, y, z, qx, qy, qz, qw      fork tip in the DATASET fork-tip convention, world frame;
                                                  t in UNIX seconds (float64); NaN where a cell was not numeric
    raw_wrenches  t, fx, fy, fz, tx, ty, tz       N, N*m
    raw_static    parent, child, x, y, z, qx, qy, qz, qw
    raw_camera    frame_id, width, height, fx, fy, cx, cy     (0 or 1 row)
    raw_images    kind ("rgb" | "depth"), stamp (int64 as on disk / in the header, ns for MCAP), t (UNIX s),
                  ref (file path or "topic@log_time"), encoded (bytes that cv2.imdecode reads: the file or
                  CompressedImage bytes as recorded, or a lossless PNG of raw Image pixels; BGR colour, uint16 mm
                  depth; only for the first image of each kind, else None),
                  width, height, error (str, "" when fine)
    raw_problems  file, rule, value, fatal (bool)    everything the reader could not read as expected

trial_id is "subject{participant}_{food_raw}/{trial}" for both layouts.
"""
from __future__ import annotations

import io
import os
import re
import stat
from pathlib import Path

import pandas as pd

from pipeline import fs
from stages.common.tables import frame

RAW_TABLES = ["raw_trial", "raw_poses", "raw_wrenches", "raw_static", "raw_camera", "raw_images", "raw_problems"]

# Participant and trial numbers have at most 9 digits, so they fit every integer column (a longer one is unrecognised).
SUBJECT_DIR = re.compile(r"^subject(\d{1,9})_(.+)$", re.IGNORECASE | re.ASCII)
SUBJECT_LIKE = re.compile(r"^subject", re.IGNORECASE)
TRIAL_DIR = re.compile(r"^\d{1,9}$", re.ASCII)
TRIAL_FILE = re.compile(r"^(\d{1,9})_(wrenches_poses|static_transforms)\.csv$", re.ASCII)
IMAGE_FILE = re.compile(r"^(\d+)_(rgb\.jpg|depth\.png)$", re.ASCII)
INTRINSICS = "camera_intrinsics.csv"
MCAP_SUFFIX = ".mcap"


def parse_subject(name: str) -> tuple[int, str] | None:
    """(participant, food as spelled) of a subject folder name, or None when it is not one."""
    m = SUBJECT_DIR.match(name)
    if not m or not m.group(2).strip("_"):
        return None
    return int(m.group(1)), m.group(2)


def is_regular(path) -> bool:
    """A regular file (after following symlinks); never opens it (a FIFO would block). An object in a store is one
    (its metadata comes from the folder's listing when it was listed)."""
    if fs.is_url(path) or fs.is_remote(path):
        return fs.path(path).is_file()
    try:
        return stat.S_ISREG(os.stat(path).st_mode)
    except OSError:
        return False


def not_regular_kind(path) -> str:
    """What a path that is not a regular file is (the value of a not_regular_file problem)."""
    if fs.is_url(path) or fs.is_remote(path):
        return "directory, not a regular file" if fs.path(path).is_dir() else "missing or a broken link"
    try:
        mode = os.stat(path).st_mode
    except OSError:
        return "missing or a broken link"
    for test, name in ((stat.S_ISFIFO, "FIFO"), (stat.S_ISSOCK, "socket"), (stat.S_ISCHR, "character device"),
                       (stat.S_ISBLK, "block device"), (stat.S_ISDIR, "directory")):
        if test(mode):
            return f"{name}, not a regular file"
    return "not a regular file"


def _entries(folder: Path) -> list[os.DirEntry]:
    try:
        with os.scandir(folder) as it:
            return sorted((e for e in it if not e.name.startswith(".")), key=lambda e: e.name)
    except OSError:
        return []


class _Entry:
    """An entry of an object-store listing, as os.DirEntry looks (name, path, is_dir()); known = (is_dir, size,
    the store's checksum), what a reader may ask of it (Listed)."""

    def __init__(self, name: str, path: str, is_dir: bool, meta: dict):
        self.name, self.path, self._dir = name, path, is_dir
        self.known = (is_dir, meta.get("size"), fs.checksum(meta))

    def is_dir(self) -> bool:
        return self._dir


class Listed:
    """A file or folder under a raw root on an object store, used by the readers as they use a pathlib.Path, and
    answered from discovery's one recursive listing of the root (the part of it a trial needs travels in its
    source, `listing` = {relative path: (is_dir, size, checksum)}): exists, is_file, is_dir, stat().st_size, the
    store's checksum and a folder's entries cost no request; the bytes are fetched whole with one GET when first
    read (no HEAD) and kept for the next read of the same object. What the listing says is what the raw input's
    hash was made from (the same listing), so a reader sees the state the run's staleness check saw."""

    def __init__(self, root, rel: str, listing: dict, fetched: dict | None = None):
        self.root, self.rel, self.listing = root, rel, listing
        self.fetched = fetched if fetched is not None else {}   # rel -> bytes fetched ahead (prefetch)
        self.name = rel.rpartition("/")[2]
        self.fs, self.path = root.fs, f"{root.path.rstrip('/')}/{rel}"
        self._data = None

    def __str__(self) -> str:
        return f"{self.root}/{self.rel}"

    def __lt__(self, other) -> bool:
        return str(self) < str(other)

    def __truediv__(self, name: str) -> "Listed":
        return Listed(self.root, f"{self.rel}/{name}" if self.rel else name, self.listing, self.fetched)

    def exists(self) -> bool:
        return self.rel in self.listing

    def is_file(self) -> bool:
        return self.rel in self.listing and not self.listing[self.rel][0]

    def is_dir(self) -> bool:
        return self.rel in self.listing and bool(self.listing[self.rel][0])

    def stat(self):
        if self.rel not in self.listing:
            raise FileNotFoundError(str(self))
        return os.stat_result((0, 0, 0, 0, 0, 0, self.listing[self.rel][1] or 0, 0, 0, 0))

    def checksum(self) -> str | None:
        return self.listing[self.rel][2] if self.rel in self.listing else None

    def iterdir(self) -> list["Listed"]:
        inside = self.rel + "/"
        return [self / k[len(inside):] for k in self.listing if k.startswith(inside) and "/" not in k[len(inside):]]

    def read_bytes(self) -> bytes:
        if self._data is None:
            if not self.is_file():
                raise FileNotFoundError(str(self))
            ahead = self.fetched.get(self.rel)
            self._data = ahead if ahead is not None else fs.cat(self.fs, self.path)
        return self._data

    def open(self, mode: str = "r", encoding: str | None = None):
        data = io.BytesIO(self.read_bytes())
        return data if "b" in mode else io.TextIOWrapper(data, encoding=encoding)   # universal newlines, as open()

    def read_text(self, encoding: str | None = None) -> str:
        with self.open(encoding=encoding) as f:
            return f.read()


def lister(raw_dir):
    """entries(rel) -> the sorted non-hidden entries of the folder raw_dir/rel. Local: os.scandir of that folder
    only. An object store: one recursive listing of raw_dir (keys, not folders; nothing is opened)."""
    raw_dir = fs.path(raw_dir)
    if not fs.is_remote(raw_dir):
        return lambda rel="": _entries(raw_dir / rel if rel else raw_dir)
    tree = fs.listing(raw_dir, snapshot=True)   # the recordings: one listing a run
    base = str(raw_dir).rstrip("/")   # joined as strings: a UPath join costs ~0.15 ms, 3 s for a 524-trial listing

    def entries(rel=""):
        folder = f"{base}/{rel}" if rel else base
        return [_Entry(n, f"{folder}/{n}", d, m) for n, d, m in tree.get(rel, []) if not n.startswith(".")]
    return entries


def _is_dir(entry: os.DirEntry) -> bool:
    try:
        return entry.is_dir()  # follows symlinks, as the readers do
    except OSError:
        return False


def scan(raw_dir) -> dict:
    """The layout on disk, without opening any file: {"csv": [source], "mcap": [rel], "unrecognised": [(rel, why)],
    "files": [rel]} - files are every path a reader may open (relative to raw_dir, posix)."""
    raw_dir = fs.path(raw_dir)
    ls = lister(raw_dir)
    csv, mcap, unrecognised, files = [], [], [], []
    top = ls()
    remote = fs.is_remote(raw_dir)
    top_known = {e.name: e.known for e in top} if remote else {}
    for e in top:
        if e.name == INTRINSICS:
            files.append(e.name)
        elif e.name.endswith(MCAP_SUFFIX) and not _is_dir(e):
            mcap.append(e.name)
        elif TRIAL_FILE.match(e.name) or IMAGE_FILE.match(e.name):
            unrecognised.append((e.name, "a trial file outside any subject{N}_{food} folder"))
    for sub in top:
        if not _is_dir(sub) or not SUBJECT_LIKE.match(sub.name):
            continue
        ident = parse_subject(sub.name)
        if ident is None:
            unrecognised.append((sub.name, "folder named like a subject but not subject{N}_{food} (N an integer)"))
            continue
        trials: dict[str, None] = {}
        inside = ls(sub.name)
        for e in inside:
            rel = f"{sub.name}/{e.name}"
            if TRIAL_DIR.match(e.name) and _is_dir(e):
                trials[e.name] = None
            elif (fm := TRIAL_FILE.match(e.name)):
                trials[fm.group(1)] = None
            elif e.name.endswith(MCAP_SUFFIX) and not _is_dir(e):
                mcap.append(rel)
            else:
                unrecognised.append((rel, "not a trial folder {trial}/, {trial}_wrenches_poses.csv, "
                                          "{trial}_static_transforms.csv or *.mcap"))
        for trial in sorted(trials, key=lambda s: (int(s), s)):
            participant, food = ident
            rel = f"{sub.name}/{trial}"
            wp, st = f"{rel}_wrenches_poses.csv", f"{rel}_static_transforms.csv"
            images = [i for i in ls(rel) if IMAGE_FILE.match(i.name)]
            csv.append({"trial_id": f"subject{participant}_{food}/{int(trial)}", "participant": participant,
                        "food_raw": food, "trial": int(trial), "source": "csv", "path": rel,
                        "root": str(raw_dir), "file": str(raw_dir / wp)})
            if remote:   # what the reader may ask of the store, answered from this listing (Listed)
                known = {f"{sub.name}/{e.name}": e.known for e in inside
                         if e.name in (trial, f"{trial}_wrenches_poses.csv", f"{trial}_static_transforms.csv")}
                known.update({f"{rel}/{i.name}": i.known for i in images})
                if INTRINSICS in top_known:
                    known[INTRINSICS] = top_known[INTRINSICS]
                csv[-1]["listing"] = known
            files += [wp, st]
            files += [f"{rel}/{i.name}" for i in images]
    files += mcap
    return {"csv": csv, "mcap": mcap, "unrecognised": unrecognised, "files": sorted(set(files))}


def input_files(raw_dir) -> list[str]:
    """Every path under raw_dir (relative, posix) that discovery or a reader looks at, sorted; the names of
    unrecognised entries are included too (they become exclusion rows). Hash these to know when ingest is stale."""
    layout = scan(raw_dir)
    return sorted(set(layout["files"]) | {rel for rel, _ in layout["unrecognised"]})


# How the engine's messages name what this reader finds, and what a raw folder should hold (pipeline.datasets).
WHAT = "recordings"
EXPECTED = "subject{N}_{food}/ folders of the published layout, or *.mcap recordings"


def any_found(raw_dir) -> bool:
    """Whether any trial of either layout is on disk (a listing only: no file is opened). Stops at the first one
    (scan's rules: an MCAP file at the top or in a subject{N}_{food} folder, a trial folder or trial file there)."""
    ls = lister(fs.path(raw_dir))
    top = ls()
    if any(e.name.endswith(MCAP_SUFFIX) and not _is_dir(e) for e in top):
        return True
    for sub in top:
        if not _is_dir(sub) or not SUBJECT_LIKE.match(sub.name) or parse_subject(sub.name) is None:
            continue
        for e in ls(sub.name):
            if (TRIAL_DIR.match(e.name) and _is_dir(e)) or TRIAL_FILE.match(e.name) \
                    or (e.name.endswith(MCAP_SUFFIX) and not _is_dir(e)):
                return True
    return False


def dataset_problems(raw_dir) -> list[str]:
    """Problems of the dataset as a whole, named once before any trial is read: the CSV layout's one camera file
    missing (every CSV trial would be excluded for it)."""
    layout = scan(raw_dir)
    if layout["csv"] and INTRINSICS not in layout["files"]:
        return [f"{fs.path(raw_dir) / INTRINSICS} is missing: the CSV layout's camera intrinsics, one file for the whole "
                f"dataset, so all {len(layout['csv'])} CSV trials will be excluded for it (missing_file); put it there"]
    return []


_LOOSE_SUBJECT = re.compile(r"^subject[_\-\s]*0*(\d{1,9})[_\-\s]+(.+)$", re.IGNORECASE)


def explain(raw_dir, limit: int = 10) -> list[str]:
    """Why nothing under raw_dir is a recording: each entry found and the layout rule it fails, at most `limit`
    lines (a listing: no file is opened)."""
    raw_dir = fs.path(raw_dir)
    layout = scan(raw_dir)
    why = dict(layout["unrecognised"])
    lines = []
    for e in lister(raw_dir)():
        name = e.name + ("/" if _is_dir(e) else "")
        if e.name in why:
            hint = ""
            if (m := _LOOSE_SUBJECT.match(e.name)) and parse_subject(e.name) is None:
                hint = f" (did you mean subject{int(m.group(1))}_{m.group(2)}?)"
            lines.append(f"{name}: {why[e.name]}{hint}")
        elif _is_dir(e) and SUBJECT_LIKE.match(e.name):
            inner = [(rel, w) for rel, w in layout["unrecognised"] if rel.startswith(e.name + "/")]
            if inner:
                lines += [f"{rel}: {w}" for rel, w in inner]
            else:
                lines.append(f"{name}: no trial in it (expected {{trial}}_wrenches_poses.csv, {{trial}}/ or *.mcap)")
        elif _is_dir(e):
            lines.append(f"{name}: not a subject{{N}}_{{food}} folder of the published layout, so not looked into")
        elif e.name != INTRINSICS:
            lines.append(f"{name}: not camera_intrinsics.csv, a *.mcap recording or a subject{{N}}_{{food}}/ folder")
    if len(lines) > limit:
        lines = lines[:limit - 1] + [f"... and {len(lines) - limit + 1} more"]
    return lines


def discover(raw_dir) -> list[dict]:
    """Every trial on disk (and every unrecognised entry), sorted by trial_id then source and path."""
    from stages.common.raw import mcap_layout
    from stages.common.schema import normalise_food
    raw_dir = fs.path(raw_dir)
    layout = scan(raw_dir)
    found = list(layout["csv"]) + mcap_layout.sources(raw_dir, layout["mcap"])
    # The same trial recorded twice (CSV and MCAP, or two spellings of one folder) is read once: the first in
    # (source, path) order; every other copy is excluded by ingest, naming both files.
    kept: dict[tuple, str] = {}
    canonical = lambda s: s["path"] in (s["trial_id"], s["trial_id"] + MCAP_SUFFIX)  # noqa: E731
    for s in sorted(found, key=lambda s: (s["source"], not canonical(s), s["path"])):
        s["duplicate_of"] = ""
        if s["trial"] < 0:
            continue  # unidentified MCAP: excluded on its own
        key = (s["participant"], normalise_food(s["food_raw"]), s["trial"])
        if key in kept:
            s["duplicate_of"] = kept[key]
            s["trial_id"] = s["path"]  # distinct from the kept trial's id, so both are accounted for
        else:
            kept[key] = s["file"]
    for rel, why in layout["unrecognised"]:
        found.append({"trial_id": rel, "participant": -1, "food_raw": "", "trial": -1, "source": "unrecognised",
                      "path": rel, "root": str(raw_dir), "file": str(raw_dir / rel), "duplicate_of": "",
                      "why": why})
    return sorted(found, key=lambda s: (s["trial_id"], s["source"], s["path"]))


TRIAL_KEYS = ("trial_id", "participant", "food_raw", "trial", "source", "path", "file", "duplicate_of")


def _empty_tables(source: dict, problems: list[dict]) -> dict[str, pd.DataFrame]:
    from stages.common.raw.mcap_layout import COLS
    tables = {name: pd.DataFrame(columns=cols) for name, cols in COLS.items()}
    tables["raw_problems"] = pd.DataFrame(problems, columns=COLS["raw_problems"])
    return tables


def prefetch(sources: list[dict]) -> list[dict]:
    """The sources of one task, each with the bytes its reader will read ("fetched": {relative path: bytes}) when
    they are on an object store: every object of the task fetched in one concurrent round (fs.cat_many) instead of
    one GET at a time, which on a store costs a round trip each (4 a CSV trial). Copies: the caller's sources are
    left as they were. An object that fails to come is left out; the reader's own read of it then fails as it would
    have, naming the file. Local sources (no listing) and MCAP recordings are returned as they are."""
    from stages.common.raw import csv_layout
    wanted = {}   # full store path -> (source index, path relative to its root)
    filesystem = None
    for i, s in enumerate(sources):
        if s.get("source") != "csv" or "listing" not in s or s.get("duplicate_of"):
            continue
        root = fs.path(s["root"])
        filesystem = root.fs
        for rel in csv_layout.files_read(Listed(root, "", s["listing"]), s["path"]):
            wanted[f"{root.path.rstrip('/')}/{rel}"] = (i, rel)
    if not wanted:
        return sources
    out = [dict(s) for s in sources]
    for s in out:
        s["fetched"] = {}
    for path, data in fs.cat_many(filesystem, list(wanted)).items():
        if isinstance(data, bytes):
            i, rel = wanted[path]
            out[i]["fetched"][rel] = data
    return out


def read(source: dict, params: dict | None = None):
    if source["source"] == "unrecognised":
        tables = _empty_tables(source, [{"file": source["file"], "rule": "unrecognised_layout",
                                         "value": source.get("why", ""), "fatal": True}])
    elif source.get("duplicate_of"):  # not read at all: ingest excludes it before looking at any table
        tables = _empty_tables(source, [])
    else:
        if source["source"] == "mcap":
            from stages.common.raw import mcap_layout as layout
        else:
            from stages.common.raw import csv_layout as layout
        tables = layout.read(source, params or {})
    tables["raw_trial"] = frame([{k: source.get(k, "") for k in TRIAL_KEYS}], TRIAL_KEYS)
    return {name: tables[name] for name in RAW_TABLES}
