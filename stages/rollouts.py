"""Stage rollouts: every action of the library (plus baselines) on every food, in PyBullet (paper's Experiment 1).

Fans out one task per food (partition_by "food"); each task has its own PyBullet client, settles particle foods
once, and runs actions x trials. Trial k of a food is the same perturbed food instance for every action (seeded
by seed, food and k), so results do not depend on the worker count or on which other foods run.
"""
from __future__ import annotations

import json
from dataclasses import asdict

import numpy as np
import pandas as pd

from stages.common import schema
from stages.common.sim import executor

_SIM = asdict(executor.SimParams())
STAGE = {
    "name": "rollouts",
    "inputs": ["actions", "food_models"],
    "outputs": ["rollouts"],
    "partition_by": "food",
    "trials_from": "food_models",
    "params": {"trials": 3, "seed": 0, **_SIM},
}

PERTURBATION_COLUMNS = ["piece_dx", "piece_dy", "piece_yaw", "size_scale", "friction_scale", "frame_dx", "frame_dy",
                        "frame_dyaw"]
COLUMNS = (["action", "kind", "food", "trial", "seed", "success", "failure", "mass_acquired_g", "item_mass_g",
            "peak_force", "peak_torque", "peak_plate_force", "threshold_phase", "cut_approach", "cut_grasp",
            "cut_extraction", "sim_duration", "pierced", "broken"] + PERTURBATION_COLUMNS)
NEEDED = [c for c in schema.SCHEMA_COLUMNS if c not in schema.TARGET_OFFSET + schema.APPROACH_ROTATION
          and c not in ("Grasp_Force_Threshold", "Grasp_Torque_Threshold")]


def _valid_actions(actions: pd.DataFrame):
    good, excl = [], []
    for rec in actions.to_dict("records"):
        bad = [c for c in NEEDED if c not in rec or not np.isfinite(pd.to_numeric(rec[c], errors="coerce"))]
        if bad:
            excl.append({"trial_id": str(rec.get("action", "")), "rule": "action_columns", "file": "",
                         "value": np.nan, "threshold": np.nan, "reason": "missing or non-finite: " + ", ".join(bad)})
        else:
            good.append(rec)
    return good, excl


def run(tables, params):
    prm = executor.params_from(params)
    acts, excl = _valid_actions(tables["actions"])
    kinds = {a["action"]: a.get("kind", "") for a in acts}
    rows = []
    for fm in tables["food_models"].sort_values("food").to_dict("records"):
        model = json.loads(fm["params_json"])
        try:
            rows += executor.run_food(fm["food"], model, acts, int(params["trials"]), int(params["seed"]), prm)
        except Exception as e:  # a broken food model must not stop the grid
            excl.append({"trial_id": fm["food"], "rule": "simulation", "file": "", "value": np.nan,
                         "threshold": np.nan, "reason": f"{type(e).__name__}: {e}"})
    df = pd.DataFrame(rows)
    if len(df):
        df["kind"] = df["action"].map(kinds)
        order = {a["action"]: i for i, a in enumerate(acts)}
        df = df.assign(_o=df["action"].map(order)).sort_values(["food", "_o", "trial"]).drop(columns="_o")
    out = {"rollouts": df.reindex(columns=COLUMNS).reset_index(drop=True)}
    if excl:
        out["exclusions"] = pd.DataFrame(excl)
    return out
