"""One exclusion row, the same shape from every stage (columns of pipeline.stage.exclusion_columns(); the runner fills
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


def summary(rows: pd.DataFrame, load) -> dict | None:
    """The run's exclusion summary (the engine's "exclusion_summary" hook): every trial found on disk is accepted or
    excluded. rows: every stage's exclusion rows (at least trial_id, key_kind, rule); load(name, columns) -> an
    artifact, or None when it does not exist (None here too: before ingest there is nothing to count)."""
    trials = load("trials", ["trial_id"])
    if trials is None:
        return None
    accepted = set(trials["trial_id"].astype(str))
    # only trial rows are excluded trials (a food or a plan key is not); tables written before key_kind existed
    # have none, and count as trial rows
    rows = rows[rows["key_kind"].fillna("trial_id").isin(["trial_id", ""]) & (rows["trial_id"].astype(str) != "")]
    rows = rows.drop_duplicates("trial_id")  # a trial's first exclusion is its root cause
    by_rule = {str(k): int(v) for k, v in rows["rule"].value_counts().items()}
    total, excluded = len(accepted | set(rows["trial_id"].astype(str))), int(len(rows))
    top = ", ".join(f"{rule} {n}" for rule, n in list(by_rule.items())[:3])
    return {"trials": total, "excluded": excluded, "by_rule": by_rule,
            "line": f"{excluded} of {total} trials excluded{f' ({top})' if top else ''}; "
                    f"`acqlib show exclusions` for the rows"}
