"""Stage template_rollouts: SCONE's template actions on the 14 test foods in PyBullet (Experiment 1 for templates).

Same simulator, same food instances as `rollouts`: trial k of a food is seeded by (seed, food, k) in the simulator's
run_food, and the trial count, the seed and the simulator's settings are the shared values rollouts reads (sim_*,
sim_trials, sim_seed), so a template meets exactly the pieces the medoids and baselines met. One task per (food,
template) pair of template_plan (fan_out_by "plan_key"), as rollouts does: the rows do not depend on the grouping.
"""
from __future__ import annotations

import json

import pandas as pd

from stages.common.sim import executor, grid
from stages.common.sim.settings import SIM_SHARED

STAGE = {
    "name": "template_rollouts",
    "inputs": ["template_plan", "template_actions", "food_models"],
    "outputs": ["template_rollouts"],
    "fan_out_by": "plan_key",
    "fan_out_from": "template_plan",
    "keys_per_task": 1,   # one (food, template) pair a task, as rollouts: a pile's pairs cost the most
    "shared": SIM_SHARED,
}


def run(tables, params):
    prm = executor.params_from(params)
    acts, _ = executor.valid_actions(tables["template_actions"])   # template_plan excluded the others, once
    models = {fm["food"]: json.loads(fm["params_json"]) for fm in tables["food_models"].to_dict("records")}
    rows, excl = grid.run_pairs(tables["template_plan"], acts, models, params, prm)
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
