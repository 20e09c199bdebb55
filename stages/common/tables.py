"""Per-trial access to whole tables: split a table by trial_id, and build an output table from row dicts.

NOTE (extraction-speed helper): this file was overwritten by mistake at ~06:17 UTC and reconstructed from its uses in
stages/first_frame.py and stages/segment_food.py; its author should check it against the original.
"""
from __future__ import annotations

import pandas as pd


def by_trial(df: pd.DataFrame | None) -> dict:
    """{trial_id: that trial's rows, index reset} ({} for a missing or empty table)."""
    if df is None or df.empty or "trial_id" not in df.columns:
        return {}
    return {tid: df.iloc[idx].reset_index(drop=True)
            for tid, idx in df.groupby("trial_id", sort=False).indices.items()}


def frame(rows: list[dict], columns) -> pd.DataFrame:
    """A table of row dicts with exactly these columns, in order (no rows: an empty table with the columns)."""
    return pd.DataFrame(rows, columns=list(columns)) if rows else pd.DataFrame(columns=list(columns))
