"""The static scene: a table and a plate with a low rim, in a fresh PyBullet DIRECT client."""
from __future__ import annotations

import numpy as np
from stages.common.sim._pb import p

from stages.common.sim import contacts

PLATE_TOP = 0.012        # plate floor height above the table (m); the food frame's z = 0 is here
PLATE_RADIUS = 0.11      # flat floor radius (m)
RIM_HEIGHT = 0.015       # rim above the floor (m)
RIM_SEGMENTS = 16


def connect() -> int:
    return p.connect(p.DIRECT)


def reset(cid: int, time_step: float, solver_iterations: int = 50) -> None:
    p.resetSimulation(physicsClientId=cid)
    p.setGravity(0, 0, -9.81, physicsClientId=cid)
    p.setPhysicsEngineParameter(fixedTimeStep=time_step, numSolverIterations=solver_iterations,
                                deterministicOverlappingPairs=1, physicsClientId=cid)


def build_static(cid: int, visual: bool = False, plate_stiffness: float = 10000.0) -> dict:
    """Table and plate (static bodies), twice at the same place: "table"/"plate" collide only with the food,
    "table_utensil"/"plate_utensil" only with the utensil, so the food-plate and tine-plate contact pairs are set
    independently (contacts.py). Returns their body ids; their contact values come from apply_contacts.

    plate_stiffness (N/m) is the contact stiffness of the plate on its anti-slip mat, which a rigid simulated plate
    lacks; without it a fork touching the plate jumps tens of newtons in one step. Bullet applies it at every contact
    point, so a fork touching the plate at several points meets a multiple of it (6.5-8 x for the tines).
    """
    out = {}
    for suffix in ("", "_utensil"):
        table = p.createMultiBody(
            0, p.createCollisionShape(p.GEOM_BOX, halfExtents=[0.3, 0.3, 0.01], physicsClientId=cid),
            p.createVisualShape(p.GEOM_BOX, halfExtents=[0.3, 0.3, 0.01], rgbaColor=[0.55, 0.4, 0.25, 1],
                                physicsClientId=cid) if visual and not suffix else -1,
            basePosition=[0, 0, -0.01], physicsClientId=cid)
        # Plate: floor cylinder plus rim wall segments, one static compound (a multibody with links is slower).
        shapes = [p.GEOM_CYLINDER]
        radii, lengths, halves, poss, orns = ([PLATE_RADIUS + 0.01], [PLATE_TOP], [[0, 0, 0]], [[0, 0, PLATE_TOP / 2]],
                                              [[0, 0, 0, 1]])
        seg = 2 * np.pi * (PLATE_RADIUS + 0.005) / RIM_SEGMENTS
        for k in range(RIM_SEGMENTS):
            a = 2 * np.pi * k / RIM_SEGMENTS
            shapes.append(p.GEOM_BOX)
            radii.append(0)
            lengths.append(0)
            halves.append([0.004, seg / 2 + 0.001, RIM_HEIGHT / 2])
            poss.append([(PLATE_RADIUS + 0.005) * np.cos(a), (PLATE_RADIUS + 0.005) * np.sin(a),
                         PLATE_TOP + RIM_HEIGHT / 2])
            orns.append(p.getQuaternionFromEuler([0, 0, a]))
        col = p.createCollisionShapeArray(shapes, radii=radii, halfExtents=halves, lengths=lengths,
                                          collisionFramePositions=poss, collisionFrameOrientations=orns,
                                          physicsClientId=cid)
        plate = p.createMultiBody(0, col, -1, basePosition=[0, 0, 0], physicsClientId=cid)
        out["table" + suffix], out["plate" + suffix] = table, plate
    # until a food sets them (apply_contacts): the tine-plate pair against a rigid utensil
    tp = contacts.pairs({"friction": 1.0, "stiffness": contacts.RIGID}, 1.0, plate_stiffness)["tine_plate"]
    apply_contacts(cid, out, {"plate_food": {}, "plate_utensil": {
        "lateralFriction": tp.friction, "rollingFriction": 0.0, "spinningFriction": 0.0,
        "contactStiffness": tp.stiffness, "contactDamping": tp.damping}})
    return out


def apply_contacts(cid: int, static: dict, values: dict) -> None:
    """The plates' (and tables') values for the scene's food (contacts.body_values), each copy in its group."""
    for name, b in static.items():
        key = "plate_utensil" if name.endswith("_utensil") else "plate_food"
        group = contacts.PLATE_UTENSIL if key == "plate_utensil" else contacts.PLATE_FOOD
        contacts.apply(p, cid, b, values.get(key) or {}, group)


def add_plate_visual(cid: int) -> None:
    """Visual-only bodies showing the plate (created after every physical body, so no body id changes)."""
    white = [0.95, 0.95, 0.92, 1]
    v = p.createVisualShape(p.GEOM_CYLINDER, radius=PLATE_RADIUS + 0.01, length=PLATE_TOP, rgbaColor=white,
                            physicsClientId=cid)
    p.createMultiBody(0, -1, v, basePosition=[0, 0, PLATE_TOP / 2], physicsClientId=cid)
    seg = 2 * np.pi * (PLATE_RADIUS + 0.005) / RIM_SEGMENTS
    for k in range(RIM_SEGMENTS):
        a = 2 * np.pi * k / RIM_SEGMENTS
        v = p.createVisualShape(p.GEOM_BOX, halfExtents=[0.004, seg / 2 + 0.001, RIM_HEIGHT / 2], rgbaColor=white,
                                physicsClientId=cid)
        p.createMultiBody(0, -1, v, basePosition=[(PLATE_RADIUS + 0.005) * np.cos(a),
                                                  (PLATE_RADIUS + 0.005) * np.sin(a), PLATE_TOP + RIM_HEIGHT / 2],
                          baseOrientation=p.getQuaternionFromEuler([0, 0, a]), physicsClientId=cid)


def render(cid: int, target=(0.0, 0.0, 0.03), size=(160, 120), distance=0.2, yaw=45.0, pitch=-35.0) -> np.ndarray:
    """A small RGB frame with the TINY renderer (works in DIRECT mode)."""
    view = p.computeViewMatrixFromYawPitchRoll(target, distance, yaw, pitch, 0, 2, physicsClientId=cid)
    proj = p.computeProjectionMatrixFOV(50, size[0] / size[1], 0.01, 2.0, physicsClientId=cid)
    _, _, rgba, _, _ = p.getCameraImage(size[0], size[1], view, proj, renderer=p.ER_TINY_RENDERER,
                                        physicsClientId=cid)
    return np.asarray(rgba, dtype=np.uint8).reshape(size[1], size[0], 4)[:, :, :3]
