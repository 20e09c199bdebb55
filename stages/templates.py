"""Stage templates: SCONE's template library, one action per training food (SCONE Sec. 4.2 and its supplement).

A food's template is the mean of that food's schema points: every schema column is averaged arithmetically (twists
are rates, thresholds and durations scalars), except the two orientations, which are averaged as rotations (scipy's
Rotation.mean of the XYZ-Euler angles: the chordal L2 mean; an arithmetic mean of Euler angles is meaningless near
+-pi). It is built from the same schema points as the medoids and has the `actions` table's columns, so it is
exported (ada_feeding YAML, with the library stage's field mapping) and simulated like them.

Outputs
- `template_actions`: one row per training food ("T_<food>", kind "template"), source_trial_id = the food,
  cluster_size = how many schema points it averages;
- library/template_library.yaml and library/template_library.csv (the 23 clustering features per template).
"""
from __future__ import annotations

import io

import numpy as np
import pandas as pd
import yaml
from scipy.spatial.transform import Rotation

from stages.common.actions import ACTION_COLUMNS, ROBOT_SHARED, apply_profile, yaml_action
from stages.common.schema import APPROACH_ROTATION, CLUSTER_FEATURES, INITIAL_ROTATION, SCHEMA_COLUMNS

YAML_PATH = "library/template_library.yaml"
CSV_PATH = "library/template_library.csv"

STAGE = {
    "name": "templates",
    "exclusion_key": "food",   # its exclusion rows name foods
    "inputs": ["schema_points"],
    "outputs": ["template_actions"],
    "files": [YAML_PATH, CSV_PATH],
    "params": {
        "min_points": 1,         # a food with fewer schema points gets no template (excluded with a reason)
    },
    "shared": ROBOT_SHARED + ["export_profile", "utensil"],   # exported as the library's actions are
}
ROTATIONS = (INITIAL_ROTATION, APPROACH_ROTATION)


def template_row(points: pd.DataFrame) -> dict:
    """The template (schema column -> value) of one food's schema points."""
    vals = points[SCHEMA_COLUMNS].astype(float)
    row = vals.mean(axis=0).to_dict()
    for cols in ROTATIONS:
        mean = Rotation.from_euler("XYZ", vals[cols].to_numpy()).mean()
        row.update(zip(cols, mean.as_euler("XYZ")))
    return row


def run(tables, params):
    p = params
    sp = tables["schema_points"]
    rows, excl = [], []
    for food, g in sp.groupby("Food", sort=True):
        good = g[np.isfinite(g[SCHEMA_COLUMNS].astype(float)).all(axis=1)]
        if len(good) < int(p["min_points"]):
            excl.append({"key": str(food), "rule": "template_points", "file": "", "value": float(len(good)),
                         "threshold": float(p["min_points"]),
                         "reason": f"{food}: {len(good)} finite schema points, fewer than min_points"})
            continue
        rows.append({"action": f"T_{food}", "kind": "template", "source_trial_id": str(food),
                     "cluster_size": float(len(good)), **template_row(good)})
    acts = pd.DataFrame(rows, columns=["action", "kind", "source_trial_id", "cluster_size"] + SCHEMA_COLUMNS)
    acts["utensil"] = p["utensil"]
    # The library's robot profile adjusts medoid rows only; a template is a data-derived action like a medoid.
    adj = apply_profile(acts.assign(kind="medoid"), p).assign(kind="template")
    acts = adj.reindex(columns=ACTION_COLUMNS).reset_index(drop=True)
    files = {YAML_PATH: yaml_text(acts, p).encode(), CSV_PATH: csv_text(acts).encode()}
    out = {"template_actions": acts, "files": files}
    if excl:
        out["exclusions"] = pd.DataFrame(excl)
    return out


def yaml_text(acts: pd.DataFrame, p) -> str:
    lines = ["# acqlib template library for ada_feeding (AcquisitionSchema fields): SCONE's per-food templates",
             f"# profile: {p['export_profile']}; one action per training food, the mean of its schema points "
             "(orientations by scipy Rotation.mean)",
             "# Quats: W, X, Y, Z (scalar first, matching Eigen)", "actions:"]
    for _, r in acts.iterrows():
        lines.append(f"  # {r['action']}: mean of {int(r['cluster_size'])} schema points of {r['source_trial_id']}")
        body = yaml.safe_dump(yaml_action(r), sort_keys=False, default_flow_style=None,
                              width=10_000).splitlines()
        lines += [("  - " if i == 0 else "    ") + s for i, s in enumerate(body)]
    return "\n".join(lines) + "\n"


def csv_text(acts: pd.DataFrame) -> str:
    out = pd.DataFrame({"Food": acts["source_trial_id"], "n_points": acts["cluster_size"].astype(int)})
    out[CLUSTER_FEATURES] = acts[CLUSTER_FEATURES].to_numpy(float)
    buf = io.StringIO()
    out.to_csv(buf, index=False, lineterminator="\n")
    return buf.getvalue()
