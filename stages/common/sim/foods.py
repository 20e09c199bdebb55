"""Food models: the parameters in foods.toml built as PyBullet bodies, and the geometry the mechanisms need."""
from __future__ import annotations

import json
import tomllib
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from stages.common.sim._pb import p

from stages.common.sim import contacts, world

FOODS_TOML = Path(__file__).with_name("foods.toml")
DATA_FILES = ("foods.toml",)   # what this module reads: the code hash of every stage using it covers the file
COLORS = {"piece": [0.9, 0.6, 0.2, 1], "layers": [0.95, 0.85, 0.6, 1], "particles": [0.97, 0.97, 0.9, 1]}


def load_foods(path: Path | str = FOODS_TOML) -> dict:
    """The food models as hand-set in foods.toml: {food: model}."""
    with open(path, "rb") as f:
        return tomllib.load(f)


def calibrated(foods: dict, calibration) -> dict:
    """The food models with a calibration table's factors applied (stages/calibrate.py's output: a row per food with
    hold, pierce and what they were fitted to); a calibrated food carries {"calibration": {"hold", "pierce", ...}}.
    A food the table does not name is unchanged."""
    foods = dict(foods)
    for row in calibration.sort_values("food").to_dict("records"):
        name = row["food"]
        if name in foods:
            foods[name] = apply_factors(foods[name], float(row["hold"]), float(row["pierce"]))
            foods[name]["calibration"] = {
                "hold": float(row["hold"]), "pierce": float(row["pierce"]),
                "observed": f"{row['actions']} {row['aggregate']}: {row['observed_low']:g}-{row['observed_high']:g} "
                            f"of {row['n']}", "residual": float(f"{row['residual_fitted']:.6g}")}
    return foods


def apply_factors(model: dict, hold: float, pierce: float) -> dict:
    """A copy of a food model with its hold strength (hold_per_cm, lateral_per_cm; a particle food's cohesion) times
    hold and its break-in
    force (pierce_force; a sheet's wedge_force) times pierce, in every layer of a layered food."""
    m = json.loads(json.dumps(model))
    if m.get("form") == "particles" and "cohesion" in m:
        # grains' grip on the tines and on each other are the same stickiness (starch, paste): scaled together
        m["cohesion"] = float(m["cohesion"]) * hold
    for src in (m["layers"] if m.get("form") == "layers" else [m]):
        for k in ("hold_per_cm", "lateral_per_cm"):
            src[k] = float(src[k]) * hold
        src["pierce_force"] = float(src["pierce_force"]) * pierce
        if "wedge_force" in src:
            src["wedge_force"] = float(src["wedge_force"]) * pierce
    return m


@dataclass
class Body:
    """One rigid body of a food: a piece, a half of a fragile piece, a layer or a particle cluster."""
    id: int
    item: int                 # which item it belongs to (layers: the layer index; particles: the cluster)
    shape: str
    half: np.ndarray          # half extents (box), or (r, r, r) sphere, (r, r, h/2) cylinder, (L/2, r, r) capsule
    mass: float
    pierce_force: float
    hold_per_cm: float
    lateral_per_cm: float
    sheet: bool = False
    wedge_force: float = 0.0
    wedge_travel: float = 0.0   # m of tine dragged across the sheet (at wedge_force) that gathers it into a fold
    sheet_fold: float = 0.0
    slip_damping: float = 0.0   # N*s/m per cm of tine: viscous resistance to slipping along the tines (gels)


@dataclass
class Food:
    name: str
    form: str
    bodies: list[Body]
    item_mass: float                          # the mass that counts as "the whole item" (piece / all layers)
    cohesion: list[tuple[int, int, float]] = field(default_factory=list)   # (constraint id, _, strength)
    parts: int = 1
    bond_bodies: list[tuple[int, int]] = field(default_factory=list)   # particles: the two bodies of each bond
    # contacts.body_values of the scene: what the food's bodies carry, and what the utensil and both plates must
    # carry for the declared pairs (contacts.pairs) to come out of Bullet's combination rules
    contact: dict = field(default_factory=dict)
    pairs: dict = field(default_factory=dict)


def inside(points: np.ndarray, b: Body, caught: bool = False, margin: float = 0.0) -> np.ndarray:
    """Which points (body frame, (N, 3)) lie inside the body's shape grown by margin."""
    h = b.half.copy()
    if b.sheet and caught:
        h[2] = max(h[2], b.sheet_fold / 2)   # a caught leaf folds over the tines
    h = h + margin
    x, y, z = points[:, 0], points[:, 1], points[:, 2]
    if b.shape == "box":
        return (np.abs(x) <= h[0]) & (np.abs(y) <= h[1]) & (np.abs(z) <= h[2])
    if b.shape == "sphere":
        return np.einsum("ij,ij->i", points, points) <= h[0] ** 2
    if b.shape == "cylinder":
        return (x * x + y * y <= h[0] ** 2) & (np.abs(z) <= h[2])
    if b.shape == "capsule":   # along x
        cx = np.clip(x, -(h[0] - h[1]), h[0] - h[1])
        return (x - cx) ** 2 + y * y + z * z <= h[1] ** 2
    raise ValueError(b.shape)


def _shape(cid, shape, half, visual, color):
    if shape == "box":
        kw = {"halfExtents": list(half)}
        g = p.GEOM_BOX
        orn = [0, 0, 0, 1]
    elif shape == "sphere":
        kw, g, orn = {"radius": half[0]}, p.GEOM_SPHERE, [0, 0, 0, 1]
    elif shape == "cylinder":
        kw, g, orn = {"radius": half[0], "height": 2 * half[2]}, p.GEOM_CYLINDER, [0, 0, 0, 1]
    elif shape == "capsule":   # pybullet capsules lie along z: turn onto x
        kw, g = {"radius": half[1], "height": 2 * (half[0] - half[1])}, p.GEOM_CAPSULE
        orn = p.getQuaternionFromEuler([0, np.pi / 2, 0])
    else:
        raise ValueError(shape)
    col = p.createCollisionShape(g, collisionFrameOrientation=orn, physicsClientId=cid, **kw)
    vis = -1
    if visual:
        vkw = dict(kw)
        if shape == "cylinder" or shape == "capsule":
            vkw = {"radius": kw["radius"], "length": kw["height"]}
        vis = p.createVisualShape(g, visualFrameOrientation=orn, rgbaColor=color, physicsClientId=cid, **vkw)
    return col, vis


def _make(cid, shape, half, mass, pos, orn, dyn: dict, visual, color):
    col, vis = _shape(cid, shape, half, visual, color)
    bid = p.createMultiBody(mass, col, vis, basePosition=list(pos), baseOrientation=list(orn), physicsClientId=cid)
    contacts.apply(p, cid, bid, dyn, contacts.FOOD)
    return bid


def _reference_mass(m: dict, scale: float) -> float:
    """The mass of the body whose contacts the pairs' damping is computed for: the piece (a half of a two-part
    piece), a grain, the bottom layer (the layer on the plate; the others' damping is for its mass too)."""
    if m["form"] == "particles":
        return float(m["mass"])
    if m["form"] == "layers":
        return float(m["layers"][0]["mass"]) * scale ** 3
    return float(m["mass"]) * scale ** 3 / (2.0 if int(m.get("parts", 1)) == 2 else 1.0)


def _half(shape, size) -> np.ndarray:
    s = np.asarray(size, dtype=float) / 2
    if shape == "sphere":
        return np.array([s[0]] * 3)
    if shape == "cylinder":
        return np.array([s[0], s[0], s[2]])
    if shape == "capsule":
        return np.array([s[0], s[1], s[1]])
    return s


def build_food(cid: int, name: str, m: dict, pose: tuple, scale: float, friction_scale: float,
               settled: np.ndarray | None = None, visual: bool = False, plate_stiffness: float = 10000.0) -> Food:
    """Build a food at pose (x, y, yaw) on the plate. Sizes scale by `scale` (density kept), friction by friction_scale.
    Its contact pairs (contacts.pairs) are realised on its bodies; Food.contact holds what the utensil and the two
    plates must carry (executor.build_scene applies them).

    Particle foods are placed at their settled cluster poses (`settled`, (n, 7) xyz + quaternion relative to the
    pile centre), turned and moved with the pile pose.
    """
    x0, y0, yaw = pose
    q_yaw = p.getQuaternionFromEuler([0, 0, yaw])
    R = np.array(p.getMatrixFromQuaternion(q_yaw)).reshape(3, 3)
    pr = contacts.pairs(m, _reference_mass(m, scale), plate_stiffness, friction_scale)
    dyn = contacts.body_values(pr)
    fd = dyn["food"]
    color = COLORS[m["form"]]
    mat = lambda src: dict(pierce_force=src["pierce_force"], hold_per_cm=src["hold_per_cm"],  # noqa: E731
                           lateral_per_cm=src["lateral_per_cm"], slip_damping=float(src.get("slip_damping", 0.0)))
    bodies: list[Body] = []
    cohesion = []
    if m["form"] == "particles":
        half = (np.array([m["length"] / 2, m["radius"], m["radius"]]) if m["shape"] == "capsule"
                else np.array([m["radius"]] * 3))
        for k, row in enumerate(settled):
            pos = R @ row[:3] + [x0, y0, 0]
            orn = p.multiplyTransforms([0, 0, 0], q_yaw, [0, 0, 0], row[3:])[1]
            bid = _make(cid, m["shape"], half, m["mass"], pos, orn, fd, visual, color)
            bodies.append(Body(bid, k, m["shape"], half, m["mass"], **mat(m)))
        cohesion, bonds = _bond_pile(cid, bodies, settled, half, m)
        return Food(name, "particles", bodies, float(m["mass"]) * len(bodies), cohesion, bond_bodies=bonds,
                    contact=dyn, pairs=pr)
    if m["form"] == "layers":
        z = world.PLATE_TOP
        total = 0.0
        for k, layer in enumerate(m["layers"]):
            t = layer["thickness"] * scale
            half = np.array([m["size"][0] * scale / 2, m["size"][1] * scale / 2, t / 2])
            mass = layer["mass"] * scale ** 3
            bid = _make(cid, "box", half, mass, [x0, y0, z + t / 2], q_yaw, fd, visual,
                        [0.95, 0.85 - 0.15 * k, 0.6, 1])
            bodies.append(Body(bid, k, "box", half, mass, **mat(layer)))
            z += t
            total += mass
        return Food(name, "layers", bodies, total, contact=dyn, pairs=pr)
    half = _half(m["shape"], m["size"]) * scale
    mass = m["mass"] * scale ** 3
    sheet = dict(sheet=bool(m.get("sheet", False)), wedge_force=float(m.get("wedge_force", 0.0)),
                 wedge_travel=float(m.get("wedge_travel", 0.0)), sheet_fold=float(m.get("sheet_fold", 0.0)))
    zc = world.PLATE_TOP + half[2]
    parts = int(m.get("parts", 1))
    if parts == 2:   # two halves along the major axis, held together by the material's cohesion
        hh = half * [0.5, 1, 1]
        ids = []
        for sgn in (-1, 1):
            pos = R @ [sgn * hh[0], 0, 0] + [x0, y0, zc]
            bid = _make(cid, "box", hh, mass / 2, pos, q_yaw, fd, visual, color)
            bodies.append(Body(bid, 0, "box", hh, mass / 2, **mat(m), **sheet))
            ids.append(bid)
        c = p.createConstraint(ids[0], -1, ids[1], -1, p.JOINT_FIXED, [0, 0, 0], [hh[0], 0, 0], [-hh[0], 0, 0],
                               physicsClientId=cid)
        p.changeConstraint(c, maxForce=float(m["part_strength"]), physicsClientId=cid)
        cohesion.append((c, 0, float(m["part_strength"])))
    else:
        bid = _make(cid, m["shape"], half, mass, [x0, y0, zc], q_yaw, fd, visual, color)
        bodies.append(Body(bid, 0, m["shape"], half, mass, **mat(m), **sheet))
    return Food(name, "piece", bodies, mass, cohesion, parts, contact=dyn, pairs=pr)


def _bond_pile(cid: int, bodies: list[Body], settled: np.ndarray, half: np.ndarray, m: dict) -> list:
    """Sticky grains: neighbours of the settled pile (centres closer than bond_reach diameters) are bonded with
    strength `cohesion` (N); a bond breaks when its load reaches it (executor). bond = "fixed" holds the pair's
    relative pose (a stiff clump); bond = "point" joins them at the midpoint of their centres, so bonded clusters
    hinge about each other as a paste deforms (and the solver has half the rows per bond)."""
    strength = float(m.get("cohesion", 0.0))
    if strength <= 0:
        return [], []
    pts = settled[:, :3]
    reach = 2.0 * float(np.max(half)) * float(m.get("bond_reach", 1.15))
    d = np.linalg.norm(pts[:, None] - pts[None], axis=2)
    point = str(m.get("bond", "fixed")) == "point"
    out, pairs = [], []
    for i, j in zip(*np.nonzero(np.triu(d < reach, 1))):
        (pa, qa), (pb, qb) = (p.getBasePositionAndOrientation(bodies[k].id, physicsClientId=cid) for k in (i, j))
        if point:
            mid = (np.array(pa) + np.array(pb)) / 2
            ia, ib = p.invertTransform(pa, qa), p.invertTransform(pb, qb)
            pvt_a = p.multiplyTransforms(ia[0], ia[1], mid.tolist(), [0, 0, 0, 1])[0]
            pvt_b = p.multiplyTransforms(ib[0], ib[1], mid.tolist(), [0, 0, 0, 1])[0]
            c = p.createConstraint(bodies[i].id, -1, bodies[j].id, -1, p.JOINT_POINT2POINT, [0, 0, 0], pvt_a, pvt_b,
                                   physicsClientId=cid)
        else:
            ia = p.invertTransform(pa, qa)
            rp, rq = p.multiplyTransforms(ia[0], ia[1], pb, qb)
            c = p.createConstraint(bodies[i].id, -1, bodies[j].id, -1, p.JOINT_FIXED, [0, 0, 0], rp, [0, 0, 0],
                                   parentFrameOrientation=rq, physicsClientId=cid)
        p.changeConstraint(c, maxForce=strength, physicsClientId=cid)
        out.append((c, 0, strength))
        pairs.append((bodies[i].id, bodies[j].id))
    return out, pairs


def _dome(n: int, r: float, base: float, height: float) -> np.ndarray:
    """n cluster centres filling a spherical cap (base radius, height) on the plate, loosely packed (2.1 r apart)
    on a jittered square lattice, lowest and most central first: a heaped portion before it is poured."""
    g = 2.1 * r
    k = int(np.ceil(base / g)) + 1
    xs = np.arange(-k, k + 1) * g
    zs = world.PLATE_TOP + r + 0.001 + np.arange(0, int(np.ceil(3 * height / g)) + 2) * g
    X, Y, Z = np.meshgrid(xs, xs, zs, indexing="ij")
    pts = np.column_stack([X.ravel() + (np.arange(X.size) % 2) * 0.25 * g, Y.ravel(), Z.ravel()])
    # the cap's sphere: radius Rs with its centre below the plate so that it meets the plate at `base`
    Rs = (base ** 2 + height ** 2) / (2 * height)
    c = np.array([0.0, 0.0, world.PLATE_TOP + height - Rs])
    d = np.linalg.norm(pts - c, axis=1) / Rs   # < 1: inside the cap; pour the innermost first
    order = np.lexsort((pts[:, 2], np.round(d, 6)))
    if len(order) < n:
        raise ValueError(f"pile of {n} clusters does not fit the lattice")
    return pts[order[:n]]


def settle_particles(cid: int, m: dict, seed: int, time_step: float, settle_time: float = 0.6,
                     static: dict | None = None, plate_stiffness: float = 10000.0) -> np.ndarray:
    """Drop the clusters into a pile at the plate centre once; returns their rest poses (n, 7).

    With pile_height the clusters fill a heaped cap (pile_radius x pile_height) and are poured loose, without
    bonds (grains bond where they come to rest: build_food bonds the settled neighbours); otherwise they drop from a
    golden-angle spiral of three layers with their bonds already formed (the noodles' tangle)."""
    rng = np.random.default_rng(seed)
    n = int(m["count"])
    r = float(m["radius"])
    if "pile_height" in m:
        start = _dome(n, r, float(m["pile_radius"]), float(m["pile_height"]))
        m = {**m, "cohesion": 0.0}
    else:
        ang = np.arange(n) * 2.39996  # golden-angle spiral, a compact mound
        rad = m["pile_radius"] * np.sqrt((np.arange(n) + 0.5) / n)
        start = np.column_stack([rad * np.cos(ang), rad * np.sin(ang),
                                 world.PLATE_TOP + r + 2.2 * r * (np.arange(n) % 3) + 0.002])
    yaws = rng.uniform(-np.pi, np.pi, n)
    rows = np.column_stack([start, np.array([p.getQuaternionFromEuler([0, 0, a]) for a in yaws])])
    food = build_food(cid, "pile", m, (0.0, 0.0, 0.0), 1.0, 1.0, settled=rows, plate_stiffness=plate_stiffness)
    if static:
        world.apply_contacts(cid, static, food.contact)
    for _ in range(int(round(settle_time / time_step))):
        p.stepSimulation(physicsClientId=cid)
    out = []
    for b in food.bodies:
        pos, orn = p.getBasePositionAndOrientation(b.id, physicsClientId=cid)
        out.append([*pos, *orn])
    return np.array(out)   # heights stay absolute (relative to the table)
