"""The simulator's settings, declared once: the SimParams fields are the pipeline's shared values `sim_<field>` (and the
robot profile's `robot_*`, which the library's export uses too), so one `--set shared.sim_hold_time=2` reaches
rollouts, template_rollouts, online_pool and report_validation alike. No pybullet here: the stage package reads this
module to build its SHARED table, and loading that must stay cheap.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field, fields

PREFIX = "sim_"
# The robot-profile fields keep the names the library's export shares (stages/common/actions.py ROBOT_SHARED).
ROBOT_FIELDS = ("robot_min_rotation_deg", "robot_grasp_torque", "robot_torque", "robot_ext_force",
                "robot_angular_speed")
# The schema columns the robot profile sets (the grasp rotations below the minimum are zeroed too).
ROBOT_COLUMNS = ("Grasp_Torque_Threshold", "Pre_Grasp_Torque_Threshold", "Extraction_Torque_Threshold",
                 "Extraction_Force_Threshold")


def _doc(default, doc: str, choices=None):
    meta = {"doc": doc} | ({"choices": list(choices)} if choices else {})
    return field(default=default, metadata=meta)


@dataclass(frozen=True)
class SimParams:
    # The control step (the drive's command, the F/T reading, every mechanism) and the physics steps within it: the
    # contacts of light foods (a 40 mg rice cluster, a 0.6 g leaf) need a finer step than the controller
    # (benchmarks/bench_convergence.py; README "Time step").
    time_step: float = _doc(1.0 / 480.0, "s per control step (command, F/T reading, mechanisms)")
    substeps: int = _doc(2, "physics steps per control step (the physics step is time_step / substeps; the drive's "
                            "target moves a share each), times a food's substep_factor (foods.toml)")
    approach_speed: float = _doc(0.1, "m/s along the approach line (the schema has no approach speed)")
    start_distance: float = _doc(0.05, "m from the food frame's origin where the approach starts: every start with "
                                       "the robot's aim (ada_feeding's move_above_dist_m), a start given as a "
                                       "direction (norm > direction_above) with the others")
    direction_above: float = _doc(0.5, "m: an initial translation longer than this is a direction")
    ramp_time: float = _doc(0.1, "s of velocity ramp at the start and end of each phase (robot acceleration)")
    settle_time: float = _doc(0.1, "s the food rests before the utensil moves (and the F/T sensor is tared)")
    hold_time: float = _doc(3.0, "s held still before judging (paper: at least 3 s)")
    # Bullet applies it at every contact point, and a fork pressing the plate touches it at several: with a rigid
    # drive at 2 cm/s the fork meets 65-80 kN/m at 10000 (VS and TV, the same at the 1/960 s physics step and at half
    # of it; the 1/240 s step of earlier versions, which did not resolve it, gave 23-25 kN/m;
    # tests/test_sim_mechanisms.py). A compliance in series with every contact (the arm, handle and fork) is
    # arm_stiffness.
    plate_stiffness: float = _doc(10000.0, "N/m per contact point of the plate on its mat (the fork, touching at "
                                           "several points, meets 6.5-8 x this)")
    solver_iterations: int = _doc(50, "constraint solver iterations per step (fewer: faster steps, less converged "
                                      "contacts, bonds and grips; outcomes change)")
    ft_filter: float = _doc(0.02, "s, time constant of the F/T low-pass (sensor driver); also the quasi-static force "
                                  "that pierces (a one-step contact impulse neither cuts nor pierces)")
    drive_force: float = _doc(300.0, "N the driving constraint may apply (the arm's strength)")
    # The arm as an admittance: the drive's target is the commanded tip position moved along the F/T reading's force
    # by force / arm_stiffness (the arm, its fingers on the printed handle and the handle yield like one spring in
    # series with every contact). 2000 N/m is fitted to the demonstrations' recorded forces, no outcome used
    # (stages/common/sim/force_fit.py: replaying 27 demonstrations on their own foods, the simulated grasp peaks
    # match the recorded ones best at 2000 on the fit half of the foods; README "Calibration on recorded forces").
    # 0 = the rigid drive (the fork at the commanded pose whatever the force).
    arm_stiffness: float = _doc(2000.0, "N/m, translational stiffness of arm + gripper + handle at the fork tip "
                                        "(admittance), fitted to the demonstrations' recorded forces; 0 = rigid drive")
    arm_time: float = _doc(0.05, "s, time constant with which the arm's yield follows the force (its damping; keeps "
                                 "the admittance stable against contacts much stiffer than the arm)")
    collision_force: float = _doc(60.0, "N of utensil/plate contact counted as a collision (SCONE's CO)")
    clearance: float = _doc(0.015, "m above the plate floor for food to count as off the plate")
    min_mass: float = _doc(0.0002, "kg, the paper's 200 mg for multi-piece and continuous foods")
    threshold_profile: str = _doc("robot", "robot: the authors' robot adjustments (the robot_* values); "
                                           "as_is: the action's own thresholds", ("robot", "as_is"))
    # Where the robot aims (perception.py): ada_feeding's food frame is the mask's bounding-box centre at the mask's
    # mean depth, and the action's own pre_offset, as the library exported it, is relative to it (the library's
    # robot profile gives the medoids the authors' (0, 0, -0.03); the baselines keep the robot file's). "plate" is
    # the earlier aim: the plate floor under the annotated piece centre, every offset ignored.
    aim: str = _doc("robot", "robot: the robot stack's food frame (top-down depth mask: bounding-box centre at its "
                             "mean depth) plus the action's pre_offset; human: the demonstrations' frame (the "
                             "footprint's centre on the plate, the paper's Sec. 3) plus the action's offset (a "
                             "demonstration replayed); plate: the plate floor under the piece's centre, no offset",
                    ("robot", "human", "plate"))
    pos_range: float = _doc(0.01, "m, piece position on the plate (uniform +-)")
    yaw_range: float = _doc(math.radians(10), "rad, piece yaw about the fiducial-aligned orientation (uniform +-)")
    size_range: float = _doc(0.05, "relative piece size (uniform +-), mass scales with volume")
    friction_range: float = _doc(0.2, "relative friction (uniform +-)")
    frame_pos_noise: float = _doc(0.003, "m, error of the manually annotated food centre (uniform +-)")
    frame_yaw_noise: float = _doc(math.radians(10), "rad, error of the annotated major axis (uniform +-)")
    particle_settle_time: float = _doc(0.6, "s a particle pile settles before the trials")
    release_margin: float = _doc(0.002, "m: a grip lets go when no tine point is within this of the piece")
    tip_zone: float = _doc(0.003, "m behind a tine's tip in which a contact can pierce")
    pierce_cone: float = _doc(math.radians(60), "rad, largest angle between contact normal and tine axis that pierces "
                                                "(pierce_rule cone)")
    # How a tine-tip contact loads the food toward puncture. cone: the contact's force along the tine axis, counted
    # only where its normal is within pierce_cone of the axis. pressure: the contact's normal force over the area of
    # the tine's tip zone seen along that normal (end face 2 x 1.2 mm head-on, the side faces over tip_zone edge-on),
    # against the food's puncture pressure (pierce_force / 4 over the end face): no cone.
    pierce_rule: str = _doc("cone", "cone: axial tip force within pierce_cone of the tine axis; pressure: normal "
                                    "force over the tip zone's projected area (puncture pressure x tip area)",
                            ("cone", "pressure"))
    # A grip is friction along the tines and the material across them. Along: the material's hold (hold_per_cm)
    # plus the tine-food friction of the load pressing the material across the tines (Coulomb). A slip moves the
    # piece along the tines only; across them it moves once the load across tears the material (lateral_per_cm).
    # Before stop 40 the hold along did not grow with the load across, and a slip re-anchored the piece wherever it
    # had moved, so a fork moving at an angle to its tines passed sideways through a piece at the friction's load
    # (executor._Trial._update_grip).
    grip_coulomb: bool = _doc(True, "a grip's hold along the tines grows with the load across them (tine-food "
                                    "friction) and a slip moves the piece along the tines only, until the load "
                                    "across tears it (false: a fixed hold, and a slip lets the piece move every way)")
    # A tine moving edgewise through a pierced piece (along the fork's X) cuts it: the material it passed through
    # holds nothing against a load that takes the tines back along their path; face first it ploughs, and the
    # material closes behind it (executor._Trial._in_slot).
    cut_slots: bool = _doc(True, "tines that moved edgewise through a piece by a tine's width leave a cut behind "
                                 "them: a load back along their path frees them (false: the piece stays whole)")
    wedge_speed: float = _doc(0.005, "m/s: a tine slides across a leaf (and its friction can wedge it) when the "
                                     "tangential speed at their contact is at least this")
    trace_time: float = _doc(0.3, "s of F/T reading kept after the fork's first contact with the food")
    # Early end of the hold: once the scene is at rest (every food body slower than rest_speed, no grip or bond near
    # its limit) at rest_checks checks rest_check s apart, after at least min_hold s, the outcome is decided.
    rest_stop: bool = _doc(True, "end the hold early once the scene is at rest")
    rest_speed: float = _doc(0.002, "m/s below which a food body is at rest")
    rest_spin: float = _doc(1.0, "rad/s below which a food body is at rest")
    rest_check: float = _doc(0.05, "s between rest checks")
    rest_checks: int = _doc(4, "consecutive rest checks that end the hold")
    min_hold: float = _doc(0.5, "s of hold before it may end early")
    # A grip or bond near its limit (0.8-0.97 of it; it slips or breaks at 0.97) under a still utensil, with every
    # food body still, carries a load that no longer changes: it gives way only if the load rises. A grip whose
    # limit is 0 holds nothing. On the full grid: the same 1960 outcomes, 1 acquired mass of 1960 changed, 3% less
    # simulated time and 6% less worker CPU (benchmarks/bench_rollouts.py --before sim_rest_steady_loads=false;
    # tests/test_sim_speed.py).
    rest_steady_loads: bool = _doc(True, "a near-limit grip or bond whose load does not rise, and a grip holding "
                                         "nothing, count as at rest (false: neither ever does)")
    rest_load_rise: float = _doc(0.01, "fraction of its limit a near-limit load may rise between two rest checks "
                                       "and still count as steady")
    # Particle foods: grains down in the pile (below the judge's clearance) and bonds between two of them are left out
    # of the rest check (their jiggling cannot change the acquired mass under a still utensil).
    rest_skip_pile: bool = _doc(True, "leave grains down in a particle pile out of the rest check")
    # ... and they sleep through the hold (left out of the solver): 10-20% less CPU on rice and potato, the same
    # outcomes on the full grid (a grain falling back in the hold lands on a pile that no longer gives way).
    sleep_pile: bool = _doc(True, "freeze the grains down in a particle pile for the hold (false: simulate them)")
    # Skip the approach's free-space part (utensil farther than skip_clearance from food and plate).
    approach_skip: bool = _doc(True, "skip the free-space part of the approach (false: simulate every step)")
    skip_clearance: float = _doc(0.01, "m from food and plate below which the approach is simulated")
    skip_every: int = _doc(6, "steps between clearance checks while skipping")
    skip_still: float = _doc(1e-4, "m/s below which the food counts as still for skipping")
    # A settled pile's grains keep turning slowly: with the pairs' critical damping (contacts.py) at the 1/960 s
    # physics step, up to 0.017 rad/s (rice) and 0.014 (mashed potato) 0.1 s into a trial; the surface of a 4 mm grain
    # then moves under 4e-5 m/s, below skip_still. 0.01 (the bound at 1/240 s) kept their whole approach simulated.
    skip_spin: float = _doc(0.03, "rad/s below which a food body counts as still for skipping")
    # The authors' robot adjustments (threshold_profile "robot"); shared with the library's robot export.
    robot_min_rotation_deg: float = _doc(3.0, "in-food rotations |w_i| * grasp_duration <= this are zeroed")
    robot_grasp_torque: float = _doc(1.0, "grasp torque threshold of every medoid (N*m)")
    robot_torque: float = _doc(4.0, "approach and extraction torque thresholds of every medoid (N*m)")
    robot_ext_force: float = _doc(50.0, "extraction force threshold of every medoid (N)")
    # The authors' first robot library (ada_feeding_action_select/config/full_acquisition_library.yaml.orig, the
    # paper's medoids unchanged) keeps the demonstrated twists; their later, modified library (the same file without
    # .orig, "modified by modify_ac_library.py") runs every medoid's grasp and extraction at 0.3 rad/s, durations
    # scaled to keep the motion: the paper's 0.17-0.79 s extractions at 0.6-2.5 rad/s then take 0.6-3 s.
    robot_angular_speed: float = _doc(0.0, "rad/s at which every medoid twist that rotates is run, its velocities "
                                           "and duration scaled to the same motion (0 = as demonstrated, the first "
                                           "robot library; 0.3 = the authors' modified one)")

    @property
    def physics_step(self) -> float:
        return self.time_step / max(1, int(self.substeps))

    def substeps_for(self, model: dict) -> int:
        """The physics steps per control step for one food: `substeps` times the food's `substep_factor`
        (foods.toml; 1 if absent), at least 1. A food whose contacts converge at a coarser step than the lightest
        foods' declares a factor below 1, chosen by the convergence benchmark; varying `substeps` (halving the
        step) still halves every food's step."""
        return max(1, int(round(max(1, int(self.substeps)) * float(model.get("substep_factor", 1.0)))))

    def physics_step_for(self, model: dict) -> float:
        return self.time_step / self.substeps_for(model)

    def robot_profile(self) -> dict:
        """The schema thresholds the robot profile sets."""
        return {"Grasp_Torque_Threshold": self.robot_grasp_torque, "Pre_Grasp_Torque_Threshold": self.robot_torque,
                "Extraction_Torque_Threshold": self.robot_torque, "Extraction_Force_Threshold": self.robot_ext_force}


def shared_name(f: str) -> str:
    return f if f in ROBOT_FIELDS else PREFIX + f


# The simulator's shared values, as a stage lists them in STAGE["shared"].
SIM_SHARED = [shared_name(f.name) for f in fields(SimParams)] + [PREFIX + "seed", PREFIX + "trials"]


def shared_declarations() -> dict:
    """SHARED entries (stages/__init__.py): one per SimParams field (the robot_* ones are the library export's too),
    plus the food instances' seed."""
    out = {}
    for f in fields(SimParams):
        out[shared_name(f.name)] = {"default": f.default, **f.metadata}
    out[PREFIX + "seed"] = {"default": 0, "doc": "seed of the food instances: trial k of a food is seeded by "
                                                 "(seed, food, k), the same for every action"}
    out[PREFIX + "trials"] = {"default": 3, "ranges": [1, None],
                              "doc": "simulated trials per (food, action): trial k is one seeded food instance, the "
                                     "same for every action, template and the online pool (the paper: 10)"}
    return out


def params_from(params: dict) -> SimParams:
    """SimParams from a stage's params (shared names `sim_<field>` and `robot_*`; unknown names ignored)."""
    return SimParams(**{f.name: params[shared_name(f.name)] for f in fields(SimParams) if shared_name(f.name) in params})
