"""Execute one schema action on one food in PyBullet and judge it by the paper's criteria.

Semantics are stages.common.schema's: the utensil starts at the initial transform in the food frame, moves in a
straight line at constant orientation toward the target (the food frame's origin plus the action's pre_offset; the
food frame is the robot stack's, perceived from a top-down depth image: perception.py), then the grasp twist and
the extraction twist are applied from the pose where the previous phase ended (schema.apply_twist: linear in the
approach frame, angular XYZ-Euler rates in the utensil frame), then the utensil holds still and the food is judged.

The utensil is driven like a robot drives a tool: a fixed constraint to the world whose target is moved every
step; the force and torque the constraint applies (tared at the start, torque about the tip) is the F/T reading
the thresholds compare against, and a phase ends the step a threshold is exceeded.

Mechanisms (never per-action outcomes):
- piercing: when any one tine's share of the axial force on a piece, at its tip and head-on (a tine's side
  pressing on the food cuts it, never pierces it), exceeds pierce_force / 4, the tines break in (a tine's share
  follows its tip's indentation: equal on a flat face, one tine's on a grape its neighbours only graze):
  tine/piece collisions are switched off and a grip constraint joins piece and utensil;
- slow slip: a gel's grip also resists slipping in proportion to the slip speed (slip_damping), so a heavy
  slippery piece slides off over seconds, and a rotation that takes the load across the tines in time keeps it;
- holding: the grip's strength is hold_per_cm (along the tines) and lateral_per_cm (across) times the tine length
  inside the piece, and along the tines also the tine-food friction of the load pressing across them (Coulomb);
  it gives way when either component of the load (along / across the tines) exceeds its limit; a grip saturated
  along the tines slips along them (its anchor moves along the tines to where the piece is), one torn across them
  slips every way, and when no tine is inside any more the piece is released;
- fragility: the halves of a two-part piece are joined with strength part_strength; saturating it breaks the piece;
- thin sheets: the tines catch a sheet only when they drag across it with lateral force >= wedge_force.
"""
from __future__ import annotations

import math
import zlib

import numpy as np
from stages.common.sim._pb import p

from stages.common import frames, schema
from stages.common.sim import foods as foods_mod
from stages.common.sim import contacts, perception, utensils, world
# SimParams and the robot profile are declared once, in settings (the pipeline's shared values sim_* and robot_*).
from stages.common.sim.settings import SimParams, params_from  # noqa: F401  (re-exported: executor.SimParams)

THRESHOLDS = {  # phase -> (force column, torque column)
    "approach": ("Pre_Grasp_Force_Threshold", "Pre_Grasp_Torque_Threshold"),
    "grasp": ("Grasp_Force_Threshold", "Grasp_Torque_Threshold"),
    "extraction": ("Extraction_Force_Threshold", "Extraction_Torque_Threshold"),
}


def stable_seed(*parts) -> np.random.SeedSequence:
    return np.random.SeedSequence([zlib.crc32(str(x).encode()) for x in parts])


def effective_action(action: dict, profile: str, robot: SimParams | None = None) -> dict:
    """The action as executed: the threshold profile applied (the robot_* values of `robot`, default SimParams()),
    and its start placed as the robot places it. With the robot's aim, every start is the action's initial
    translation rescaled to start_distance from the food frame's origin, as ada_feeding does
    (ada_feeding/ada_feeding/behaviors/acquisition/compute_action_constraints.py, ComputeActionConstraints.update:
    "Re-scale pre-transform to move_above_dist_m", 0.05 m in the acquisition tree); the approach then runs from
    there to the target offset. With the human's or the plate aim only a start given as a direction (the
    baselines' pre_pos [0, 0, 1] of the robot file, norm > direction_above m) is rescaled, and a demonstration
    starts where it was recorded."""
    robot = robot or SimParams()
    a = dict(action)
    init = np.array([float(a[c]) for c in schema.INITIAL_TRANSLATION])
    norm = float(np.linalg.norm(init))
    if norm > 0 and (robot.aim == "robot" or norm > robot.direction_above) \
            and not math.isclose(norm, robot.start_distance, rel_tol=1e-12):   # idempotent: once placed, kept
        a.update(zip(schema.INITIAL_TRANSLATION, init / norm * robot.start_distance))
    if profile == "robot":
        a.update(robot.robot_profile())
        min_rotation = math.radians(robot.robot_min_rotation_deg)
        for c in schema.GRASP_ANGULAR:   # in-food (grasp) rotations of 3 degrees or less set to 0
            if abs(float(a[c]) * float(a["Grasp_Duration"])) <= min_rotation:
                a[c] = 0.0
        for lin, ang, dur in schema.TWISTS:   # run at the robot's angular speed, the same motion (idempotent)
            L, W, D = schema.retimed([a[c] for c in lin], [a[c] for c in ang], a[dur], robot.robot_angular_speed)
            a.update(zip(lin, L[0].tolist()))
            a.update(zip(ang, W[0].tolist()))
            a[dur] = float(D[0])
    elif profile != "as_is":
        raise ValueError(f"unknown threshold_profile {profile!r}")
    return a


def _limit(a: dict, col: str) -> float:
    v = a.get(col, np.nan)
    v = np.nan if v is None else float(v)
    return v if np.isfinite(v) and v > 0 else np.inf   # NaN or non-positive = no threshold


def _ramp_fractions(duration: float, dt: float, ramp: float) -> np.ndarray:
    """Progress (0..1] at each step of a phase with linear velocity ramps: lasts duration + ramp."""
    n = max(1, int(math.ceil((duration + ramp) / dt)))
    t = (np.arange(n) + 1) * dt
    v = np.clip(np.minimum(t / ramp, (duration + ramp - t) / ramp), 0.0, 1.0) if ramp > 0 else np.ones(n)
    s = np.cumsum(v)
    return s / s[-1]


def sample_perturbation(rng: np.random.Generator, prm: SimParams, particles: bool) -> dict:
    u = lambda r: float(rng.uniform(-r, r))  # noqa: E731
    return {"piece_dx": u(prm.pos_range), "piece_dy": u(prm.pos_range),
            "piece_yaw": float(rng.uniform(-np.pi, np.pi)) if particles else u(prm.yaw_range),
            "size_scale": 1.0 if particles else 1.0 + u(prm.size_range),
            "friction_scale": 1.0 + u(prm.friction_range),
            "frame_dx": u(prm.frame_pos_noise), "frame_dy": u(prm.frame_pos_noise),
            "frame_dyaw": u(prm.frame_yaw_noise)}


class _Trial:
    def __init__(self, cid, food, ut, prm, static, substeps: int):
        self.cid, self.food, self.ut, self.prm = cid, food, ut, prm
        self.substeps = substeps   # physics steps per control step for this food (SimParams.substeps_for: >= 1)
        self.fork = ut["body"]
        self.static = set(static.values())
        self.by_id = {b.id: b for b in food.bodies}
        self.grips: dict[int, dict] = {}     # body id -> grip state
        self.pending: set[int] = set()       # released bodies whose tine collisions are still off
        self.caught: set[int] = set()
        self.pierced: set[int] = set()
        self.broken = False
        self.peak_force = 0.0
        self.peak_torque = 0.0
        self.peak_plate = 0.0
        self.peak_axial = 0.0                # largest filtered axial tip force of one tine (what pierces), N
        self.peak_lateral = 0.0              # largest filtered lateral tine force on a piece (what wedges), N
        self.tare = np.zeros(6)
        self.w = np.zeros(6)                 # filtered F/T reading
        self.alpha = prm.time_step / (prm.ft_filter + prm.time_step) if prm.ft_filter > 0 else 1.0
        self.axial: dict[int, dict] = {}     # filtered axial tip force of each tine (link -> N), per body
        self.lateral: dict[int, float] = {}
        self.drag_speed: dict[int, float] = {}   # sheet -> tine's sliding speed across it this step (m/s)
        self.dragged: dict[int, float] = {}      # sheet -> m the tines have dragged across it at its wedge force
        self.drive = None
        self.last_target = None              # the drive's target at the end of the last control step (substeps)
        self.arm_yield = np.zeros(3)         # the arm's deflection at the tip (m, world), arm_stiffness > 0
        self.t = 0.0
        self.max_lifted = 0.0
        self.criterion_met_once = False
        self.t_hold = 0.0
        self.t_contact = None                # sim time of the fork's first contact with the food
        self.trace: list[list[float]] = []   # (t since contact, fx, fy, fz, tx, ty, tz) in the fork frame
        self.R_fork = np.eye(3)
        self._cos_cone = math.cos(prm.pierce_cone)
        # pierce_rule "pressure": the areas of the tip zone's faces normal to the tine's axis (the end face), its
        # width and its thickness direction (m^2)
        w, t = 2 * utensils.TINE_HALF[0], 2 * utensils.TINE_HALF[1]
        self._tip_faces = (None if prm.pierce_rule == "cone" or ut["kind"] != "fork" else
                           np.array([w * t, t * prm.tip_zone, w * prm.tip_zone]))
        self.load_ratio: dict[tuple, float] = {}   # grip or bond -> load / limit at the last rest check

    # --- driving and sensing -------------------------------------------------------------------------
    def command(self, T, q=None):
        q = np.atleast_2d(frames.rotation_of(T).as_quat())[0] if q is None else q
        self.cmd = (T[:3, 3], list(q))
        self._drive()

    def _target(self):
        pos, q = self.cmd
        return (pos + self.arm_yield if self.prm.arm_stiffness > 0 else np.asarray(pos, dtype=float)), q

    def _drive(self):
        """The drive's target: the commanded pose, its tip moved by the arm's yield (arm_stiffness > 0). With
        substeps the target is reached in shares within the next control step (physics)."""
        pos, q = self._target()
        if self.substeps > 1 and self.last_target is not None:
            return
        p.changeConstraint(self.drive, jointChildPivot=pos.tolist(), jointChildFrameOrientation=q,
                           maxForce=self.prm.drive_force, physicsClientId=self.cid)

    def _yield(self):
        """The arm as a spring in series with every contact: its tip gives way along the contact force (the tared
        reading is the force the drive applies, the contact's is its opposite) by force / arm_stiffness, following
        it with the arm's time constant (its damping: without it the loop rings against a plate much stiffer
        than the arm)."""
        k = self.prm.arm_stiffness
        if k > 0:
            b = self.prm.time_step / (self.prm.arm_time + self.prm.time_step)
            self.arm_yield += b * (-self.w[:3] / k - self.arm_yield)
            self._drive()

    def physics(self) -> np.ndarray:
        """One control step of physics: `substeps` steps, the drive's target moved a share each from where it was
        (a robot's controller interpolates too); returns the drive's mean wrench over them (the sensor averages)."""
        cid, n = self.cid, self.substeps
        if n == 1:
            p.stepSimulation(physicsClientId=cid)
            return np.array(p.getConstraintState(self.drive, physicsClientId=cid))
        pos, q = self._target()
        last = self.last_target if self.last_target is not None else pos
        acc = np.zeros(6)
        for i in range(1, n + 1):
            p.changeConstraint(self.drive, jointChildPivot=(last + (pos - last) * (i / n)).tolist(),
                               jointChildFrameOrientation=q, maxForce=self.prm.drive_force, physicsClientId=cid)
            p.stepSimulation(physicsClientId=cid)
            acc += p.getConstraintState(self.drive, physicsClientId=cid)
        self.last_target = pos
        return acc / n

    def step(self):
        cid = self.cid
        w = self.physics() - self.tare
        self.t += self.prm.time_step
        self.w += self.alpha * (w - self.w)
        wf, wt = self.w[:3], self.w[3:]
        f, tq = math.sqrt(wf.dot(wf)), math.sqrt(wt.dot(wt))   # = np.linalg.norm, without its overhead
        self.peak_force, self.peak_torque = max(self.peak_force, f), max(self.peak_torque, tq)
        self._yield()
        self._mechanisms()
        if self.t_contact is not None and self.t - self.t_contact <= self.prm.trace_time + 1e-9:
            # the reading as the fork-mounted sensor gives it: the tared wrench in the fork (tip) frame
            R = self.R_fork
            self.trace.append([self.t - self.t_contact, *(self.w[:3] @ R), *(self.w[3:] @ R)])
        return f, tq

    def _fork_pose(self):
        pos, orn = p.getBasePositionAndOrientation(self.fork, physicsClientId=self.cid)
        return np.array(pos), np.array(p.getMatrixFromQuaternion(orn)).reshape(3, 3), orn, pos

    def _mechanisms(self):
        cid, fork = self.cid, self.fork
        pf, Rf, qf, pf_t = self._fork_pose()
        self.R_fork = Rf
        axis = Rf @ self.ut["tine_axis"]   # the tines' direction (bent off the handle axis Z)
        per_body = self._tine_contacts(pf, axis)
        for b in set(per_body) | set(self.lateral):
            filt = self._filter_tines(b, per_body.get(b, []))
            if b in self.grips:
                continue
            self.peak_axial = max(self.peak_axial, max(filt.values(), default=0.0))
            self.peak_lateral = max(self.peak_lateral, self.lateral[b])
            body = self.by_id[b]
            if body.sheet:
                # a leaf folds onto the tines once they have dragged across it, at its wedge force, far enough to
                # gather the fold (wedge_travel): a moment's friction of a press that ends on the plate does not
                if self.lateral[b] >= body.wedge_force:
                    self.dragged[b] = self.dragged.get(b, 0.0) + self.drag_speed.get(b, 0.0) * self.prm.time_step
                    if self.dragged[b] >= body.wedge_travel:
                        self.caught.add(b)
                        self._attach(b, pf_t, qf)
            elif max(filt.values(), default=0.0) >= body.pierce_force / 4.0:
                self._attach(b, pf_t, qf)
        if self.grips:   # the tine sample points in the world, once per step for every grip
            tine_world = pf + self.ut["tine_samples"] @ Rf.T
            for b in list(self.grips):
                self._update_grip(b, pf, tine_world, pf_t, qf, axis)
        for b in list(self.pending):
            if not p.getClosestPoints(fork, b, 0.0, physicsClientId=cid):
                for link in self.ut["tines"]:
                    p.setCollisionFilterPair(fork, b, link, -1, 1, physicsClientId=cid)
                self.pending.discard(b)
        self._check_bonds()

    def _tine_contacts(self, pf, axis) -> dict[int, list]:
        """The fork's contacts this step: plate force (peak_plate), first food contact (t_contact), and per food body
        not gripped, each tine contact's (link, axial force, lateral force, depth)."""
        per_body: dict[int, list] = {}
        plate_force = 0.0
        x = self.R_fork[:, 0]   # pierce_rule "pressure": the tine's axis, width and thickness directions (world)
        tip_frame = np.array([axis, x, np.cross(axis, x)]) if self._tip_faces is not None else None
        self.drag_speed.clear()
        for c in p.getContactPoints(bodyA=self.fork, physicsClientId=self.cid):
            b, link, n, fn = c[2], c[3], np.array(c[7]), c[9]
            if self.t_contact is None and b in self.by_id:
                self.t_contact = self.t
            if b in self.static:
                plate_force += fn
            elif b in self.by_id and link >= 0 and b not in self.grips:
                lat = c[10] * np.array(c[11]) + c[12] * np.array(c[13])
                # force against the tine's axial motion: normal and friction (a sharp tip catches), counted only
                # where a tip meets the food head-on: a contact behind the tip zone, or (pierce_rule "cone") one
                # whose normal is more than pierce_cone off the tine axis, is the side of a tine pressing on the
                # food, which cuts, not pierces
                tip = float((np.array(c[5]) - pf) @ axis) >= -self.prm.tip_zone
                if not tip:
                    ax = 0.0
                elif self._tip_faces is not None:
                    # the normal force over the tip zone's area seen along the normal, as the force it would
                    # take on the end face alone at the same pressure (puncture pressure x tip area)
                    ax = fn * self._tip_faces[0] / float(np.abs(tip_frame @ n) @ self._tip_faces)
                else:
                    ax = abs(float((fn * n + lat) @ axis)) if abs(float(n @ axis)) >= self._cos_cone else 0.0
                fric = float(np.linalg.norm(lat - (lat @ n) * n))
                if self.by_id[b].sheet:
                    v = self._slip_speed(b, np.array(c[5]), pf, n)
                    if v < self.prm.wedge_speed:
                        fric = 0.0   # a leaf is wedged by tines dragged across it, not by friction of a press
                    self.drag_speed[b] = max(self.drag_speed.get(b, 0.0), v if fric > 0 else 0.0)
                per_body.setdefault(b, []).append((link, ax, fric, max(0.0, -float(c[8])) if ax > 0 else 0.0))
        self.peak_plate = max(self.peak_plate, plate_force)
        return per_body

    def _slip_speed(self, b, point, pf, n) -> float:
        """The tine's tangential speed across the body at a contact point (m/s): the lateral force that wedges a leaf
        is the friction of tines dragged across it (at wedge_speed or faster); pressing it into the plate makes
        friction too (the solver's static friction), which must not catch it."""
        (vf, wf), (vb, wb) = (p.getBaseVelocity(x, physicsClientId=self.cid) for x in (self.fork, b))
        pb = np.array(p.getBasePositionAndOrientation(b, physicsClientId=self.cid)[0])
        v = (np.array(vf) + np.cross(wf, point - pf)) - (np.array(vb) + np.cross(wb, point - pb))
        vt = v - (v @ n) * n
        return math.sqrt(float(vt @ vt))

    def _filter_tines(self, b, cs) -> dict:
        """Each tine breaks in on its own share of the axial force, against pierce_force / 4. The share follows
        each tip's indentation (soft food pushes back in proportion to it): equal on a flat face, where the
        solver's split of a rigid multi-point contact among the tines is arbitrary, and carried by one tine on
        a curved piece whose neighbours only graze the skin. Returns the body's filtered tine forces (link -> N);
        with no contact the readings decay (the same low-pass with zero input)."""
        a = self.alpha
        filt = self.axial.setdefault(b, {})
        if cs:
            total = sum(c[1] for c in cs)
            depth = dict.fromkeys(self.ut["tines"], 0.0)
            for link, ax_c, _, d in cs:
                if ax_c > 0:
                    depth[link] = max(depth.get(link, 0.0), d, 1e-12)
            dsum = sum(depth.values())
            for link, d in depth.items():
                f0 = filt.get(link, 0.0)
                filt[link] = f0 + a * ((total * d / dsum if dsum > 0 else 0.0) - f0)
        elif any(filt.values()):
            for link, f0 in filt.items():
                filt[link] = f0 + a * (0.0 - f0)
        la = self.lateral.get(b, 0.0)
        self.lateral[b] = la + a * (sum(c[2] for c in cs) - la)
        return filt

    def _check_bonds(self):
        """Cohesion bonds (a fragile piece's halves, a pile's grains) break when their load reaches 0.97 x their
        strength; the loads are read in one pass, then the broken ones removed."""
        cid, coh = self.cid, self.food.cohesion
        live = [k for k, (c, _, _) in enumerate(coh) if c is not None]
        if not live:
            return
        load = np.abs(np.array([p.getConstraintState(coh[k][0], physicsClientId=cid)[:3] for k in live])).max(axis=1)
        for j in np.flatnonzero(load >= 0.97 * np.array([coh[k][2] for k in live])):
            k = live[j]
            p.removeConstraint(coh[k][0], physicsClientId=cid)
            coh[k] = (None, 0, coh[k][2])
            self.broken |= self.food.form == "piece"   # grains parting is not damage to an item

    def _relative(self, b, pf_t, qf):
        pb, qb = p.getBasePositionAndOrientation(b, physicsClientId=self.cid)
        inv = p.invertTransform(pf_t, qf)
        return p.multiplyTransforms(inv[0], inv[1], pb, qb)

    def _attach(self, b, pf_t, qf):
        cid = self.cid
        for link in self.ut["tines"]:
            p.setCollisionFilterPair(self.fork, b, link, -1, 0, physicsClientId=cid)
        self.pending.discard(b)
        rel_p, rel_q = self._relative(b, pf_t, qf)
        c = p.createConstraint(b, -1, self.fork, -1, p.JOINT_FIXED, [0, 0, 0], [0, 0, 0], rel_p,
                               childFrameOrientation=rel_q, physicsClientId=cid)
        p.changeConstraint(c, maxForce=0.0, physicsClientId=cid)
        self.grips[b] = {"c": c, "cap": 0.0, "zero": 0, "had": False, "lost": False,
                         "anchor": np.array(rel_p), "slot": np.zeros(3), "torn": False}
        self.pierced.add(b)

    def _update_grip(self, b, pf, tine_world, pf_t, qf, axis):
        cid, g, body = self.cid, self.grips[b], self.by_id[b]
        pb, qb = p.getBasePositionAndOrientation(b, physicsClientId=cid)
        Rb = np.array(p.getMatrixFromQuaternion(qb)).reshape(3, 3)
        pts = (tine_world - np.array(pb)) @ Rb
        caught = b in self.caught
        n = self.ut["n_samples"]   # rows after n are the tine tips, used for release only
        cm = 100.0 * self.ut["sample_length"] * int(foods_mod.inside(pts[:n], body, caught=caught).sum())
        if cm <= 0.0 and not foods_mod.inside(pts, body, caught, self.prm.release_margin).any():
            g["zero"] += 1
            # released once no tine is in or at the piece (grace period right after breaking in)
            if g["had"] or g["zero"] > int(0.1 / self.prm.time_step):
                p.removeConstraint(g["c"], physicsClientId=cid)
                del self.grips[b]
                self.caught.discard(b)
                self.pending.add(b)
                return
        elif cm > 0.0:
            g["zero"], g["had"] = 0, True
        f = np.array(p.getConstraintState(g["c"], physicsClientId=cid)[:3])
        # a grip that held nothing (no tine sample inside its piece: limit 0) let the piece move; it takes hold again
        # where the piece now is, as after a slip, not where it was (which pulled the piece back up the tine)
        regained = g["lost"] and cm > 0.0
        g["lost"] &= not regained
        if regained or (g["cap"] > 0 and max(abs(f[0]), abs(f[1]), abs(f[2])) >= 0.97 * g["cap"]):
            rel_p, rel_q = self._relative(b, pf_t, qf)   # slip: re-anchor where the piece now is
            rel_p = np.array(rel_p)
            if not regained and self.prm.grip_coulomb and not g["torn"]:
                # friction along the tines gave way, not the material across them: the piece slides along the
                # tines only (it moves across them once the load across tears it, lateral_per_cm)
                a = self.ut["tine_axis"]
                rel_p = g["anchor"] + float((rel_p - g["anchor"]) @ a) * a
            p.changeConstraint(g["c"], jointChildPivot=rel_p.tolist(), jointChildFrameOrientation=rel_q,
                               physicsClientId=cid)
            g["slipped"] = not regained   # a slipping grip is not at rest (at_rest), however slow the slide
            if self.prm.cut_slots and not caught:
                # the path of the tines through the piece since they broke in (the piece's displacement relative
                # to the fork, fork frame): where it runs edgewise, they cut the piece behind them (_in_slot)
                g["slot"] += rel_p - g["anchor"]
            g["anchor"] = rel_p
        fn = math.sqrt(f.dot(f))
        axial, lateral = body.hold_per_cm * cm, body.lateral_per_cm * cm
        if self._in_slot(g, f, fn):
            axial = lateral = 0.0
        cap, g["torn"] = axial, False
        if fn > 1e-9 and axial > 0:
            # the grip gives way when the load's component along the tines beats the friction (axial) or the
            # component across them tears the material (lateral): the larger load the weaker limit allows
            c = abs(float(f @ axis)) / fn
            s = math.sqrt(max(0.0, 1.0 - c * c))
            along = axial / max(c, 1e-9)
            if self.prm.grip_coulomb:
                # Coulomb: the load across presses the material onto the tines, so the friction along them is
                # axial + mu * load * s; a load at or within the friction angle of across them never slides
                # along (the limit is that of the load's direction, not of last step's magnitude)
                mu = self._tine_mu()
                along = axial / (c - mu * s) if c > mu * s else math.inf
            across = lateral / max(s, 1e-9)
            cap, g["torn"] = min(along, across), across < along
        if body.slip_damping > 0 and cm > 0:
            # a gel (jello) slides along the tines against viscous drag: the grip's limit grows with slip speed
            vb = np.array(p.getBaseVelocity(b, physicsClientId=cid)[0])
            vf, wf = (np.array(v) for v in p.getBaseVelocity(self.fork, physicsClientId=cid))
            v_rel = float(np.linalg.norm(vb - vf - np.cross(wf, np.array(pb) - pf)))
            cap += body.slip_damping * cm * v_rel
        g["lost"] |= cap <= 0 < g["cap"]   # it held, and now holds nothing
        g["cap"] = cap
        p.changeConstraint(g["c"], maxForce=cap, physicsClientId=cid)

    def _in_slot(self, g, f, fn: float) -> bool:
        """A tine moving edgewise through a piece (along the fork's X, the way the side of a fork cuts) slices it: a
        load that takes the tines back along their path meets no material, only the cut's walls, so the grip gives
        way when the load points back along the path within the friction angle of tine on food (tan = 1 / mu). A
        tine pushed face first (across its thickness, as a bent tine driven straight down is) ploughs, and the
        material closes behind it. The cut is open once the path's edgewise part reaches a tine's width (it has
        left the hole it pierced), and closes when the tines are back within half a width of where they broke in.
        The constraint's force f (norm fn) is the opposite of where it pushes the piece (it moves along -f relative
        to the fork)."""
        s = g["slot"]
        width = 2 * utensils.TINE_HALF[0]
        g["open"] = abs(float(s[0])) >= width or (g.get("open", False) and float(s @ s) >= (width / 2) ** 2)
        if not g["open"] or fn < 1e-9:
            return False
        u = -(self.R_fork.T @ f) / fn          # where the load moves the piece, fork frame (this step's fork pose)
        back = -float(u @ s) / math.sqrt(float(s @ s))   # back along the path the piece came (the tines leave)
        mu = self._tine_mu()
        return back > mu * math.sqrt(max(0.0, 1.0 - back * back))

    def _tine_mu(self) -> float:
        return self.food.pairs["tine_food"].friction if self.food.pairs else contacts.TINE_FOOD_FRICTION

    # --- judging --------------------------------------------------------------------------------------
    def on_utensil(self) -> tuple[float, list[bool], bool]:
        """Mass off the plate (held above it, touching neither plate nor table), per body flags, any fell off."""
        cid = self.cid
        flags, fell = [], False
        for b in self.food.bodies:
            pos = p.getBasePositionAndOrientation(b.id, physicsClientId=cid)[0]
            touching = any(p.getContactPoints(b.id, s, physicsClientId=cid) for s in self.static)
            flags.append(pos[2] > world.PLATE_TOP + b.half[2] + self.prm.clearance and not touching)
            fell |= (pos[2] < world.PLATE_TOP - 0.002) or math.hypot(pos[0], pos[1]) > world.PLATE_RADIUS
        mass = float(sum(b.mass for b, f in zip(self.food.bodies, flags) if f))
        return mass, flags, fell

    def criterion(self, mass, flags) -> bool:
        if self.food.form == "particles":
            return mass >= self.prm.min_mass - 1e-12
        if self.food.form == "layers":
            return all(flags)
        need = 0.5 if self.food.parts > 1 else 1.0   # a broken homogeneous item: at least half on the fork
        return mass >= need * self.food.item_mass - 1e-9

    def check_lifted(self):
        mass, flags, _ = self.on_utensil()
        self.max_lifted = max(self.max_lifted, mass)
        self.criterion_met_once |= self.criterion(mass, flags)

    def low_grains(self) -> set[int]:
        """The grains of a particle pile down at the plate (below the clearance the judge counts from)."""
        z_top = world.PLATE_TOP + self.prm.clearance
        return {b.id for b in self.food.bodies
                if p.getBasePositionAndOrientation(b.id, physicsClientId=self.cid)[0][2] <= z_top + b.half[2]}

    def freeze_pile(self) -> int:
        """Put the grains down in the pile to sleep for the hold, and keep them asleep; returns how many.

        Under a still utensil they can neither rise onto it nor move what it holds, so stepping them only costs
        time. A grain stays awake when it is gripped, touches the fork, or is bonded to or touches a grain that
        is not down in the pile. What the freeze does change: a grain that falls from the fork later in the hold
        lands on a pile that no longer gives way (on the full grid, 0 of 1960 outcomes and 3 of 280 rice and
        potato rows changed: two holds ran longer, one lost one more grain; tests/test_sim_speed.py)."""
        cid = self.cid
        low = self.low_grains() - set(self.grips)
        awake = set(self.by_id) - low
        for k, (c, _, _) in enumerate(self.food.cohesion):
            a, b = self.food.bond_bodies[k]
            if c is not None and (a in awake) != (b in awake):
                low.discard(a)
                low.discard(b)
        for c in p.getContactPoints(bodyA=self.fork, physicsClientId=cid):
            low.discard(c[2])
        for b in awake:
            for c in p.getContactPoints(bodyA=b, physicsClientId=cid):
                low.discard(c[2])
        for b in low:
            p.changeDynamics(b, -1, activationState=_FROZEN, physicsClientId=cid)
        return len(low)

    def at_rest(self) -> bool:
        """The outcome is decided with the utensil held still: every food body lies on the plate (touching it, slower
        than 10 x rest_speed: it will not rise onto a still fork) or is still (below rest_speed and rest_spin), no
        grip is near its limit (a grip slips only when its load reaches it) and no cohesion bond is near breaking."""
        cid, v_max, w_max = self.cid, self.prm.rest_speed, self.prm.rest_spin
        grains = self.food.form == "particles" and self.prm.rest_skip_pile
        # a grain down in the pile can only come up on a moving utensil: its jiggling in the pile neither adds to
        # nor takes from the acquired mass
        low = self.low_grains() if grains else set()
        for b in self.food.bodies:
            if b.id in low:
                continue
            v, w = p.getBaseVelocity(b.id, physicsClientId=cid)
            v2, w2 = v[0] * v[0] + v[1] * v[1] + v[2] * v[2], w[0] * w[0] + w[1] * w[1] + w[2] * w[2]
            if v2 <= v_max * v_max and w2 <= w_max * w_max:
                continue
            if v2 <= 100.0 * v_max * v_max and any(p.getContactPoints(b.id, s, physicsClientId=cid)
                                                   for s in self.static):
                continue
            return False
        slipping = [g for g in self.grips.values() if g.get("slipped")]
        for g in slipping:   # it slid since the last check: a gel creeping down the tines below rest_speed
            g["slipped"] = False
        if slipping:
            return False
        for b, g in self.grips.items():
            if not self._steady(("grip", b), p.getConstraintState(g["c"], physicsClientId=cid), g["cap"]):
                return False
        for k, (c, _, strength) in enumerate(self.food.cohesion):
            if c is None or (grains and set(self.food.bond_bodies[k]) <= low):
                continue   # a bond between two grains down in the pile holds no acquired mass
            if not self._steady(("bond", k), p.getConstraintState(c, physicsClientId=cid), strength):
                return False
        return True

    def _steady(self, key, state, limit: float) -> bool:
        """Whether a grip or bond (its constraint state and limit) cannot give way in a scene at rest: its load is
        below 0.8 x its limit; or, with rest_steady_loads, it is near the limit (it slips or breaks at 0.97) but
        rose by at most rest_load_rise of it since the last check (a still scene's loads no longer change), or it
        is a grip whose limit is 0 (no tine sample inside its piece: it holds nothing, and the piece's own motion,
        checked before, decides). Each one's load is kept per check."""
        if limit <= 0:
            return self.prm.rest_steady_loads
        ratio = max(abs(state[0]), abs(state[1]), abs(state[2])) / limit
        prev = self.load_ratio.get(key)
        self.load_ratio[key] = ratio
        if ratio < 0.8:
            return True
        return (self.prm.rest_steady_loads and ratio < 0.97 and prev is not None
                and ratio - prev <= self.prm.rest_load_rise)


# asleep, and not woken by contacts: a frozen grain is left out of the solver for the rest of the trial
_FROZEN = p.ACTIVATION_STATE_ENABLE_SLEEPING | p.ACTIVATION_STATE_SLEEP | p.ACTIVATION_STATE_DISABLE_WAKEUP


def _food_still(tr: _Trial) -> bool:
    """Every food body at rest to skip_still (m/s) and skip_spin (rad/s): stepping it longer would not move it."""
    v_max, w_max = tr.prm.skip_still, tr.prm.skip_spin
    for b in tr.food.bodies:
        v, w = p.getBaseVelocity(b.id, physicsClientId=tr.cid)
        if np.dot(v, v) > v_max * v_max or np.dot(w, w) > w_max * w_max:
            return False
    return True


def _free_steps(tr: _Trial, approach: np.ndarray, line: np.ndarray, fr: np.ndarray, dt: float) -> int:
    """Steps at the start of the approach in which the utensil is in free space (more than skip_clearance from the
    food and the plate at the next check): they move only the utensil, so the utensil is put at the last of them,
    moving at the commanded velocity, and the simulation goes on from there (its clock advanced by the skipped
    time). Checked by placing the utensil along the path every skip_every steps, without stepping."""
    cid, prm, fork = tr.cid, tr.prm, tr.fork
    pos0, orn0 = p.getBasePositionAndOrientation(fork, physicsClientId=cid)
    others = [b.id for b in tr.food.bodies] + sorted(tr.static)
    every = max(1, int(prm.skip_every))
    quats = frames.rotation_of(approach[::every]).as_quat().reshape(-1, 4)
    free = 0
    for j, (T, q) in enumerate(zip(approach[::every], quats)):
        p.resetBasePositionAndOrientation(fork, T[:3, 3].tolist(), q.tolist(), physicsClientId=cid)
        if any(p.getClosestPoints(fork, b, prm.skip_clearance, physicsClientId=cid) for b in others):
            break
        free = j * every
    else:
        free = max(0, len(approach) - every)
    free = max(0, free - every)   # one check interval of margin
    if free <= 0:
        p.resetBasePositionAndOrientation(fork, pos0, orn0, physicsClientId=cid)
        return 0
    T, q = approach[free - 1], frames.rotation_of(approach[free - 1]).as_quat().reshape(4)
    p.resetBasePositionAndOrientation(fork, T[:3, 3].tolist(), q.tolist(), physicsClientId=cid)
    v = line * (fr[free] - fr[free - 1]) / dt
    p.resetBaseVelocity(fork, v.tolist(), [0.0, 0.0, 0.0], physicsClientId=cid)
    tr.last_target = None   # moved, not driven there: no interpolation from where the drive was
    tr.command(T, q)
    tr.t += free * dt
    return free


def build_scene(cid: int, food_name: str, model: dict, seed: int, prm: SimParams,
                settled: np.ndarray | None = None, visual: bool = False):
    """A fresh world with one perturbed food instance on the plate, as a rollout with this seed starts.

    Returns (static bodies, Food, T_world_food: the annotated food frame, perturbation). Entry point for anything
    that needs the scene of a rollout without running it (e.g. rendering a camera image before acting); particle
    foods need their settled pile (settled_pile)."""
    world.reset(cid, prm.physics_step_for(model), prm.solver_iterations)
    static = world.build_static(cid, visual=visual, plate_stiffness=prm.plate_stiffness)
    particles = model["form"] == "particles"
    if particles and settled is None:
        raise ValueError(f"{food_name}: a particle food needs its settled pile (executor.settled_pile)")
    rng = np.random.default_rng(stable_seed(seed))
    pert = sample_perturbation(rng, prm, particles)
    food = foods_mod.build_food(cid, food_name, model, (pert["piece_dx"], pert["piece_dy"], pert["piece_yaw"]),
                                pert["size_scale"], pert["friction_scale"], settled=settled, visual=visual,
                                plate_stiffness=prm.plate_stiffness)
    world.apply_contacts(cid, static, food.contact)
    if prm.aim == "robot":
        # the robot's food frame, from a depth image taken before acting; frame_* is the perception's error
        origin, yaw = perception.frame_from_mask(perception.food_mask(cid, [b.id for b in food.bodies],
                                                                             contacts.FOOD))
        T_world_food = frames.make_transforms(origin + [pert["frame_dx"], pert["frame_dy"], 0.0],
                                              frames.z_rotation(yaw + pert["frame_dyaw"]))[0]
    elif prm.aim in ("plate", "human"):
        # the annotated food frame: centre of the footprint on the plate floor, +Z up, X along the major axis
        yaw_f = (0.0 if particles else pert["piece_yaw"]) + pert["frame_dyaw"]
        T_world_food = frames.make_transforms([pert["piece_dx"] + pert["frame_dx"],
                                               pert["piece_dy"] + pert["frame_dy"], world.PLATE_TOP],
                                              frames.z_rotation(yaw_f))[0]
    else:
        raise ValueError(f"unknown aim {prm.aim!r}")
    return static, food, T_world_food, pert


class _Rollout:
    """One rollout's steps, in order: set up, settle and tare, approach, grasp and extraction twists, hold, judge."""

    def __init__(self, cid, action, food_name, model, seed, prm, settled, render_frames, frame_size):
        self.prm, self.dt = prm, prm.time_step
        self.render, self.frame_size = render_frames, frame_size
        self.static, self.food, self.T_world_food, self.pert = build_scene(cid, food_name, model, seed, prm, settled,
                                                                           render_frames)
        a = self.a = effective_action(action, prm.threshold_profile, prm)
        init = self.vec(schema.INITIAL_TRANSLATION)
        self.T_start = self.T_world_food @ frames.make_transforms(
            init, frames.from_xyz_euler(self.vec(schema.INITIAL_ROTATION)))[0]
        offset = np.nan_to_num(self.vec(schema.TARGET_OFFSET)) if prm.aim != "plate" else np.zeros(3)
        self.target = frames.apply(self.T_world_food, offset[None])[0]
        self.T_world_approach = self.T_world_food @ frames.make_transforms(np.zeros(3), frames.z_rotation(
            schema.approach_angle(init)))[0]
        T_start = self.T_start
        ut = utensils.build(cid, str(action.get("utensil", "fork") or "fork"), T_start[:3, 3].tolist(),
                            frames.rotation_of(T_start).as_quat().tolist(), visual=render_frames)
        contacts.apply(p, cid, ut["body"], self.food.contact["utensil"], contacts.UTENSIL,
                       links=[-1, *ut["tines"]])
        tr = self.tr = _Trial(cid, self.food, ut, prm, self.static, prm.substeps_for(model))
        tr.drive = p.createConstraint(tr.fork, -1, -1, -1, p.JOINT_FIXED, [0, 0, 0], [0, 0, 0],
                                      T_start[:3, 3].tolist(), physicsClientId=cid)
        tr.command(T_start)
        if render_frames:
            world.add_plate_visual(cid)
        self.cid, self.a = cid, a
        self.frames: list = []
        self.cut: dict[str, bool] = {}      # phase -> ended on a force/torque threshold
        self.done: dict[str, float] = {}    # phase -> fraction of its commanded motion that ran
        self.phase_peak: dict[str, float] = {}   # phase -> peak F/T force (N) while it ran
        self.T_cur = T_start

    def vec(self, cols) -> np.ndarray:
        return np.array([float(self.a[c]) for c in cols])

    def snap(self, label):
        if self.render:
            T = self.T_world_food
            self.frames.append((label, world.render(self.cid, target=(float(T[0, 3]), float(T[1, 3]), 0.03),
                                                    size=tuple(self.frame_size))))

    def settle_and_tare(self):
        """The food rests before the utensil moves; the F/T sensor is zeroed, as on the robot."""
        tr, dt = self.tr, self.dt
        n_settle = max(1, int(round(self.prm.settle_time / dt)))
        tare = []
        for k in range(n_settle):
            w = tr.physics()
            tr.t += dt
            if k >= n_settle - 5:
                tare.append(w)
        tr.tare = np.mean(tare, axis=0)
        self.snap("start")

    def run_phase(self, name, poses):
        """Command poses one step each; the phase ends the step a force or torque threshold is exceeded."""
        fmax, tmax = _limit(self.a, THRESHOLDS[name][0]), _limit(self.a, THRESHOLDS[name][1])
        self.cut[name] = False
        quats = frames.rotation_of(poses).as_quat().reshape(-1, 4)   # batched: one conversion per phase
        done = 0
        for T, q in zip(poses, quats):
            self.tr.command(T, q)
            self.T_cur = T
            f, tq = self.tr.step()
            self.phase_peak[name] = max(self.phase_peak.get(name, 0.0), f)
            done += 1
            if f > fmax or tq > tmax:
                self.cut[name] = True
                break
        self.done[name] = done / len(poses) if len(poses) else 1.0

    def approach(self):
        """A straight line at constant orientation toward the target, its free-space part skipped."""
        tr, prm, dt, T_start, target = self.tr, self.prm, self.dt, self.T_start, self.target
        dist = float(np.linalg.norm(target - T_start[:3, 3]))
        fr = _ramp_fractions(dist / prm.approach_speed, dt, prm.ramp_time)
        approach = np.repeat(T_start[None], len(fr), axis=0)
        approach[:, :3, 3] = T_start[:3, 3] + fr[:, None] * (target - T_start[:3, 3])
        if prm.approach_skip:   # while the food is still settling, the approach runs in full until it rests
            k = 0
            every = max(1, int(prm.skip_every))
            while k < len(approach) and not _food_still(tr):
                self.run_phase("approach", approach[k:k + every])
                k += every
                if self.cut.get("approach"):
                    break
            if k < len(approach) and not self.cut.get("approach"):
                k += _free_steps(tr, approach[k:], target - T_start[:3, 3], fr[k:], dt)
                self.run_phase("approach", approach[k:])
        else:
            self.run_phase("approach", approach)
        self.snap("contact")

    def twists(self):
        """The grasp and the extraction twists, each from the pose where the previous phase ended."""
        for name, lin, ang, dur in (("grasp", schema.GRASP_LINEAR, schema.GRASP_ANGULAR, "Grasp_Duration"),
                                    ("extraction", schema.EXTRACTION_LINEAR, schema.EXTRACTION_ANGULAR,
                                     "Extraction_Duration")):
            duration = float(self.a[dur]) if np.isfinite(float(self.a[dur])) else 0.0
            if duration <= 0:
                self.cut[name], self.done[name] = False, np.nan   # no such motion to run
                continue
            poses = schema.apply_twist(self.T_cur, self.T_world_approach, self.vec(lin), self.vec(ang), duration,
                                       _ramp_fractions(duration, self.dt, self.prm.ramp_time))
            self.run_phase(name, poses)
            self.snap(name)

    def hold(self):
        """The utensil holds still; ends once the scene is at rest (rest_stop) or after hold_time."""
        tr, prm, dt = self.tr, self.prm, self.dt
        tr.check_lifted()
        tr.t_hold = tr.t
        n_hold = int(round(prm.hold_time / dt))
        tr.command(self.T_cur)
        if prm.sleep_pile and tr.food.form == "particles":
            tr.freeze_pile()
        every, still = max(1, int(round(prm.rest_check / dt))), 0
        for k in range(n_hold):
            tr.step()
            if (k + 1) % int(round(0.5 / dt)) == 0:
                tr.check_lifted()
            if prm.rest_stop and (k + 1) % every == 0:
                # the outcome is decided once the scene is at rest: a still scene stays still under a still utensil
                still = still + 1 if tr.at_rest() else 0
                if still >= prm.rest_checks and tr.t - tr.t_hold >= prm.min_hold:
                    tr.check_lifted()
                    break
        self.snap("hold")

    def judge(self) -> dict:
        """Success by the paper's criterion; a failure carries SCONE's class."""
        tr, prm, food = self.tr, self.prm, self.food
        mass, flags, fell = tr.on_utensil()
        success = tr.criterion(mass, flags)
        if success:
            failure = ""
        elif tr.peak_plate > prm.collision_force:
            failure = "collision"
        elif tr.criterion_met_once or (tr.max_lifted > mass + 1e-9 and tr.max_lifted > 0):
            failure = "spill"
        elif mass > 0:
            failure = "insufficient food"
        elif fell or tr.broken:
            failure = "other"
        else:
            failure = "failed attempt"
        cut = self.cut
        phases = [k for k in ("approach", "grasp", "extraction") if cut.get(k)]
        out = {"success": bool(success), "failure": failure, "mass_acquired_g": 1000.0 * mass,
               "item_mass_g": 1000.0 * food.item_mass, "peak_force": tr.peak_force, "peak_torque": tr.peak_torque,
               "peak_plate_force": tr.peak_plate, "peak_tine_axial": tr.peak_axial,
               "peak_tine_lateral": tr.peak_lateral, "peak_drag_m": max(tr.dragged.values(), default=0.0),
               "threshold_phase": "+".join(phases) if phases else "none",
               "cut_approach": bool(cut.get("approach")), "cut_grasp": bool(cut.get("grasp")),
               "cut_extraction": bool(cut.get("extraction")),
               "grasp_done": float(self.done.get("grasp", np.nan)),
               "peak_grasp_force": float(self.phase_peak.get("grasp", np.nan)), "sim_duration": tr.t, "pierced": len(tr.pierced),
               "broken": bool(tr.broken),
               "contact_trace": np.asarray(tr.trace, dtype=float).reshape(-1), **self.pert}
        if self.render:
            out["frames"] = self.frames
        return out


def run_trial(cid: int, action: dict, food_name: str, model: dict, seed: int, prm: SimParams,
              settled: np.ndarray | None = None, render_frames: bool = False, frame_size=(160, 120)) -> dict:
    """One rollout of `action` (a mapping with the schema columns and thresholds) on one food instance."""
    r = _Rollout(cid, action, food_name, model, seed, prm, settled, render_frames, frame_size)
    r.settle_and_tare()
    r.approach()
    r.twists()
    r.hold()
    return r.judge()


_PILES: dict[str, np.ndarray] = {}


def settled_pile(food_name: str, model: dict, prm: SimParams) -> np.ndarray | None:
    """A particle food's pile, dropped once and settled in a fresh client (rest poses (n, 7)); None for other foods.
    Cached per process: the same food, model and step always give the same pile, whichever task asks first."""
    if model["form"] != "particles":
        return None
    step = prm.physics_step_for(model)
    key = repr((food_name, sorted(model.items()), step, prm.plate_stiffness, prm.particle_settle_time,
                prm.solver_iterations))
    if key not in _PILES:
        cid = world.connect()
        try:
            world.reset(cid, step, prm.solver_iterations)
            static = world.build_static(cid, plate_stiffness=prm.plate_stiffness)
            _PILES[key] = foods_mod.settle_particles(
                cid, model, int(stable_seed(food_name, "pile").generate_state(1)[0]), step,
                prm.particle_settle_time, static=static, plate_stiffness=prm.plate_stiffness)
        finally:
            p.disconnect(cid)
    return _PILES[key].copy()


def trial_seed(seed: int, food_name: str, k: int) -> int:
    """The seed of trial k of a food: the same food instance for every action."""
    return int(stable_seed(seed, food_name, k).generate_state(1)[0])


def run_food(food_name: str, model: dict, actions: list[dict], trials: int, seed: int, prm: SimParams,
             render_trial: tuple[str, int] | None = None, seed_override: int | None = None,
             frame_size=(160, 120)) -> list[dict]:
    """Every action x trial on one food in its own PyBullet client. Trial k uses the same food instance
    (perturbation) for every action, so actions are compared on the same pieces."""
    settled = settled_pile(food_name, model, prm)   # every trial starts from these rest poses
    cid = _client()
    rows = []
    for act in actions:
        for k in range(trials):
            if render_trial is not None and (act["action"], k) != render_trial:
                continue
            tseed = trial_seed(seed, food_name, k) if seed_override is None else int(seed_override)
            r = run_trial(cid, act, food_name, model, tseed, prm, settled=settled,
                          render_frames=render_trial is not None, frame_size=frame_size)
            rows.append({"action": act["action"], "food": food_name, "trial": k, "seed": tseed, **r})
    return rows


_CLIENT: list[int] = []


def _client() -> int:
    """This process's PyBullet client for rollouts, connected once: connecting costs ~50 ms, one per (food, action)
    task of the grid, and every trial starts with resetSimulation (build_scene), which rebuilds the dynamics world,
    so a trial does not depend on what the client ran before (tests/test_sim_speed.py). Some engine parameters
    survive resetSimulation (fixedTimeStep does): world.reset must set every one it uses on every reset."""
    if not _CLIENT or not p.isConnected(physicsClientId=_CLIENT[0]):
        _CLIENT[:] = [world.connect()]
    return _CLIENT[0]


# schema columns a rollout needs (target offsets and approach-frame bookkeeping are not read; grasp thresholds may
# be NaN: no threshold)
NEEDED = [c for c in schema.SCHEMA_COLUMNS if c not in schema.TARGET_OFFSET + schema.APPROACH_ROTATION
          and c not in ("Grasp_Force_Threshold", "Grasp_Torque_Threshold")]


def valid_actions(actions) -> tuple[list[dict], list[dict]]:
    """(action records the simulator can run, exclusion rows for the others)."""
    import pandas as pd
    good, excl = [], []
    for rec in actions.to_dict("records"):
        bad = [c for c in NEEDED if c not in rec or not np.isfinite(pd.to_numeric(rec[c], errors="coerce"))]
        if bad:
            excl.append({"key": str(rec.get("action", "")), "key_kind": "action", "rule": "action_columns", "file": "",
                         "value": np.nan, "threshold": np.nan, "reason": "missing or non-finite: " + ", ".join(bad)})
        else:
            good.append(rec)
    return good, excl


__all__ = ["SimParams", "build_scene", "settled_pile", "trial_seed", "run_trial", "run_food", "params_from"]
