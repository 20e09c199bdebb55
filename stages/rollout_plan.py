"""Stage rollout_plan: which (food, action) pairs the rollouts stage simulates, one row each.

It is the key the rollouts stage fans out over (one call per pair, `trials` rollouts each), so progress moves per pair,
not per food, and the work spreads evenly over the workers (stages/common/sim/grid.py; template_plan is the same for
the templates). Actions lacking a column the simulator needs are excluded here, once.
"""
from __future__ import annotations

from stages.common.sim import grid

STAGE = {
    "name": "rollout_plan",
    "inputs": ["actions", "food_models"],
    "outputs": ["rollout_plan"],
    "params": {},
}
COLUMNS = grid.PLAN_COLUMNS


def run(tables, params):
    return grid.plan(tables["actions"], tables["food_models"], "rollout_plan")
