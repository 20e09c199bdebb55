"""Stage food_models: the simulator's food models (stages/common/sim/foods.toml) as a table, one row per food.

foods.toml is a data file the food module declares (sim.foods.DATA_FILES), so editing it changes this stage's code
hash and reruns the grid. The food models are physics only: the optional outcome calibration, the `calibration`
artifact the on-demand calibrate stage writes under the data root (`acqlib run calibrate`), is read when it exists
and applied only with `--set food_models.outcome_calibration=true`, never by default, so every finding stays a
prediction. Without a calibration run the shipped default applies: the hand-set values, no factor.
"""
from __future__ import annotations

import json

import numpy as np
import pandas as pd

from stages.common.sim import foods as sim_foods

STAGE = {
    "name": "food_models",
    "exclusion_key": "food",   # its exclusion rows name foods
    "inputs": ["calibration"],
    "optional_inputs": ["calibration"],   # the calibrate stage's output when it ran; never built for this stage
    "outputs": ["food_models"],
    "params": {
        # only these foods of foods.toml (e.g. ["grape", "jello"] for a quick grid); empty: every food
        "only_foods": [],
        # true: apply the hold and pierce factors of the calibration artifact (`acqlib run calibrate`; none yet:
        # the hand-set values); false: physics only, every finding stays a prediction
        "outcome_calibration": False,
    },
}

REQUIRED = {
    "piece": ["shape", "size", "mass", "friction", "stiffness", "pierce_force", "hold_per_cm", "lateral_per_cm"],
    "layers": ["size", "friction", "stiffness", "layers"],
    "particles": ["shape", "count", "radius", "mass", "pile_radius", "friction", "stiffness", "pierce_force",
                  "hold_per_cm", "lateral_per_cm"],
}
LAYER_REQUIRED = ["thickness", "mass", "pierce_force", "hold_per_cm", "lateral_per_cm"]
COLUMNS = ["food", "form", "shape", "n_bodies", "item_mass_g", "size_x", "size_y", "size_z", "friction", "stiffness",
           "pierce_force", "hold_per_cm", "lateral_per_cm", "parts", "part_strength", "sheet", "params_json"]


def _problem(name: str, m) -> str | None:
    if not isinstance(m, dict):
        return "not a table"
    form = m.get("form")
    if form not in REQUIRED:
        return f"unknown form {form!r}"
    missing = [k for k in REQUIRED[form] if k not in m]
    if form == "layers" and not missing:
        missing = [f"layers[{i}].{k}" for i, layer in enumerate(m["layers"]) for k in LAYER_REQUIRED if k not in layer]
    if missing:
        return "missing " + ", ".join(missing)
    if int(m.get("parts", 1)) == 2 and "part_strength" not in m:
        return "parts = 2 without part_strength"
    return None


def run(tables, params):
    foods = sim_foods.load_foods()
    if params.get("only_foods"):
        unknown = sorted(set(params["only_foods"]) - set(foods))
        if unknown:
            raise ValueError(f"food_models.only_foods names {', '.join(unknown)}, not in foods.toml "
                             f"(foods: {', '.join(sorted(foods))})")
        foods = {name: foods[name] for name in params["only_foods"]}
    if params.get("outcome_calibration") and "calibration" in tables:
        foods = sim_foods.calibrated(foods, tables["calibration"])
    return food_table(foods)


def food_table(foods: dict) -> dict:
    """{"food_models": a row per valid food model, "exclusions": the others, each with the reason}."""
    rows, excl = [], []
    for name in sorted(foods):
        m = foods[name]
        try:
            why = _problem(name, m) or _row(name, m)
        except (TypeError, ValueError, KeyError, IndexError) as exc:  # a value of the wrong kind in the data file
            why = f"{type(exc).__name__}: {exc}"
        if isinstance(why, str):
            excl.append({"key": name, "rule": "food_model", "file": "foods.toml", "value": np.nan,
                         "threshold": np.nan, "reason": why})
            continue
        rows.append(why)
    out = {"food_models": pd.DataFrame(rows, columns=COLUMNS)}
    if excl:
        out["exclusions"] = pd.DataFrame(excl)
    return out


def _row(name: str, m: dict) -> dict:
    """One food_models row from a food's parameters."""
    form = m["form"]
    if form == "layers":
        mass, n, size = sum(layer["mass"] for layer in m["layers"]), len(m["layers"]), list(m["size"])
        size[2] = sum(layer["thickness"] for layer in m["layers"])
        first = m["layers"][0]
    elif form == "particles":
        mass, n = m["mass"] * m["count"], int(m["count"])
        size, first = [2 * m["pile_radius"], 2 * m["pile_radius"], 2 * m["radius"]], m
    else:
        mass, n, size, first = m["mass"], int(m.get("parts", 1)), list(m["size"]), m
    return {"food": name, "form": form, "shape": m.get("shape", "box"), "n_bodies": n,
            "item_mass_g": 1000.0 * mass, "size_x": size[0], "size_y": size[1], "size_z": size[2],
            "friction": m["friction"], "stiffness": m["stiffness"], "pierce_force": first["pierce_force"],
            "hold_per_cm": first["hold_per_cm"], "lateral_per_cm": first["lateral_per_cm"],
            "parts": int(m.get("parts", 1)), "part_strength": float(m.get("part_strength", np.nan)),
            "sheet": bool(m.get("sheet", False)), "params_json": json.dumps(m, sort_keys=True)}
