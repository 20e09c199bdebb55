"""Stage rollout_frames: rendered frames (PyBullet TINY renderer) of one rollout per food, for the validation report.

The rollout shown is the food's best library action (else its best action), trial 0 as coverage counted it,
re-simulated with that rollout's own seed and the rollouts' settings, so it is the rollout the tables count. One task
per food (fan_out_by "food"): the re-simulations spread over the workers, which already hold the particle foods'
settled piles, instead of running one after another in the report.
"""
from __future__ import annotations

import json

import cv2
import numpy as np
import pandas as pd

from stages.common.sim import executor
from stages.common.sim.settings import SIM_SHARED

STAGE = {
    "name": "rollout_frames",
    "inputs": ["food_models", "coverage_foods", "rollouts", "actions"],
    "outputs": ["rollout_frames"],
    "fan_out_by": "food",
    "fan_out_from": "food_models",
    "params": {
        "frames": True,        # false: render nothing (the report then has no frames section)
        "frame_width": 160,    # px, width of each rendered frame
        "frame_height": 120,   # px, height of each rendered frame
    },
    "shared": SIM_SHARED,      # the re-simulation uses the rollouts' own settings
}
COLUMNS = ["food", "action", "trial", "seed", "success", "failure", "labels", "png"]


def frames_row(food: str, model: dict, action: dict, trial: int, seed: int, prm, size) -> dict | None:
    """One rollout re-simulated with its seed, its frames side by side in one PNG; None if it did not run."""
    res = executor.run_food(food, model, [action], trial + 1, 0, prm, render_trial=(action["action"], trial),
                            seed_override=seed, frame_size=size)
    if not res:
        return None
    imgs = [img for _, img in res[0]["frames"]]
    ok, png = cv2.imencode(".png", cv2.cvtColor(np.hstack(imgs), cv2.COLOR_RGB2BGR))
    return {"food": food, "action": action["action"], "trial": trial, "seed": seed,
            "success": bool(res[0]["success"]), "failure": str(res[0]["failure"]),
            "labels": " | ".join(lbl for lbl, _ in res[0]["frames"]), "png": png.tobytes() if ok else b""}


def run(tables, params):
    rows = []
    if params["frames"]:
        acts = tables["actions"].set_index("action", drop=False)
        r = tables["rollouts"]
        prm = executor.params_from(params)
        size = (int(params["frame_width"]), int(params["frame_height"]))
        best = tables["coverage_foods"].set_index("food")
        for fm in tables["food_models"].to_dict("records"):
            food = fm["food"]
            if food not in best.index:
                continue
            a = best.loc[food, "library_action"] or best.loc[food, "best_action"]
            if not a or a not in acts.index:
                continue
            trial = r[(r["food"] == food) & (r["action"] == a)].sort_values("trial")
            if not len(trial):
                continue
            t0 = trial.iloc[0]
            row = frames_row(food, json.loads(fm["params_json"]), acts.loc[a].to_dict(), int(t0["trial"]),
                             int(t0["seed"]), prm, size)
            if row:
                rows.append(row)
    return {"rollout_frames": pd.DataFrame(rows, columns=COLUMNS)}
