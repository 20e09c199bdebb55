"""Exclude: decide which segmented trials go on to schema fitting (Appendix B "Exclusion Criteria").

Rules, in the reference's order (the first that fires is the trial's one exclusion row):
1. manual           the trial is on the manual list (table input `manual_exclusions`: participant, food, trial,
                    reason; foods compared after normalisation), with its written reason;
   (a missing or non-finite camera or mouth transform is ingest's exclusion, missing_static_frame / non_finite;)
2. (not segmented)  a trial without a `segments` row was already excluded upstream with its own row: skipped here;
3. tracking_rate    mean fork-tip pose rate over [action start, action end] <= 0.5 * 50 Hz;
   tracking_gap     largest interval between consecutive poses ending inside that window >= 25 / 50 s.
The tracking rule uses the recorded (raw) pose times exactly as the reference: count of poses with
start <= t <= end divided by (end - start), and the differences t[k] - t[k-1] for every in-window pose k >= 1
(so the gap into the first in-window pose counts). A zero-length action gives an infinite rate, as in the reference.

Output `accepted`: trial_id, participant, food, trial, path, action_pose_rate (Hz), max_pose_gap (s).
"""
from __future__ import annotations

import numpy as np
import pandas as pd

from stages.common.tables import frame
from stages.common.schema import normalise_food
from stages.common.exclusions import trial_exclusion

STAGE = {
    "name": "exclude",
    "inputs": ["trials", "poses", "segments", "manual_exclusions"],
    "outputs": ["accepted"],
    "params": {
        "min_rate_fraction": 0.5,    # exclude when the mean rate <= 0.5 * expected_hz
        "max_gap_samples": 25,       # exclude when a gap >= 25 / expected_hz s (0.5 s)
    },
    "fan_out_by": "trial_id",
    "partitioned": True,   # its tables grow with the trials: parts written by the workers
    "fan_out_from": "trials",
    "nonempty": {"accepted": "no trial was accepted by exclude"},
    "shared": ["expected_hz"],
}

COLUMNS = ["trial_id", "participant", "food", "trial", "path", "action_pose_rate", "max_pose_gap"]


def tracking_stats(t: np.ndarray, start: float, end: float) -> tuple[float, float]:
    """(mean pose rate over [start, end], largest interval ending in it) from raw pose times (UNIX s)."""
    inside = (t >= start) & (t <= end)
    with np.errstate(divide="ignore", invalid="ignore"):
        rate = float(np.float64(inside.sum()) / np.float64(end - start))
    gaps = np.diff(t)[inside[1:]]
    return rate, float(gaps.max()) if len(gaps) else float("nan")


def _manual_match(trial, manual: pd.DataFrame):
    if manual is None or manual.empty:
        return None
    # compared as text so that a malformed list row matches nothing instead of raising (the list is a few rows)
    want = (str(int(trial["participant"])), normalise_food(trial.get("food_raw", trial["food"])),
            str(int(trial["trial"])))
    columns = (manual[c].to_numpy() for c in ("participant", "food", "trial", "reason"))
    for participant, food, number, reason in zip(*columns):
        if (str(participant).strip(), normalise_food(food), str(number).strip()) == want:
            return str(reason)
    return None


def _none() -> pd.DataFrame:
    return pd.DataFrame(columns=COLUMNS)  # built only when needed: an empty frame costs more than a row


def run(tables: dict[str, pd.DataFrame], params: dict) -> dict[str, pd.DataFrame]:
    trial = tables["trials"].iloc[0]

    reason = _manual_match(trial, tables.get("manual_exclusions"))
    if reason is not None:
        return {"accepted": _none(), "exclusions": trial_exclusion(trial, "manual", "listed", "", reason)}

    # Missing or non-finite camera / mouth transforms are ingest's exclusion (missing_static_frame, non_finite).
    seg = tables["segments"]
    if seg.empty:
        return {"accepted": _none()}  # excluded upstream, which wrote its row
    t = np.sort(tables["poses"]["t"].to_numpy(dtype=float))
    rate, gap = tracking_stats(t, float(seg["t_action_start"].iloc[0]), float(seg["t_action_end"].iloc[0]))
    min_rate = params["min_rate_fraction"] * params["expected_hz"]
    max_gap = params["max_gap_samples"] / params["expected_hz"]
    if not np.isfinite(gap):
        return {"accepted": _none(), "exclusions": trial_exclusion(
            trial, "tracking_gap", "no poses in the action", max_gap, "no fork-tip poses during the action")}
    if rate <= min_rate:
        return {"accepted": _none(), "exclusions": trial_exclusion(
            trial, "tracking_rate", f"{rate:.6g}", min_rate,
            f"fork-tip tracking lost: mean pose rate {rate:.3g} Hz <= {min_rate:g} Hz over the action")}
    if gap >= max_gap:
        return {"accepted": _none(), "exclusions": trial_exclusion(
            trial, "tracking_gap", f"{gap:.6g}", max_gap,
            f"fork-tip tracking lost for {gap:.3g} s >= {max_gap:g} s during the action")}
    row = {"trial_id": trial["trial_id"], "participant": int(trial["participant"]), "food": trial["food"],
           "trial": int(trial["trial"]), "path": str(trial.get("path", "")),
           "action_pose_rate": rate, "max_pose_gap": gap}
    return {"accepted": frame([row], COLUMNS)}
