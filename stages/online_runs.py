"""Stage online_runs: the seeded runs of the online experiment (Experiment 2), one row per run.

It exists so that `online` can fan out one task per run through the runner (fan_out_by "run"), as rollouts fans out
per food: the runner partitions by a key column of an input table. Each run's seed decides the food order of every
round and which pool trial (food instance) each trial replays; every policy of a run sees the same sequence.
"""
from __future__ import annotations

import pandas as pd

from stages.common.sim.executor import stable_seed

STAGE = {
    "name": "online_runs",
    "inputs": [],
    "outputs": ["online_runs"],
    "params": {
        "runs": 10,   # how many seeded runs (replicates) of the online experiment; at least 1
        "base_seed": 0,   # run r's seed is drawn from stable_seed(base_seed, "online", r)
    },
}


def run(tables, params):
    n = int(params["runs"])
    if n < 1:
        raise ValueError(f"online_runs.runs must be at least 1 (got {n})")
    seeds = [int(stable_seed(int(params["base_seed"]), "online", r).generate_state(1)[0]) for r in range(n)]
    return {"online_runs": pd.DataFrame({"run": range(n), "seed": seeds})}
