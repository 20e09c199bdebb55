"""Stage rollout_plan: which (food, action) pairs the rollouts stage simulates, one row each.

It is the key the rollouts stage fans out over (one call per pair, `trials` rollouts each), so progress moves per pair,
not per food, and the work spreads evenly over the workers. plan_key = "<food>/<action position, 3 digits>" sorts as
food, then the actions table's order. Actions lacking a column the simulator needs are excluded here, once.
"""
from __future__ import annotations

import pandas as pd

from stages.common.sim import executor

STAGE = {
    "name": "rollout_plan",
    "inputs": ["actions", "food_models"],
    "outputs": ["rollout_plan"],
    "params": {},
}
COLUMNS = ["plan_key", "food", "action", "action_order"]


def run(tables, params):
    good, excl = executor.valid_actions(tables["actions"])
    rows = [{"plan_key": f"{food}/{i:03d}", "food": food, "action": a["action"], "action_order": i}
            for food in sorted(tables["food_models"]["food"]) for i, a in enumerate(good)]
    out = {"rollout_plan": pd.DataFrame(rows, columns=COLUMNS)}
    if excl:
        out["exclusions"] = pd.DataFrame(excl)
    return out
