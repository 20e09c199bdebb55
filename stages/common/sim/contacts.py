"""Contact properties per pair of materials, and the per-body values that make Bullet produce exactly them.

Bullet has no pair table: every body (and every link of a multibody) carries its own friction, rolling friction,
contact stiffness and damping, and each contact point combines the two bodies' values (btManifoldResult,
bullet3 src/BulletCollision/CollisionDispatch/btManifoldResult.cpp: calculateCombinedFriction,
calculateCombinedRollingFriction, calculateCombinedContactStiffness, calculateCombinedContactDamping):

- friction: the product mu_a * mu_b, clamped to 10;
- rolling (and spinning) friction: r_a * mu_b + mu_a * r_b, clamped to 10;
- stiffness: in series, 1 / (1 / k_a + 1 / k_b) (a body without its own has BT_LARGE_FLOAT);
- damping: the sum d_a + d_b (a body without its own has 0.1).

So the pairs are declared here (food on plate, tine on food, food on food, tine on plate) and the bodies' values are
solved from them (`body_values`). The plate exists twice, at the same place: one copy collides only with the food, the
other only with the utensil (collision groups), so the food-plate and tine-plate pairs are independent of each other.
With one food per scene, four pairs and four bodies (food, utensil, the food's plate, the utensil's plate) the solution
is exact; `combine` applies Bullet's rules to read the pairs back (tests/test_sim_contacts.py).

Damping is critical for each pair's own masses (2 sqrt(k m), m the lighter body's mass: the food's against the driven
utensil and the static plate, half a grain's between two grains), so no pair rings and none is overdamped by another
body's value (the plate's damping was once computed for 50 g and added to every food's contact).
"""
from __future__ import annotations

import math
from dataclasses import dataclass

# Collision groups: the food collides with itself, the utensil and its own plate; the utensil with the food and its
# own plate (Bullet: two proxies collide when each one's group is in the other's mask).
FOOD, UTENSIL, PLATE_FOOD, PLATE_UTENSIL = 1, 2, 4, 8
MASKS = {FOOD: FOOD | UTENSIL | PLATE_FOOD, UTENSIL: FOOD | PLATE_UTENSIL, PLATE_FOOD: FOOD, PLATE_UTENSIL: UTENSIL}

# Named estimates (no measurement of these pairs for the test foods was found):
TINE_FOOD_FRICTION = 0.5      # stainless steel on moist produce (dry-to-wet steel on fruit and vegetables, 0.3-0.6)
TINE_PLATE_FRICTION = 0.3     # stainless steel on glazed ceramic (0.2-0.4)
FORK_MASS = 0.034             # kg, fork with its four tines (utensils.py): the mass against the plate
RIGID = 1e12                  # N/m: a body whose own compliance is negligible in a pair
MAX_COMBINED = 10.0           # Bullet's clamp on combined friction


@dataclass(frozen=True)
class Pair:
    friction: float
    rolling: float          # rolling and spinning friction (m), as Bullet combines them
    stiffness: float        # N/m per contact point
    damping: float          # N*s/m per contact point


def critical(k: float, m: float) -> float:
    return 2.0 * math.sqrt(k * m)


def series(*ks: float) -> float:
    return 1.0 / sum(1.0 / k for k in ks)


def pairs(model: dict, body_mass: float, plate_stiffness: float, friction_scale: float = 1.0) -> dict[str, Pair]:
    """The declared pairs of one food (foods.toml), for one of its bodies of mass body_mass (kg).

    friction: the food on the plate (the pair's coefficient, as measured by tilting or pulling a piece on a plate);
    tine_friction (default TINE_FOOD_FRICTION): steel tines on the food; self_friction (default friction): food on
    food (grains, layers); rolling_friction: the food on the plate and on itself. stiffness is the food material's
    own, so the food meets a rigid tine with it, the plate on its mat (plate_stiffness) in series and another piece
    of itself in series with itself; the tine meets the plate with plate_stiffness. friction_scale is the seeded
    perturbation of the food's surface, on every pair it is in."""
    mu = float(model["friction"]) * friction_scale
    mu_self = float(model.get("self_friction", model["friction"])) * friction_scale
    mu_tine = float(model.get("tine_friction", TINE_FOOD_FRICTION)) * friction_scale
    roll = float(model.get("rolling_friction", 0.003))
    k = float(model["stiffness"])
    k_fp, k_ff = series(k, plate_stiffness), k / 2.0
    return {
        "food_plate": Pair(mu, roll, k_fp, critical(k_fp, body_mass)),
        # rolling on a tine (which has none of its own): the food's share of its rolling resistance, r_food =
        # roll / (2 sqrt(mu_self)), times the tine's friction value mu_tine / sqrt(mu_self): the one pair value that
        # follows from the others
        "tine_food": Pair(mu_tine, mu_tine * roll / (2.0 * mu_self), k, critical(k, body_mass)),
        "food_food": Pair(mu_self, roll, k_ff, critical(k_ff, body_mass / 2.0)),
        "tine_plate": Pair(TINE_PLATE_FRICTION, 0.0, plate_stiffness, critical(plate_stiffness, FORK_MASS)),
    }


def body_values(pr: dict[str, Pair]) -> dict[str, dict]:
    """Per-body changeDynamics values (food, utensil, plate_food, plate_utensil) whose combination by Bullet's rules
    is exactly the declared pairs. The food's own values come from food-on-food (the pair between two of its
    bodies), every other body's from its pair with the food, and the utensil's plate's from tine-on-plate."""
    ff, tf, fp, tp = pr["food_food"], pr["tine_food"], pr["food_plate"], pr["tine_plate"]
    mu_f = math.sqrt(ff.friction)
    r_f = ff.rolling / (2.0 * mu_f)
    c_f = 1.0 / (2.0 * ff.stiffness)          # compliance: k_ff = 1 / (2 c_f)
    d_f = ff.damping / 2.0
    food = _body(mu_f, r_f, c_f, d_f)
    ut = _body(tf.friction / mu_f, 0.0, 1.0 / tf.stiffness - c_f, tf.damping - d_f)
    plate_f = _body(fp.friction / mu_f, 0.0, 1.0 / fp.stiffness - c_f, fp.damping - d_f, rolling_of_other=r_f,
                    mu_other=mu_f, rolling_target=fp.rolling)
    plate_u = _body(tp.friction / ut["lateralFriction"], 0.0, 1.0 / tp.stiffness - 1.0 / ut["contactStiffness"],
                    tp.damping - ut["contactDamping"], rolling_of_other=ut["rollingFriction"],
                    mu_other=ut["lateralFriction"], rolling_target=tp.rolling)
    return {"food": food, "utensil": ut, "plate_food": plate_f, "plate_utensil": plate_u}


def _body(mu, r, c, d, rolling_of_other=0.0, mu_other=1.0, rolling_target=None) -> dict:
    if rolling_target is not None:   # r * mu_other + mu * rolling_of_other = rolling_target
        r = (rolling_target - mu * rolling_of_other) / mu_other
    bad = [n for n, v in (("friction", mu), ("rolling", r), ("compliance", c), ("damping", d)) if v < -1e-12]
    if bad or mu > MAX_COMBINED:
        raise ValueError(f"pairs not realisable by Bullet's combination rules ({', '.join(bad) or 'friction > 10'}): "
                         f"mu={mu:.4g}, rolling={r:.4g}, compliance={c:.4g}, damping={d:.4g}")
    k = 1.0 / c if c > 1.0 / RIGID else RIGID
    r = max(r, 0.0)
    return {"lateralFriction": mu, "rollingFriction": r, "spinningFriction": r, "contactStiffness": k,
            "contactDamping": max(d, 0.0)}


def combine(a: dict, b: dict) -> Pair:
    """Bullet's combination of two bodies' values (getDynamicsInfo or body_values dicts) into the pair it uses."""
    fa, fb = a["lateralFriction"], b["lateralFriction"]
    clamp = lambda x: max(-MAX_COMBINED, min(MAX_COMBINED, x))  # noqa: E731
    return Pair(clamp(fa * fb), clamp(a["rollingFriction"] * fb + fa * b["rollingFriction"]),
                series(a["contactStiffness"], b["contactStiffness"]), a["contactDamping"] + b["contactDamping"])


def dynamics(p, cid: int, body: int, link: int = -1) -> dict:
    """A body's (or link's) values as PyBullet reports them (getDynamicsInfo)."""
    info = p.getDynamicsInfo(body, link, physicsClientId=cid)
    return {"lateralFriction": info[1], "rollingFriction": info[6], "spinningFriction": info[7],
            "contactDamping": info[8], "contactStiffness": info[9]}


def apply(p, cid: int, body: int, values: dict, group: int, links=(-1,)) -> None:
    for link in links:
        p.changeDynamics(body, link, restitution=0.0, physicsClientId=cid, **values)
        p.setCollisionFilterGroupMask(body, link, group, MASKS[group], physicsClientId=cid)
