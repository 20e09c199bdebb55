"""PyBullet simulation of food acquisition, used to validate an action library (the paper's Experiment 1, Sec. 5).

world: client, table, plate with rim.  utensils: fork (four tines at real dimensions) and spoon.
foods: food models from foods.toml, built as rigid pieces, layers or particle clusters.
executor: runs one schema action on one food with the schema's semantics and judges it by the paper's criteria.
  Entry points: build_scene (the world with one seeded food instance, as a rollout starts: e.g. to render a camera
  image before acting), settled_pile (a particle food's pile), trial_seed, run_trial, run_food.
paper: the paper's Experiment 1 findings as checks, and its Cluster IDs for its medoids.
foods.toml holds the hand-set food models, calibration.toml the factors stages/calibrate.py fitted to the baseline
outcomes of observed_baselines_corl23.csv (applied by load_foods).
actions: the three baseline skewers and medoid rows as an `actions` table (fixture for tests and benchmarks).
"""
from stages.common.sim.executor import SimParams, build_scene, run_food, run_trial, settled_pile  # noqa: F401
from stages.common.sim.foods import load_foods  # noqa: F401
