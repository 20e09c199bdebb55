"""Stage template_plan: which (food, template) pairs the template_rollouts stage simulates, one row each.

The templates' rollout_plan (stages/common/sim/grid.py): template_rollouts fans out one pair a task, so a particle
food's templates no longer run as one long task at the end of the grid. Templates lacking a column the simulator
needs are excluded here, once.
"""
from __future__ import annotations

from stages.common.sim import grid

STAGE = {
    "name": "template_plan",
    "inputs": ["template_actions", "food_models"],
    "outputs": ["template_plan"],
    "params": {},
}
COLUMNS = grid.PLAN_COLUMNS


def run(tables, params):
    return grid.plan(tables["template_actions"], tables["food_models"], "template_plan")
