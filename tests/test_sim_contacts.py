"""Contact pairs (issue 29): the declared pair values are what Bullet uses, read back from PyBullet; the robot's aim."""
from __future__ import annotations

import dataclasses

import numpy as np
import pybullet as p
import pytest

from stages.common import schema
from stages.common.sim import contacts, executor, foods, perception, world

PRM = executor.SimParams(pos_range=0.0, yaw_range=0.0, size_range=0.0, friction_range=0.0, frame_pos_noise=0.0,
                         frame_yaw_noise=0.0, hold_time=1.0)
FIELDS = ("friction", "rolling", "stiffness", "damping")


def _scene(food: str, prm=PRM):
    """A rollout's scene with its utensil (VS, as the library writes it), not yet run."""
    from stages.common import actions as acts
    vs = acts.BASELINES[0]
    a = dict.fromkeys(schema.SCHEMA_COLUMNS, 0.0) | {"action": "VS", "kind": "baseline", "utensil": "fork"}
    a.update(zip(schema.INITIAL_TRANSLATION, vs["pre_pos"]))
    a.update(zip(schema.INITIAL_ROTATION, acts.euler_from_wxyz(vs["pre_quat"])[0]))
    a.update(zip(schema.TARGET_OFFSET, vs["pre_offset"]))
    a["Pre_Grasp_Force_Threshold"] = 20.0
    model = foods.load_foods()[food]
    cid = executor._client()
    return cid, executor._Rollout(cid, a, food, model, 1, prm, executor.settled_pile(food, model, prm), False,
                                  (160, 120))


@pytest.mark.parametrize("food", sorted(foods.load_foods()))
def test_every_declared_pair_is_what_bullet_combines_from_the_bodies_it_reads_back(food):
    """getDynamicsInfo of the food's bodies, the fork (base and tines) and both plates, combined by Bullet's rules
    (btManifoldResult), gives each declared pair to 1e-8 (a rigid body counts 1e12 N/m)."""
    cid, r = _scene(food)
    read = lambda b, link=-1: contacts.dynamics(p, cid, b, link)  # noqa: E731
    fork = r.tr.fork
    body = r.food.bodies[0].id
    got = {"food_food": contacts.combine(read(body), read(r.food.bodies[-1].id)),
           "food_plate": contacts.combine(read(body), read(r.static["plate"])),
           "tine_plate": contacts.combine(read(fork, 0), read(r.static["plate_utensil"]))}
    for link in (-1, *r.tr.ut["tines"]):   # the handle and every tine alike
        got["tine_food"] = contacts.combine(read(fork, link), read(body))
        for name, pair in r.food.pairs.items():
            for f in FIELDS:
                assert getattr(got[name], f) == pytest.approx(getattr(pair, f), rel=1e-8, abs=1e-12), (food, name, f)


def test_the_food_and_the_fork_each_touch_only_their_own_copy_of_the_plate():
    cid, r = _scene("strawberry")
    piece = r.food.bodies[0].id
    for _ in range(30):
        p.stepSimulation(physicsClientId=cid)
    assert p.getContactPoints(piece, r.static["plate"], physicsClientId=cid)
    assert not p.getContactPoints(piece, r.static["plate_utensil"], physicsClientId=cid)
    assert p.getDynamicsInfo(r.static["plate"], -1, physicsClientId=cid)[1] != pytest.approx(
        p.getDynamicsInfo(r.static["plate_utensil"], -1, physicsClientId=cid)[1])


def test_a_piece_dragged_on_the_plate_slides_at_the_declared_friction():
    """The physics, not only the bookkeeping: a piece pushed sideways on the plate by a horizontal drive shows a
    friction force of the declared food-plate coefficient times its normal force (Bullet's product of the two
    bodies' values, whatever each one is)."""
    cid, r = _scene("kiwi")
    piece = r.food.bodies[0].id
    mu = r.food.pairs["food_plate"].friction
    pos, orn = p.getBasePositionAndOrientation(piece, physicsClientId=cid)
    for _ in range(30):
        p.stepSimulation(physicsClientId=cid)
    pos, orn = p.getBasePositionAndOrientation(piece, physicsClientId=cid)
    ratios = []
    for k in range(60):   # the piece driven at 2 cm/s in x, free in z (its weight on the plate)
        p.resetBaseVelocity(piece, [0.02, 0, p.getBaseVelocity(piece, physicsClientId=cid)[0][2]], [0, 0, 0],
                            physicsClientId=cid)
        p.stepSimulation(physicsClientId=cid)
        cs = p.getContactPoints(piece, r.static["plate"], physicsClientId=cid)
        fn = sum(c[9] for c in cs)
        ft = np.linalg.norm(sum(c[10] * np.array(c[11]) + c[12] * np.array(c[13]) for c in cs))
        if k > 10 and fn > 0:
            ratios.append(ft / fn)
    assert np.median(ratios) == pytest.approx(mu, rel=0.05)


def test_the_food_frame_is_the_masks_box_centre_at_its_mean_depth():
    """ada_feeding's frame: a sphere's mask is a disc whose mean height is the centre's + 2r/3 (the mean of
    sqrt(r^2 - rho^2) over the disc); a box's is its top."""
    for food, shape_mean in (("grape", lambda h: h[2] + 2 * h[0] / 3), ("strawberry", lambda h: 2 * h[2])):
        cid, r = _scene(food)
        b = r.food.bodies[0]
        centre = np.array(p.getBasePositionAndOrientation(b.id, physicsClientId=cid)[0])
        origin = r.T_world_food[:3, 3]
        assert np.allclose(origin[:2], centre[:2], atol=perception.PIXEL)
        assert origin[2] - world.PLATE_TOP == pytest.approx(shape_mean(b.half), abs=0.4e-3), food


def test_a_tilted_approach_aimed_at_a_grapes_centre_pierces_it():
    """Aimed where the robot aims, the line runs through the grape's centre, so the tines meet its skin head-on at
    any tilt: 30 degrees off vertical along the tines, the grape is pierced and lifted in every instance. The same
    tilt aimed at the plate floor under the centre meets the skin 30 degrees further round (a line tilted by alpha
    toward the plate point below a sphere first meets it where its normal is about 2 alpha from vertical) and pushes
    the grape away instead."""
    from scipy.spatial.transform import Rotation
    cid, r = _scene("grape")
    # TV with its tines vertical, turned 30 degrees about the food frame's Y and started 10 cm up its tines
    tv = acts_tv()
    tilt = Rotation.from_euler("y", np.radians(30.0))
    rot = tilt * Rotation.from_euler("XYZ", [tv[c] for c in schema.INITIAL_ROTATION])
    h = r.food.bodies[0].half[0]
    down = 2 * h / 3   # from the mask's mean depth to the centre
    aimed = tv | dict(zip(schema.INITIAL_ROTATION, rot.as_euler("XYZ"))) | dict(zip(
        schema.INITIAL_TRANSLATION, 0.1 * tilt.apply([0, 0, 1.0]) + [0, 0, -down])) | dict(zip(
            schema.TARGET_OFFSET, [0.0, 0.0, -down]))
    model = foods.load_foods()["grape"]
    prm = dataclasses.replace(PRM, pos_range=0.003, frame_pos_noise=0.0)
    centre = [executor.run_trial(cid, aimed, "grape", model, s, prm) for s in range(4)]
    plate = [executor.run_trial(cid, aimed, "grape", model, s, dataclasses.replace(prm, aim="plate"))
             for s in range(4)]
    assert all(x["pierced"] and x["success"] for x in centre), [x["failure"] for x in centre]
    assert not any(x["success"] for x in plate), [x["failure"] for x in plate]


def acts_tv() -> dict:
    from stages.common import actions as acts
    tv = acts.BASELINES[1]
    # kind baseline: the robot profile keeps the action's own offset
    a = dict.fromkeys(schema.SCHEMA_COLUMNS, 0.0) | {"action": "TV", "kind": "baseline", "utensil": "fork"}
    a.update(zip(schema.INITIAL_ROTATION, acts.euler_from_wxyz(tv["pre_quat"])[0]))
    a["Pre_Grasp_Force_Threshold"] = 20.0
    a["Extraction_Duration"], a[schema.EXTRACTION_LINEAR[2]] = 1.0, 0.08
    return a


def test_pairs_that_bullet_cannot_realise_are_refused():
    pr = contacts.pairs(foods.load_foods()["carrot"], 0.009, 10000.0)
    bad = dict(pr) | {"tine_food": dataclasses.replace(pr["tine_food"], damping=0.0)}
    with pytest.raises(ValueError, match="not realisable"):
        contacts.body_values(bad)


def test_the_force_fit_replays_demonstrations_on_their_foods_and_is_reproducible():
    """Calibration on physics (issue 29): each demonstration replayed on its own food (no threshold cuts it short)
    gives a simulated grasp peak next to its recorded one (twice its grasp threshold); a stiffer arm builds more
    force on the same motion, and the same inputs give the same fit."""
    import pandas as pd
    from stages import reference
    from stages.common.sim import force_fit
    pts = pd.read_csv(reference.path("action_schema_data.csv"))
    demos = force_fit.demonstrations(pts, per_food=1)
    assert set(demos["model"]) == set(force_fit.HUMAN_TO_MODEL.values())
    assert (demos["Grasp_Duration"] > 0).all()
    sub = pts[pts["Food"].isin(["broccoli", "sandwich"])]
    prm = dataclasses.replace(executor.SimParams(), hold_time=0.5)
    a = force_fit.fit(sub, prm, per_food=1, candidates=(500.0, 8000.0), workers=1)
    b = force_fit.fit(sub, prm, per_food=1, candidates=(500.0, 8000.0), workers=1)
    pd.testing.assert_frame_equal(a[0], b[0])
    assert a[1] == b[1]
    t = a[0].pivot(index="demo", columns="arm_stiffness", values="simulated_peak_n")
    assert (t[8000.0] > t[500.0]).all()
    first = sub.groupby("Food").head(1).set_index("Food")["Grasp_Force_Threshold"]
    rec = a[0].drop_duplicates("demo").set_index("food")["recorded_peak_n"]
    assert rec.to_dict() == {f: 2.0 * first[f] for f in ("broccoli", "sandwich")}
    assert a[1]["fit_foods"] == ["broccoli"] and a[1]["check_foods"] == ["sandwich"]
