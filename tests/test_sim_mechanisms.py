"""Mechanisms of the PyBullet food-acquisition simulator: piercing, holding, thresholds, determinism."""
from __future__ import annotations

import dataclasses

import numpy as np
import pandas as pd
import pybullet as p
import pytest

from stages.common import frames, schema
from stages.common.sim import executor, foods, utensils

PRM = executor.SimParams(hold_time=1.0, pos_range=0.0, yaw_range=0.0, size_range=0.0, friction_range=0.0,
                         frame_pos_noise=0.0, frame_yaw_noise=0.0)


def firm_piece(**kw) -> dict:
    m = {"form": "piece", "shape": "box", "size": [0.03, 0.03, 0.02], "mass": 0.008, "friction": 0.6,
         "rolling_friction": 0.005, "stiffness": 3000.0, "pierce_force": 6.0, "hold_per_cm": 0.5,
         "lateral_per_cm": 1.0, "parts": 1}
    m.update(kw)
    return m


@pytest.fixture(scope="module")
def vs(paper_actions) -> dict:
    """The library's vertical-skewer baseline, as the library stage writes it."""
    return paper_actions.set_index("action").loc["VS"].to_dict() | {"action": "VS"}


def vertical_skewer(vs: dict, force: float) -> dict:
    a = dict(vs)
    a["Pre_Grasp_Force_Threshold"] = force
    return a


@pytest.fixture(scope="module")
def cid():
    c = p.connect(p.DIRECT)
    yield c
    p.disconnect(c)


def test_pierces_above_pierce_force_not_below(cid, vs):
    strong = executor.run_trial(cid, vertical_skewer(vs, 20.0), "firm", firm_piece(), 1, PRM)
    # each tine breaks in on its own share (pierce_force / 4 = 1.5 N): a 2 N push spread over four tines does not
    weak = executor.run_trial(cid, vertical_skewer(vs, 2.0), "firm", firm_piece(), 1, PRM)
    assert strong["pierced"] == 1 and strong["success"]
    assert abs(strong["mass_acquired_g"] - 8.0) < 1e-6
    assert weak["pierced"] == 0 and not weak["success"]
    assert weak["failure"] == "failed attempt"


def test_approach_threshold_stops_the_approach_early(cid, vs):
    weak = executor.run_trial(cid, vertical_skewer(vs, 3.0), "firm", firm_piece(), 1, PRM)
    free = executor.run_trial(cid, vertical_skewer(vs, 3.0), "firm", firm_piece(size=[0.03, 0.03, 0.0]) | {
        "size": [0.001, 0.001, 0.001], "mass": 1e-5}, 1, PRM)
    assert weak["cut_approach"] and weak["threshold_phase"] == "approach"
    # the cut comes the step the threshold is exceeded: the force cannot run far past it (the filtered reading
    # goes on rising to the raw force for about ft_filter after the cut: the bent tines' tips meet the flat top
    # at 29 degrees, a stiffer contact than straight tines, so the peak reaches about twice the threshold)
    assert 3.0 < weak["peak_force"] < 3.0 * 2.5
    # cut on the top of the 2 cm piece, well before the plate: shorter than an approach that reaches the plate
    assert weak["sim_duration"] < free["sim_duration"] - 0.1


def test_heavy_piece_with_weak_hold_slips_off(cid, vs):
    heavy = firm_piece(mass=0.05, hold_per_cm=0.02, lateral_per_cm=0.05)
    held = firm_piece(mass=0.05, hold_per_cm=1.0, lateral_per_cm=2.0)
    r_weak = executor.run_trial(cid, vertical_skewer(vs, 20.0), "heavy", heavy, 1, PRM)
    r_strong = executor.run_trial(cid, vertical_skewer(vs, 20.0), "heavy", held, 1, PRM)
    assert r_weak["pierced"] == 1 and not r_weak["success"]
    assert r_strong["success"]


def test_fragile_piece_breaks_and_half_counts(cid, vs):
    fragile = firm_piece(parts=2, part_strength=0.01, pierce_force=1.0)
    r = executor.run_trial(cid, vertical_skewer(vs, 20.0), "fragile", fragile, 1, PRM)
    assert r["broken"]
    # success needs at least half of a broken item on the fork
    assert r["success"] == (r["mass_acquired_g"] >= 0.5 * r["item_mass_g"] - 1e-6)


def test_rollouts_deterministic_for_a_seed(paper_actions):
    F = foods.load_foods()
    acts = [paper_actions.iloc[2].to_dict()]  # TA
    prm = executor.SimParams(hold_time=0.5)
    a = pd.DataFrame(executor.run_food("kiwi", F["kiwi"], acts, 2, 7, prm))
    b = pd.DataFrame(executor.run_food("kiwi", F["kiwi"], acts, 2, 7, prm))
    c = pd.DataFrame(executor.run_food("kiwi", F["kiwi"], acts, 2, 8, prm))
    pd.testing.assert_frame_equal(a, b)
    assert not np.allclose(a["piece_dx"], c["piece_dx"])


def test_robot_profile_thresholds_and_small_rotations(paper_actions, vs):
    row = paper_actions.iloc[3].to_dict()  # the first medoid
    a = executor.effective_action(row, "robot")
    assert a["Grasp_Torque_Threshold"] == 1.0 and a["Extraction_Force_Threshold"] == 50.0
    for col in schema.GRASP_ANGULAR:
        small = abs(row[col] * row["Grasp_Duration"]) <= np.radians(3)
        assert (a[col] == 0.0) == (small or row[col] == 0.0)
    assert all(a[c] == row[c] for c in schema.EXTRACTION_ANGULAR)
    # the as_is profile keeps every threshold; with the human's aim the start is the recorded one too
    assert executor.effective_action(row, "as_is", robot=executor.SimParams(aim="human")) == row
    # a baseline start given as a direction (the robot file's pre_pos [0, 0, 1]) starts 5 cm above the food
    direction = vs | {c: v for c, v in zip(schema.INITIAL_TRANSLATION, [0.0, 0.0, 1.0])}
    start = [executor.effective_action(direction, "robot")[c] for c in schema.INITIAL_TRANSLATION]
    assert np.allclose(start, [0.0, 0.0, 0.05])
    # with the robot's aim a medoid starts 5 cm from the food frame's origin along its own direction (ada_feeding
    # rescales every pre_transform); replaying a demonstration (aim human) keeps the recorded start
    init = np.array([row[c] for c in schema.INITIAL_TRANSLATION])
    robot = np.array([a[c] for c in schema.INITIAL_TRANSLATION])
    assert np.linalg.norm(robot) == pytest.approx(0.05) and np.allclose(robot / 0.05, init / np.linalg.norm(init))
    human = executor.effective_action(row, "robot", robot=executor.SimParams(aim="human"))
    assert [human[c] for c in schema.INITIAL_TRANSLATION] == list(init)


def test_spoon_runs_and_never_pierces(cid, vs):
    a = vertical_skewer(vs, 20.0) | {"utensil": "spoon"}
    r = executor.run_trial(cid, a, "firm", firm_piece(pierce_force=0.5), 1, PRM)
    assert r["pierced"] == 0


# --- the causes the paper names (Sec. 5.2): each test runs two actions that differ only in that cause, on the
# shipped food model, with the same seeded food instances ---------------------------------------------------------

G, E = "Grasp_In_Food_Twist_", "Extraction_Out_Of_Food_Twist_"


def _outcomes(cid, action, food, trials=3, prm=None):
    model = foods.load_foods()[food]
    prm = prm or executor.SimParams()
    settled = executor.settled_pile(food, model, prm)
    return [executor.run_trial(cid, action, food, model, executor.trial_seed(0, food, k), prm, settled=settled)
            for k in range(trials)]


def _food(food: str, **kw) -> dict:
    """The shipped food model with some values replaced (the mechanism tested is the same physics)."""
    return foods.load_foods()[food] | kw


def _outcomes_of(cid, action, food, model, trials=3, prm=None):
    prm = prm or executor.SimParams()
    return [executor.run_trial(cid, action, food, model, executor.trial_seed(0, food, k), prm) for k in range(trials)]


def test_jello_slides_off_a_straight_pull_and_stays_when_the_extraction_rotates(cid, vs):
    """A gel whose grip along the tines is below its weight slides off straight tines (the viscous slip_damping
    slows it to cm/s) and stays when the extraction turns the fork, taking the load across the tines. The shipped
    jello: its grip through its whole 15 mm (hold_per_cm 0.008 N/cm on 4 tines, from a gel's modulus and wet
    friction: 0.05 N) is a third of its 0.14 N weight (foods.toml). Turned by 3 rad, VS's tines end 15 degrees above
    level and carry the slice like a tray. (At 2.5 rad they end 13 degrees below level, where the wet gel's friction
    of 0.05 leaves the weight's share along them at the grip's limit: the slice slides off 2 of 3 times.)"""
    straight = vs | {E + "Linear_Z": 0.04}   # lifted at 4 cm/s for the 1 s extraction
    rotated = straight | {E + "Angular_X": 3.0}   # turning the fork meanwhile: the load goes across the tines
    gel = _food("jello")
    s = _outcomes_of(cid, straight, "jello", gel)
    r = _outcomes_of(cid, rotated, "jello", gel)
    assert all(x["pierced"] for x in s + r)            # both skewer it
    assert not any(x["success"] for x in s)            # the heavy, slippery chunk slides off straight tines
    assert all(x["success"] for x in r)                 # the rotation carries it


def test_spinach_is_acquired_only_by_wedging_with_lateral_force(cid, vs):
    """A leaf too tough for the tines pressed onto the plate is caught only by dragging the tines across it (the
    lateral friction of tines sliding over it, sim_wedge_speed; a press's static friction does not count). The
    shipped spinach (pierce_force 30 N) can be pierced by a fork pressed on it hard enough (a quarter per tine):
    here a leaf that needs 100 N, to test the wedge alone."""
    leaf = _food("spinach", pierce_force=100.0)
    # the approach ends on the leaf at the plate (the demonstrations' frame, no offset), so the drag runs below the
    # grasp threshold (VS aimed 25 mm into the plate would end pressed on its 20 N and cut the drag at once)
    at = dict.fromkeys(schema.TARGET_OFFSET, 0.0)
    prm = executor.SimParams(aim="human")
    down = _outcomes_of(cid, vs | at, "spinach", leaf, prm=prm)
    wedge = _outcomes_of(cid, vs | at | {G + "Linear_X": 0.03, "Grasp_Duration": 1.0}, "spinach", leaf, prm=prm)
    assert not any(x["success"] for x in down) and not any(x["pierced"] for x in down)
    # with the robot's bent tines (29 degrees off VS's vertical handle) the drag catches the leaf 1 of 3 times
    assert sum(x["success"] for x in wedge) >= 1


def test_a_leaf_is_caught_only_after_the_tines_have_dragged_across_it_its_wedge_travel(cid, vs):
    """The same drag at its wedge force catches the leaf when it runs farther than the leaf's wedge_travel, and not
    when the leaf needs more travel than the drag gives (a moment's friction at the end of a press is no fold)."""
    at = dict.fromkeys(schema.TARGET_OFFSET, 0.0)
    prm = executor.SimParams(aim="human")
    drag = vs | at | {G + "Linear_X": 0.03, "Grasp_Duration": 1.0}   # 3 cm across the leaf
    short = _outcomes_of(cid, drag, "spinach", _food("spinach", pierce_force=100.0, wedge_travel=0.005), prm=prm)
    far = _outcomes_of(cid, drag, "spinach", _food("spinach", pierce_force=100.0, wedge_travel=0.2), prm=prm)
    assert sum(x["success"] for x in short) >= 1
    assert not any(x["success"] or x["pierced"] for x in far)


def test_a_round_firm_piece_is_pierced_from_above(cid, vs):
    # the grape rests on its lowest point: tines coming straight down pierce it, on every food instance
    r = _outcomes(cid, dict(vs), "grape")
    assert all(x["pierced"] == 1 and x["success"] for x in r)


def test_touching_the_food_with_the_side_of_the_fork_rarely_acquires_it(cid, vs):
    from scipy.spatial.transform import Rotation
    rot = [c for c in schema.INITIAL_ROTATION]
    r_vs = Rotation.from_euler("XYZ", [vs[c] for c in rot])
    # the same path, the fork turned 90 degrees about its face normal: the side of a tine meets the food, as in the
    # paper's action 9 (cutting)
    side = vs | dict(zip(rot, (r_vs * Rotation.from_euler("Y", np.pi / 2)).as_euler("XYZ")))
    tips = _outcomes(cid, dict(vs), "strawberry")
    edge = _outcomes(cid, side, "strawberry")
    assert all(x["success"] for x in tips)
    assert not any(x["pierced"] for x in edge) and not any(x["success"] for x in edge)


def test_robot_profile_is_idempotent_on_robot_adjusted_actions(paper_actions):
    """library.profile=robot exports the authors' adjustments already applied; threshold_profile=robot applied
    again must change nothing."""
    for row in paper_actions.to_dict("records"):
        once = executor.effective_action(row, "robot")
        twice = executor.effective_action(once, "robot")
        assert twice == once, row["action"]


def test_every_sandwich_layer_needs_tine_depth(cid, vs):
    # the same skewer, its approach ending 8 mm above the plate (through bread, cheese and lettuce, not the bottom
    # bread: the robot's frame is on the 21 mm stack's top, so 13 mm below it), or aimed as VS is, into the plate
    shallow = _outcomes(cid, vs | {"Pre_Grasp_Target_Offset_Z": -0.013, "Pre_Grasp_Target_Offset_X": 0.0,
                                   "Pre_Grasp_Target_Offset_Y": 0.0}, "sandwich", trials=4)
    # the same skewer into the plate: VS's own offset, 25 mm below the stack's top
    deep = _outcomes(cid, dict(vs), "sandwich", trials=4)
    assert not any(x["success"] for x in shallow) and all(x["pierced"] < 4 for x in shallow)
    assert sum(x["success"] for x in deep) >= 3 and all(x["pierced"] == 4 for x in deep if x["success"])


def test_a_fry_needs_tine_depth(cid, vs):
    # the same skewer, its approach ending 10 mm above the plate (1 mm of tine in the 11 mm fry: 1 mm below the
    # robot's frame on its top) or at the plate
    at = {"Pre_Grasp_Target_Offset_X": 0.0, "Pre_Grasp_Target_Offset_Y": 0.0}
    shallow = _outcomes(cid, vs | at | {"Pre_Grasp_Target_Offset_Z": -0.001}, "fries", trials=4)
    deep = _outcomes(cid, vs | at | {"Pre_Grasp_Target_Offset_Z": -0.011}, "fries", trials=4)
    assert all(x["success"] for x in deep) and sum(x["success"] for x in shallow) < len(deep)


# --- piece contact and piercing (issue 12, pierce): the fork as the robot's, and what decides that a tine breaks in ----

def _along_tines(action: dict, tilt_deg: float) -> dict:
    """The action turned by tilt_deg about the food frame's Y, starting 0.1 m up its own (turned) approach line."""
    from scipy.spatial.transform import Rotation
    rot, tr = schema.INITIAL_ROTATION, schema.INITIAL_TRANSLATION
    tilt = Rotation.from_euler("y", np.radians(tilt_deg))
    r = tilt * Rotation.from_euler("XYZ", [action[c] for c in rot])
    d = np.array([action[c] for c in tr], dtype=float)
    return action | dict(zip(rot, r.as_euler("XYZ"))) | dict(zip(tr, 0.1 * tilt.apply(d / np.linalg.norm(d))))


def test_the_fork_is_bent_like_the_robots_tv_tines_vertical_vs_handle_vertical(paper_actions):
    """The schema's orientation is the handle's; the tines are bent TINE_BEND off it toward the face, so the robot
    library's TV (tines orthogonal to the table) points its tines straight down and VS (handle orthogonal) its
    handle; with straight tines TV's tines would be 29 degrees off vertical."""
    from scipy.spatial.transform import Rotation
    acts = paper_actions.set_index("action")
    for name, down in (("TV", utensils.TINE_AXIS), ("VS", np.array([0.0, 0.0, 1.0]))):
        r = Rotation.from_euler("XYZ", [acts.loc[name, c] for c in schema.INITIAL_ROTATION])
        assert np.allclose(r.apply(down), [0, 0, -1], atol=1e-6), name
    cid = p.connect(p.DIRECT)
    try:
        ut = utensils.build(cid, "fork", [0, 0, 0.1], [0, 0, 0, 1])
        for link in ut["tines"]:   # the tine links lie along TINE_AXIS and end at the tip plane
            pos, orn = p.getLinkState(ut["body"], link, physicsClientId=cid)[4:6]
            z = np.array(p.getMatrixFromQuaternion(orn)).reshape(3, 3)[:, 2]
            assert np.allclose(z, utensils.TINE_AXIS, atol=1e-6)
            tip = np.array(pos) + z * utensils.TINE_LENGTH / 2
            assert abs(tip[1]) < 1e-9 and abs(tip[2] - 0.1) < 1e-9
    finally:
        p.disconnect(cid)


def test_a_grape_is_pierced_by_a_tilt_within_its_friction_angle_and_pushed_away_beyond(cid, paper_actions):
    """The same tines-first approach along its tines, 10 vs 30 degrees off vertical: aimed at the plate under the
    grape's centre, the push runs through the grape's plate contact, so the grape holds while the tilt's tangent is
    below its friction on the plate (0.5 x 0.5 = 0.25, 14 degrees), and slides away beyond it before a tine's share
    of the force reaches pierce_force / 4."""
    tv = paper_actions.set_index("action").loc["TV"].to_dict() | {"action": "TV"}
    small = _outcomes(cid, _along_tines(tv, 10.0), "grape", trials=4)
    large = _outcomes(cid, _along_tines(tv, 30.0), "grape", trials=4)
    assert all(x["pierced"] == 1 and x["success"] for x in small)
    assert not any(x["pierced"] for x in large)


def test_one_tine_carrying_the_load_breaks_in_on_its_own(cid, vs):
    """Each tine breaks in on its own share (its indentation's) of the axial force, never a quarter of the total:
    a round piece met by the fork turned about its face normal, so that one outer tine leads and carries the push,
    is pierced at a 2.5 N approach threshold (below pierce_force 6 N, above its 1.5 N per tine); the same push on a
    flat face, shared by four tines, is not."""
    from scipy.spatial.transform import Rotation
    rot = schema.INITIAL_ROTATION
    r = Rotation.from_euler("XYZ", [vs[c] for c in rot]) * Rotation.from_euler("Y", np.radians(20))
    lead = vs | dict(zip(rot, r.as_euler("XYZ"))) | {"Pre_Grasp_Force_Threshold": 2.5}
    ball = firm_piece(shape="sphere", size=[0.024] * 3, pierce_force=6.0, friction=1.0)
    flat = firm_piece(pierce_force=6.0)
    one = executor.run_trial(cid, lead, "ball", ball, 1, PRM)
    four = executor.run_trial(cid, vs | {"Pre_Grasp_Force_Threshold": 2.5}, "flat", flat, 1, PRM)
    assert one["pierced"] == 1
    assert four["pierced"] == 0


# --- particle foods: scooping and in-food contact (rice, mashed potatoes, noodles) -----------------------------------
# TA, the one baseline with a scooping-like motion, held in the food for a second, against the same action sweeping
# the fork 2 cm forward under the pile while turning its face up (tines from 67 to 39 degrees below horizontal): the
# two differ only in the grasp's twist.

def _scoop_pair(paper_actions):
    ta = paper_actions.set_index("action").loc["TA"].to_dict() | {"action": "TA"}
    # its approach ends at the plate floor under the pile (aim human, no offset), below its thresholds, so the
    # grasp runs (the robot file's TA aims 25 mm below the pile's mean depth and ends pressed on its threshold)
    still = ta | {"Grasp_Duration": 1.0, "Pre_Grasp_Target_Offset_X": 0.0, "Pre_Grasp_Target_Offset_Z": 0.0}
    scoop = still | {G + "Linear_X": 0.02, G + "Angular_X": -0.5}
    return still, scoop


@pytest.mark.slow   # 12 pile rollouts a food at the converged step: about 50 s each (python3 -m pytest -m slow)
@pytest.mark.parametrize("food", ["rice", "mashed_potatoes"])
def test_a_scoop_acquires_more_rice_and_potato_than_the_same_action_without_it(cid, paper_actions, food):
    still, scoop = _scoop_pair(paper_actions)
    prm = executor.SimParams(aim="human")
    s = _outcomes(cid, still, food, trials=6, prm=prm)
    c = _outcomes(cid, scoop, food, trials=6, prm=prm)
    ms, mc = (np.array([x["mass_acquired_g"] for x in r]) for r in (s, c))
    grain = foods.load_foods()[food]["mass"] * 1000.0
    # on average at least half a cluster more, and ahead on more food instances than behind (a pile is chaotic: one
    # instance may go either way)
    assert mc.mean() >= ms.mean() + grain / 2, (ms, mc)
    assert (mc > ms + 1e-9).sum() > (mc < ms - 1e-9).sum(), (ms, mc)


# --- the arm's compliance (issue 12, spinach): the drive as an admittance ---------------------------------------------

def test_a_compliant_arm_yields_so_a_push_into_the_plate_builds_force_with_its_stiffness(cid, vs):
    """VS pushed 1 cm on into the plate in a 1 s grasp (15 N grasp threshold): the rigid drive (arm_stiffness 0) is
    cut on the threshold, as the plate contact alone (10 kN/m a contact point, about 25 kN/m for the tines) answers
    the push; an arm of 1000 N/m in series with the plate (909 to 962 N/m together) ends the push near 9-10 N, under
    the threshold. The same seed gives the same rollout."""
    tiny = firm_piece(size=[0.001] * 3, mass=1e-5)   # nothing in the way: the tines meet the plate
    # the approach ends at the plate floor (the demonstrations' plate-level frame, no offset), then the grasp pushes
    push = vs | {G + "Linear_Z": -0.01, "Grasp_Duration": 1.0, "Grasp_Force_Threshold": 15.0} | dict.fromkeys(
        schema.TARGET_OFFSET, 0.0)
    at_plate = dataclasses.replace(PRM, aim="human")
    rigid = executor.run_trial(cid, push, "tiny", tiny, 1, dataclasses.replace(at_plate, arm_stiffness=0.0))
    soft_prm = dataclasses.replace(at_plate, arm_stiffness=1000.0)
    soft = executor.run_trial(cid, push, "tiny", tiny, 1, soft_prm)
    again = executor.run_trial(cid, push, "tiny", tiny, 1, soft_prm)
    assert rigid["cut_grasp"] and rigid["peak_force"] > 15.0 and rigid["grasp_done"] < 0.9
    assert not soft["cut_grasp"] and soft["grasp_done"] == 1.0   # the whole 1 s push ran
    k_series = 1.0 / (1.0 / 1000.0 + 1.0 / PRM.plate_stiffness)
    assert 0.8 * k_series * 0.01 < soft["peak_force"] < 1.3 * k_series * 0.01, soft["peak_force"]
    assert soft["peak_force"] == again["peak_force"] and soft["sim_duration"] == again["sim_duration"]


def _pressed_stiffness(orientation, plate_stiffness: float, step: float) -> float:
    """N/m the fork meets pushed straight down into the bare plate at 2 cm/s by a rigid drive, physics step `step`:
    the slope of the drive's force against the commanded travel between 5 N and 25 N (a least-squares line)."""
    from stages.common.sim import contacts, utensils, world
    c = world.connect()
    try:
        world.reset(c, step, PRM.solver_iterations)
        world.build_static(c, plate_stiffness=plate_stiffness)
        z0 = world.PLATE_TOP + 0.002
        fork = utensils.build(c, "fork", [0, 0, z0], orientation)["body"]
        contacts.apply(p, c, fork, {}, contacts.UTENSIL, links=[-1, 0, 1, 2, 3])   # it meets its own plate copy
        drive = p.createConstraint(fork, -1, -1, -1, p.JOINT_FIXED, [0, 0, 0], [0, 0, 0], [0, 0, z0], physicsClientId=c)
        p.changeConstraint(drive, jointChildPivot=[0, 0, z0], jointChildFrameOrientation=orientation, maxForce=300,
                           physicsClientId=c)
        for _ in range(int(0.05 / step)):
            p.stepSimulation(physicsClientId=c)
        tare = np.array(p.getConstraintState(drive, physicsClientId=c))
        z, f = [], []
        for i in range(1, int(0.5 / step)):   # 1 cm of commanded travel in 0.5 s
            z.append(z0 - 0.02 * i * step)
            p.changeConstraint(drive, jointChildPivot=[0, 0, z[-1]], jointChildFrameOrientation=orientation,
                               maxForce=300, physicsClientId=c)
            p.stepSimulation(physicsClientId=c)
            f.append(float(np.linalg.norm((np.array(p.getConstraintState(drive, physicsClientId=c)) - tare)[:3])))
    finally:
        p.disconnect(c)
    f, z = np.array(f), np.array(z)
    band = (f > 5.0) & (f < 25.0)
    return float(-np.polyfit(z[band], f[band], 1)[0])


@pytest.mark.parametrize("name", ["VS", "TV"])
def test_the_fork_meets_a_multiple_of_plate_stiffness_at_the_plate(paper_actions, name):
    """plate_stiffness is Bullet's per contact point: the four tine tips touch the plate at several points each, so
    the fork pressing down meets several times the setting (at most one per point: 16), the same at the physics
    step and at half of it (the 1/240 s step of earlier versions did not resolve it: 2 x); far stiffer than the
    demonstrations' fork, whose recorded tips pass a median 22.5 mm below the plate floor in the grasp at twice the
    grasp threshold, which is why the arm's compliance (sim_arm_stiffness) sits in series with it."""
    a = paper_actions.set_index("action").loc[name]
    q = frames.from_xyz_euler(np.array([float(a[c]) for c in schema.INITIAL_ROTATION])).as_quat().reshape(4)
    k = _pressed_stiffness(q.tolist(), PRM.plate_stiffness, PRM.physics_step)
    k_half = _pressed_stiffness(q.tolist(), PRM.plate_stiffness, PRM.physics_step / 2)
    assert 2 * PRM.plate_stiffness < k < 16 * PRM.plate_stiffness, k
    assert abs(k_half - k) < 0.15 * k, (k, k_half)


def test_a_fork_driven_edge_first_through_a_slice_cuts_it_and_face_first_ploughs(cid, paper_actions):
    """TV's straight-down approach with the tines tilted 30 degrees off vertical, two ways. Tilted toward the fork's
    own X (the side of the fork leading, as in the paper's cutting action 9), the tines pierce the kiwi slice and
    then slice edgewise through it as the fork goes on down; lifted straight back up they leave by the cut and the
    slice stays on the plate. Tilted toward the fork's face, the same descent pushes them face first: they plough,
    the material closes behind them, and the slice comes up. With cutting off, the edgewise descent lifts it too."""
    from scipy.spatial.transform import Rotation
    from stages.common.sim import utensils
    tv = paper_actions.set_index("action").loc["TV"].to_dict() | {"action": "TV"}
    rot = schema.INITIAL_ROTATION
    r0 = Rotation.from_euler("XYZ", [tv[c] for c in rot])
    x, t = r0.apply([1.0, 0.0, 0.0]), r0.apply(utensils.TINE_AXIS)

    def tilted(axis):
        turn = Rotation.from_rotvec(np.radians(30) * axis / np.linalg.norm(axis))
        return tv | dict(zip(rot, (turn * r0).as_euler("XYZ")))

    edge, face = tilted(np.cross(t, x)), tilted(x)
    assert abs(float(Rotation.from_euler("XYZ", [edge[c] for c in rot]).apply(utensils.TINE_AXIS) @ x)) > 0.45
    cut = _outcomes(cid, edge, "kiwi", trials=3)
    whole = _outcomes(cid, edge, "kiwi", trials=3, prm=executor.SimParams(cut_slots=False))
    plough = _outcomes(cid, face, "kiwi", trials=3)
    assert all(r["pierced"] for r in cut + whole + plough)
    assert not any(r["success"] for r in cut)
    assert all(r["success"] for r in whole) and all(r["success"] for r in plough)


def _pushed(cid, vs, direction: str, force: float, coulomb: bool) -> tuple[float, bool]:
    """A firm box skewered by VS and lifted, then pushed for 0.5 s with `force` N across the tines (along the fork's
    X) or along them toward their tips: how far it moved on the fork (mm) and whether it is still held."""
    prm = dataclasses.replace(PRM, grip_coulomb=coulomb, substeps=1)   # one physics step a control step: the push
    r = executor._Rollout(cid, vs, "firm", firm_piece(hold_per_cm=0.05), 1, prm, None, False, (64, 64))
    r.settle_and_tare()
    r.approach()
    r.twists()
    tr, b = r.tr, r.tr.food.bodies[0].id
    _, Rf, qf, pft = tr._fork_pose()
    d = Rf @ (np.array([1.0, 0.0, 0.0]) if direction == "across" else utensils.TINE_AXIS)
    start = np.array(tr._relative(b, pft, qf)[0])
    for _ in range(int(0.5 / prm.time_step)):
        at = p.getBasePositionAndOrientation(b, physicsClientId=cid)[0]
        p.applyExternalForce(b, -1, (force * d).tolist(), at, p.WORLD_FRAME, physicsClientId=cid)
        tr.step()
    _, _, qf, pft = tr._fork_pose()
    moved = float(np.linalg.norm(np.array(tr._relative(b, pft, qf)[0]) - start))
    return 1000.0 * moved, b in tr.grips


def test_a_grip_slides_along_the_tines_and_holds_across_them_to_the_materials_strength(cid, vs):
    """The grip is friction along the tines (hold 0.05 N/cm here: about 0.4 N) and the material across them
    (1 N/cm: about 8 N). Pushed across by 4 N the box stays where it is on the tines; pushed along by 1 N it slides
    off. The grip before stop 40 (sim_grip_coulomb=false) re-anchored a slipping piece wherever it had moved, and
    its limit lagged the load's direction by a step: the same push across carried the box off the fork."""
    moved, held = _pushed(cid, vs, "across", 4.0, coulomb=True)
    assert held and moved < 1.0
    moved_before, held_before = _pushed(cid, vs, "across", 4.0, coulomb=False)
    assert not held_before and moved_before > 20.0
    for coulomb in (True, False):
        moved, held = _pushed(cid, vs, "along", 1.0, coulomb=coulomb)
        assert not held and moved > 20.0
