"""The simulated grid: which (food, action) pairs a rollouts stage fans out over, and the rollouts of a share of them.

A plan row per pair, plan_key = "<food>/<action position, 3 digits>" (sorting as food, then the actions table's
order), so a stage fans out one pair per task: progress moves per pair, and the work spreads evenly over the workers
(a pair costs 0.1-8 s, a particle food's the most). Trial k of a food is seeded by (seed, food, k) in run_food, so the
rows do not depend on how the pairs are grouped."""
from __future__ import annotations

import numpy as np
import pandas as pd

from stages.common.sim import executor

PLAN_COLUMNS = ["plan_key", "food", "action", "action_order"]


def plan(actions: pd.DataFrame, food_models: pd.DataFrame, name: str) -> dict:
    """A plan stage's result: {name: every simulable action on every food, "exclusions": the actions the simulator
    cannot run, if any}."""
    good, excl = executor.valid_actions(actions)
    rows = [{"plan_key": f"{food}/{i:03d}", "food": food, "action": a["action"], "action_order": i}
            for food in sorted(food_models["food"]) for i, a in enumerate(good)]
    return {name: pd.DataFrame(rows, columns=PLAN_COLUMNS), **({"exclusions": pd.DataFrame(excl)} if excl else {})}


def run_pairs(plan_rows: pd.DataFrame, actions: list[dict], models: dict, params: dict, prm
              ) -> tuple[list[dict], list[dict]]:
    """(rollout rows, exclusion rows) of the plan's pairs, in plan_key order: `sim_trials` rollouts a pair with seed
    sim_seed; a pair whose simulation raises is an exclusion row naming it (a broken food model must not stop the
    grid)."""
    by_name = {a["action"]: a for a in actions}
    rows, excl = [], []
    for key, food, action in plan_rows.sort_values("plan_key")[["plan_key", "food", "action"]].itertuples(index=False):
        if food not in models or action not in by_name:
            continue
        try:
            rows += executor.run_food(food, models[food], [by_name[action]], int(params["sim_trials"]),
                                      int(params["sim_seed"]), prm)
        except Exception as e:  # noqa: BLE001 - recorded as the pair's exclusion
            excl.append({"key": key, "rule": "simulation", "file": "", "value": np.nan,
                         "threshold": np.nan, "reason": f"{food}, {action}: {type(e).__name__}: {e}"})
    return rows, excl
