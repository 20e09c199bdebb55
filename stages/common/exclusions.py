"""One exclusion row, the same shape from every stage (columns of pipeline.stage.EXCLUSION_COLUMNS; the runner fills
"stage")."""
from __future__ import annotations

import pandas as pd


def exclusion(trial_id, rule: str, reason: str, file="", value="", threshold="") -> dict:
    return {"trial_id": trial_id, "stage": "", "rule": rule, "file": str(file), "value": str(value),
            "threshold": str(threshold), "reason": reason}


def trial_exclusion(trial, rule: str, value, threshold, reason: str) -> pd.DataFrame:
    """A one-row exclusions table for a `trials` row (its path names the file)."""
    return pd.DataFrame([exclusion(trial["trial_id"], rule, reason, trial.get("path", ""), value, threshold)])
