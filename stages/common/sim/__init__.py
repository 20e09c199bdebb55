"""PyBullet simulation of food acquisition, used to validate an action library (the paper's Experiment 1, Sec. 5).

world: client, table, plate with rim.  utensils: fork (four tines at real dimensions) and spoon.
foods: food models from foods.toml, built as rigid pieces, layers or particle clusters.
executor: runs one schema action on one food with the schema's semantics and judges it by the paper's criteria.
actions: the three baseline skewers and medoid rows as an `actions` table (fixture for tests and benchmarks).
"""
from stages.common.sim.executor import SimParams, run_trial, run_food  # noqa: F401
from stages.common.sim.foods import load_foods  # noqa: F401
