"""One exclusion row, the same shape from every stage (columns of pipeline.stage.EXCLUSION_COLUMNS; the runner fills
"stage").

`file` is the path of the offending file on disk (ingest's `trials.file`: the trial's wrenches_poses CSV or its .mcap,
unless a stage names a more precise one); `value` and `threshold` are written as a person reads them (numbers with
6 significant digits, never "np.float64(3.2)")."""
from __future__ import annotations

import numbers

import numpy as np
import pandas as pd


def readable(value) -> str:
    """A value as text: numbers (Python or numpy) in %.6g, sequences element-wise, everything else str()."""
    if isinstance(value, (bool, np.bool_)):
        return str(bool(value))
    if isinstance(value, numbers.Integral):
        return str(int(value))
    if isinstance(value, numbers.Real):
        return f"{float(value):.6g}"
    if isinstance(value, (list, tuple, np.ndarray)):
        return "(" + ", ".join(readable(v) for v in value) + ")"
    return str(value)


def exclusion(trial_id, rule: str, reason: str, file="", value="", threshold="") -> dict:
    return {"trial_id": trial_id, "stage": "", "rule": rule, "file": str(file), "value": readable(value),
            "threshold": readable(threshold), "reason": reason}


def trial_file(trial) -> str:
    """The file to name for a `trials` (or `accepted`) row: its data file, else its path ("" for None)."""
    if trial is None:
        return ""
    return str(trial.get("file", "") or trial.get("path", ""))


def trial_exclusion(trial, rule: str, value, threshold, reason: str) -> pd.DataFrame:
    """A one-row exclusions table for a `trials` row (its data file names the file)."""
    return pd.DataFrame([exclusion(trial["trial_id"], rule, reason, trial_file(trial), value, threshold)])


def image_file(trial, kind: str, stamp) -> str:
    """The file of a trial's image (kind "rgb" | "depth", its stamp): {trial}/{stamp}_rgb.jpg or _depth.png next to the
    trial's CSVs, or the trial's .mcap (which holds its images). `trial` is a `trials` row (or None)."""
    main = trial_file(trial)
    suffix = "_wrenches_poses.csv"
    if main.endswith(suffix):
        return f"{main[:-len(suffix)]}/{stamp}_{'rgb.jpg' if kind == 'rgb' else 'depth.png'}"
    return main
