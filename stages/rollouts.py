"""Stage rollouts: every action of the library (plus baselines) on every food, in PyBullet (paper's Experiment 1).

Fans out over rollout_plan's keys, one (food, action) pair per call, `trials` rollouts each; a worker settles a
particle food's pile once (executor.settled_pile). Trial k of a food is the same perturbed food instance for every
action (seeded by sim_seed, food and k), so results depend neither on the worker count nor on how pairs are grouped.

contact_trace: the force/torque reading of the first trace_time (0.3 s) after the fork first touches the food, as the
fork-mounted sensor reports it (tared, low-passed, in the utensil frame: +Z out of the tip, X across the tines),
flattened row by row into one list per rollout: [t, fx, fy, fz, tx, ty, tz, t, fx, ...] with t in s since first
contact (first sample t = 0), forces in N, torques in N*m about the tip, one row per simulation step; empty when
the fork never touched the food. Reshape with np.reshape(trace, (-1, 7)).
"""
from __future__ import annotations

import json

import numpy as np
import pandas as pd

from stages.common.sim import executor, grid
from stages.common.sim.settings import SIM_SHARED

STAGE = {
    "name": "rollouts",
    "inputs": ["rollout_plan", "actions", "food_models"],
    "outputs": ["rollouts"],
    "fan_out_by": "plan_key",
    "fan_out_from": "rollout_plan",
    # one (food, action) pair a task: a pair costs 0.1-8 s (mashed potatoes the most), and chunks of 6 pairs left a
    # 40 s potato chunk running alone at the end of the grid
    "keys_per_task": 1,
    # the simulator's settings, its seed and the trials per pair (sim_trials): --set shared.sim_NAME=V
    "shared": SIM_SHARED,
}

PERTURBATION_COLUMNS = ["piece_dx", "piece_dy", "piece_yaw", "size_scale", "friction_scale", "frame_dx", "frame_dy",
                        "frame_dyaw"]
TRACE_FIELDS = ["t", "fx", "fy", "fz", "tx", "ty", "tz"]
COLUMNS = (["action", "kind", "food", "trial", "seed", "success", "failure", "mass_acquired_g", "item_mass_g",
            "peak_force", "peak_torque", "peak_plate_force", "peak_tine_axial", "peak_tine_lateral", "peak_drag_m",
            "threshold_phase",
            "cut_approach", "cut_grasp",
            "cut_extraction", "grasp_done", "sim_duration", "pierced", "broken"] + PERTURBATION_COLUMNS
           + ["contact_trace"])


def run(tables, params):
    prm = executor.params_from(params)
    acts, _ = executor.valid_actions(tables["actions"])   # rollout_plan excluded the others, once
    kinds = {a["action"]: a.get("kind", "") for a in acts}
    models = {fm["food"]: json.loads(fm["params_json"]) for fm in tables["food_models"].to_dict("records")}
    rows, excl = grid.run_pairs(tables["rollout_plan"], acts, models, params, prm)
    df = pd.DataFrame(rows)
    if len(df):
        df["kind"] = df["action"].map(kinds)
        order = {a["action"]: i for i, a in enumerate(acts)}
        df = df.assign(_o=df["action"].map(order)).sort_values(["food", "_o", "trial"], kind="stable").drop(
            columns="_o")
        df["contact_trace"] = [np.asarray(t, dtype=float).tolist() for t in df["contact_trace"]]
    out = {"rollouts": df.reindex(columns=COLUMNS).reset_index(drop=True)}
    if excl:
        out["exclusions"] = pd.DataFrame(excl)
    return out
