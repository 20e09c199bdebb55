"""Reading raw recordings (the I/O edge of the ingest stage).

`discover(raw_dir)` lists every trial found on disk, in both layouts:
- the published CSV/PNG/JPG layout (subject{N}_{food}/{trial}_wrenches_poses.csv, ...), see csv_layout.py;
- ROS 2 MCAP recordings (any *.mcap under raw_dir), see mcap_layout.py.

`read(source)` reads one trial into *raw tables*, a dict of DataFrames with the columns below. Readers only parse and
report what they could not parse; the ingest stage (stages/ingest.py) decides what excludes a trial.

    raw_trial     1 row:  trial_id, participant, food_raw, trial, source ("csv" | "mcap"), path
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

RAW_TABLES = ["raw_trial", "raw_poses", "raw_wrenches", "raw_static", "raw_camera", "raw_images", "raw_problems"]

from pathlib import Path  # noqa: E402


def discover(raw_dir) -> list[dict]:
    """Every trial on disk, CSV layout and MCAP files, sorted by trial_id then source."""
    from pipeline.raw import csv_layout, mcap_layout
    found = csv_layout.discover(Path(raw_dir)) + mcap_layout.discover(Path(raw_dir))
    found = sorted(found, key=lambda s: (s["trial_id"], s["source"], s["path"]))
    # The same trial recorded twice (e.g. as CSV and as MCAP) is ingested once; the other copy is excluded by ingest.
    first = {}
    for s in found:
        s["duplicate_of"] = first.setdefault(s["trial_id"], s["path"]) if s["trial_id"] in first else ""
    return found


def read(source: dict, params: dict | None = None):
    if source["source"] == "mcap":
        from pipeline.raw import mcap_layout as layout
    else:
        from pipeline.raw import csv_layout as layout
    tables = layout.read(source, params or {})
    tables["raw_trial"] = tables["raw_trial"].assign(duplicate_of=source.get("duplicate_of", ""))
    return tables
