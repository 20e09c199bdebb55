"""Stage online_pool: the contexts the online experiment (Experiment 2) sees, for every food instance of Experiment 1.

Experiment 1 ran every action (baselines, medoids, templates) on the same seeded food instances: trial k of a food is
one perturbed piece (pose, size, friction) that every action met. That makes it a full-information pool: for each
(food, trial) the outcome of every arm is known. This stage adds the contexts:

- `visual_contexts`, one row per (food, trial): the features of stages.common.contexts.VISUAL_FEATURES, from a
  top-down RGB-D image rendered in PyBullet (TINY renderer) from a camera above the plate, of that trial's food
  instance before the utensil moves (the simulator's build_scene for the rollout's seed); `view_png` holds the image
  of trial 0 (for the report);
- `context_training`, one row per (food, render): the same features of `training_renders` further instances of each
  food, with seeds of their own (stable_seed(sim_seed, food, "context_training", i)), never a pool trial's. They are
  the classified template's training set (SCONE: a classifier trained on the training foods' observations, here the
  renders of each simulated food that is also a demonstration food) and the held-out data of the separability figure;
- `online_pool`, one row per (food, action, trial): success, failure, and the haptic post hoc features
  (stages.common.contexts.HAPTIC_FEATURES) of that rollout's `contact_trace` (the F/T trace after first contact).
  `contact` is False when the trace is empty (the fork never touched the food) or absent (a rollouts table from a
  simulator without contact traces: then every post hoc feature is 0 and `haptic_source` says "missing").
  The post hoc features are those of the trace as ada_feeding crops HapticNet's input (posthoc_crop
  "ada_feeding", contexts.hapticnet_crop: from one sample before |fz| passes 10% of its peak); `posthoc_ok` is
  False where that crop fails, and the post hoc policy then refuses the trial as ada_feeding does ("Bad Posthoc").

One task per food (fan_out_by "food").
"""
from __future__ import annotations

import json

import cv2
import numpy as np
import pandas as pd
from stages.common.sim._pb import p   # pybullet, its start-up banner silenced

from stages.common import contexts
from stages.common.sim import executor, world
from stages.common.sim.executor import stable_seed
from stages.common.sim.settings import SIM_SHARED

STAGE = {
    "name": "online_pool",
    "inputs": ["rollouts", "template_rollouts", "food_models"],
    "outputs": ["visual_contexts", "online_pool", "context_training"],
    "fan_out_by": "food",
    "fan_out_from": "food_models",
    "params": {
        "image_size": 200,          # px, square
        "camera_height": 0.35,      # m above the table, looking straight down at the plate centre
        "fov_deg": 40.0,            # deg, the camera's field of view (a square image: the same across and down)
        # "ada_feeding": HapticNet's crop (10% of the peak |fz|; a failed crop refuses the update,
        # contexts.hapticnet_crop); "z_threshold": |fz| > z_threshold
        "posthoc_crop": "ada_feeding",
        "z_threshold": 0.5,         # N of |fz| that marks contact (posthoc_crop "z_threshold")
        "window": 0.2,              # s of trace after the cut
        "training_renders": 10,     # further seeded instances per food, rendered only: the food classifier's data
    },
    "shared": SIM_SHARED,           # the simulator's settings, to rebuild each rollout's scene as rollouts built it
}
NEAR, FAR = 0.01, 1.0
POOL_COLUMNS = (["food", "action", "kind", "trial", "seed", "success", "failure", "contact", "posthoc_ok",
                 "haptic_source"]
                + contexts.HAPTIC_FEATURES)
VISUAL_COLUMNS = ["food", "trial", "seed"] + contexts.VISUAL_FEATURES + ["mask_pixels", "view_png"]
TRAINING_COLUMNS = ["food", "render", "seed"] + contexts.VISUAL_FEATURES + ["mask_pixels"]


def render_top(cid: int, size: int, height: float, fov_deg: float):
    """RGB (H, W, 3), depth (m), segmentation buffer, and a pixel's footprint on the plate floor (m)."""
    view = p.computeViewMatrix([0, 0, height], [0, 0, 0], [0, 1, 0], physicsClientId=cid)
    proj = p.computeProjectionMatrixFOV(fov_deg, 1.0, NEAR, FAR, physicsClientId=cid)
    _, _, rgba, depth, seg = p.getCameraImage(size, size, view, proj, renderer=p.ER_TINY_RENDERER,
                                              physicsClientId=cid)
    rgb = np.asarray(rgba, dtype=np.uint8).reshape(size, size, 4)[:, :, :3]
    depth_m = contexts.depth_to_metres(np.asarray(depth).reshape(size, size), NEAR, FAR)
    plate_depth = height - world.PLATE_TOP
    pixel_m = 2 * plate_depth * np.tan(np.radians(fov_deg) / 2) / size
    return rgb, depth_m, np.asarray(seg).reshape(size, size), plate_depth, pixel_m


def visual_rows(food: str, model: dict, trials: pd.DataFrame, prm: dict) -> list[dict]:
    """Render each trial's food instance (the simulator's scene for the rollout's seed); its visual context.
    `trials` has columns trial and seed; the image of the lowest trial is kept as `view_png`."""
    sim = executor.params_from(prm)
    colour = list(model.get("color", contexts.APPEARANCE.get(food, contexts.DEFAULT_COLOR)))[:3] + [1.0]
    settled = executor.settled_pile(food, model, sim)   # the pile every rollout of a particle food starts from
    cid = world.connect()
    try:
        rows = []
        for t in trials.to_dict("records"):
            _, fd, _, _ = executor.build_scene(cid, food, model, int(t["seed"]), sim, settled=settled, visual=True)
            for b in fd.bodies:
                p.changeVisualShape(b.id, -1, rgbaColor=colour, physicsClientId=cid)
            world.add_plate_visual(cid)
            rgb, depth_m, seg, plate_depth, pixel_m = render_top(cid, int(prm["image_size"]),
                                                                 float(prm["camera_height"]), float(prm["fov_deg"]))
            mask = np.isin(seg & ((1 << 24) - 1), [b.id for b in fd.bodies])
            feats = contexts.visual_features(rgb, depth_m, mask, plate_depth, pixel_m)
            png = b""
            if int(t["trial"]) == int(trials["trial"].min()):
                ok, enc = cv2.imencode(".png", cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR))
                png = enc.tobytes() if ok else b""
            rows.append({"food": food, "trial": int(t["trial"]), "seed": int(t["seed"]),
                         **dict(zip(contexts.VISUAL_FEATURES, feats)), "mask_pixels": int(mask.sum()),
                         "view_png": png})
        return rows
    finally:
        p.disconnect(cid)


def pool_rows(r: pd.DataFrame, prm: dict) -> pd.DataFrame:
    if prm["posthoc_crop"] not in ("ada_feeding", "z_threshold"):
        raise ValueError(f"online_pool.posthoc_crop must be 'ada_feeding' or 'z_threshold' (got {prm['posthoc_crop']!r})")
    has_trace = "contact_trace" in r.columns
    feats, contact, ok = [], [], []
    for cell in (r["contact_trace"] if has_trace else [None] * len(r)):
        tr = contexts.trace_array(cell)
        f, c = contexts.haptic_features(tr, float(prm["z_threshold"]), float(prm["window"]))
        if prm["posthoc_crop"] == "ada_feeding":
            f, o = contexts.posthoc_features(tr, float(prm["window"]))
        else:
            o = c
        feats.append(f)
        contact.append(c)
        ok.append(o)
    out = r[["food", "action", "kind", "trial", "seed", "success", "failure"]].copy()
    out["success"] = out["success"].astype(bool)
    out["contact"] = contact
    out["posthoc_ok"] = ok
    out["haptic_source"] = "contact_trace" if has_trace else "missing"
    out[contexts.HAPTIC_FEATURES] = np.array(feats).reshape(len(r), len(contexts.HAPTIC_FEATURES))
    return out


def run(tables, params):
    prm = {**STAGE["params"], **(params or {})}
    r = pd.concat([t for t in (tables["rollouts"], tables["template_rollouts"]) if len(t)], ignore_index=True) \
        if len(tables["template_rollouts"]) else tables["rollouts"]
    vis, pools, excl, train = [], [], [], []
    for fm in tables["food_models"].sort_values("food").to_dict("records"):
        food = fm["food"]
        mine = r[r["food"] == food]
        if not len(mine):
            continue
        trials = mine.drop_duplicates("trial").sort_values("trial")
        n_train = int(prm["training_renders"])
        extra = pd.DataFrame({"trial": range(n_train), "seed": [
            int(stable_seed(int(prm["sim_seed"]), food, "context_training", i).generate_state(1)[0])
            for i in range(n_train)]})
        try:
            vis += visual_rows(food, json.loads(fm["params_json"]), trials, prm)
            train += [{**{k: v for k, v in r.items() if k not in ("trial", "view_png")}, "render": r["trial"]}
                      for r in visual_rows(food, json.loads(fm["params_json"]), extra, prm)]
        except Exception as e:  # a food that cannot be rendered has no context: it leaves the online experiment
            excl.append({"key": food, "rule": "render", "file": "", "value": np.nan, "threshold": np.nan,
                         "reason": f"{type(e).__name__}: {e}"})
            continue
        pools.append(pool_rows(mine, prm))
    pool = pd.concat(pools, ignore_index=True) if pools else pd.DataFrame(columns=POOL_COLUMNS)
    out = {"visual_contexts": pd.DataFrame(vis, columns=VISUAL_COLUMNS), "online_pool": pool[POOL_COLUMNS],
           "context_training": pd.DataFrame(train, columns=TRAINING_COLUMNS)}
    if excl:
        out["exclusions"] = pd.DataFrame(excl)
    return out
