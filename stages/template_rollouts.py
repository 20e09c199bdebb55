"""Stage template_rollouts: SCONE's template actions on the 14 test foods in PyBullet (Experiment 1 for templates).

Same simulator, same food instances as `rollouts`: trial k of a food is seeded by (seed, food, k) in the simulator's
run_food, and the trial count, the seed and the simulator's settings are the shared values rollouts reads (sim_*,
sim_trials, sim_seed), so a template meets exactly the pieces the medoids and baselines met. One task per food
(fan_out_by "food").
"""
from __future__ import annotations

import json

import numpy as np
import pandas as pd

from stages.common.sim import executor
from stages.common.sim.settings import SIM_SHARED

STAGE = {
    "name": "template_rollouts",
    "inputs": ["template_actions", "food_models"],
    "outputs": ["template_rollouts"],
    "fan_out_by": "food",
    "fan_out_from": "food_models",
    "shared": SIM_SHARED,
}


def run(tables, params):
    prm = executor.params_from(params)
    acts = tables["template_actions"].to_dict("records")
    rows, excl = [], []
    for fm in tables["food_models"].sort_values("food").to_dict("records"):
        food = fm["food"]
        try:
            out = executor.run_food(food, json.loads(fm["params_json"]), acts, int(params["sim_trials"]),
                                    int(params["sim_seed"]), prm)
        except Exception as e:  # a broken food model must not stop the grid
            excl.append({"key": food, "rule": "simulation", "file": "", "value": np.nan, "threshold": np.nan,
                         "reason": f"{type(e).__name__}: {e}"})
            continue
        rows += out
    df = pd.DataFrame(rows)
    cols = [c for c in df.columns if c != "frames"]
    if len(df):
        df["kind"] = "template"
        order = {a["action"]: i for i, a in enumerate(acts)}
        df = df.assign(_o=df["action"].map(order)).sort_values(["food", "_o", "trial"]).drop(columns="_o")
        df = df[["action", "kind"] + [c for c in cols if c != "action"]]
    out = {"template_rollouts": df.reset_index(drop=True)}
    if excl:
        out["exclusions"] = pd.DataFrame(excl)
    return out
