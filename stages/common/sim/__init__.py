"""PyBullet simulation of food acquisition, used to validate an action library (the paper's Experiment 1, Sec. 5).

world: client, table, plate with rim.  utensils: fork (four tines at real dimensions) and spoon.
foods: food models from foods.toml, built as rigid pieces, layers or particle clusters.
executor: runs one schema action on one food with the schema's semantics and judges it by the paper's criteria.
  Entry points: build_scene (the world with one seeded food instance, as a rollout starts: e.g. to render a camera
  image before acting), settled_pile (a particle food's pile), trial_seed, run_trial, run_food.
contacts: the contact pairs (tine-food, food-plate, food-food, tine-plate) and the per-body values that make Bullet's
  combination rules give exactly them.  perception: the robot stack's food frame from a top-down depth image.
force_fit: the arm's compliance fitted to the demonstrations' recorded forces (no outcome used).
paper: the paper's Experiment 1 findings as checks, and its Cluster IDs for its medoids.
foods.toml holds the hand-set food models; the on-demand calibrate stage (`acqlib run calibrate`) fits factors to the
baseline outcomes of observed_baselines_corl23.csv into the `calibration` artifact, which food_models applies only
when asked (outcome_calibration).
settings: SimParams, the simulator's settings, declared once; they are the pipeline's shared values sim_* and
  robot_* (stages/__init__.py SHARED). The package imports none of its modules at import, so reading settings loads no pybullet.
"""

from pathlib import Path


def observed_outcomes_file() -> Path:
    """The observed robot outcomes calibration fits by default: the paper's baseline results (Sec. 5.2)."""
    return Path(__file__).with_name("observed_baselines_corl23.csv")
