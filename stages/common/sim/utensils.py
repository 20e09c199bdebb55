"""Utensils as PyBullet multibodies whose base frame is the schema's utensil (tip) frame.

Frame: origin at the tip, +Z points out of the tip (from the handle toward the tines), tines spread along X,
the fork's face normal (and the spoon bowl's open side) is +Y. The base's inertial frame is the tip, so the
driving constraint's pivot, and the torque it reports, are at the tip.
"""
from __future__ import annotations

import numpy as np
from stages.common.sim._pb import p

# A dinner fork at real dimensions (m).
TINE_LENGTH = 0.021
TINE_HALF = (0.001, 0.0006)        # half width (X) and half thickness (Y)
TINE_X = (-0.009, -0.003, 0.003, 0.009)
HEAD_HALF = (0.011, 0.0008, 0.006)
HANDLE_HALF = (0.005, 0.0015, 0.06)
FORK_MASS = 0.03
TINE_SAMPLES = 6                   # points per tine for the in-food length


def _base_parts(kind: str):
    if kind == "fork":
        halves = [HEAD_HALF, HANDLE_HALF]
        poss = [[0, 0, -TINE_LENGTH - HEAD_HALF[2]], [0, 0, -TINE_LENGTH - 2 * HEAD_HALF[2] - HANDLE_HALF[2]]]
    elif kind == "spoon":
        # bowl 35 x 45 mm with a 5 mm lip on three sides, open toward +Y; the tip is the bowl's front edge
        halves = [(0.0175, 0.0008, 0.0225), (0.0008, 0.0025, 0.0225), (0.0008, 0.0025, 0.0225),
                  (0.0175, 0.0025, 0.0008), (0.005, 0.0015, 0.06)]
        poss = [[0, 0, -0.0225], [-0.0175, 0.0025, -0.0225], [0.0175, 0.0025, -0.0225], [0, 0.0025, -0.045],
                [0, 0, -0.045 - 0.06]]
    else:
        raise ValueError(f"unknown utensil {kind!r}")
    return halves, poss


def build(cid: int, kind: str, pos, orn, visual: bool = False) -> dict:
    halves, poss = _base_parts(kind)
    n = len(halves)
    col = p.createCollisionShapeArray([p.GEOM_BOX] * n, halfExtents=[list(h) for h in halves],
                                      collisionFramePositions=poss, physicsClientId=cid)
    vis = -1
    if visual:
        vis = p.createVisualShapeArray([p.GEOM_BOX] * n, halfExtents=[list(h) for h in halves],
                                       visualFramePositions=poss, rgbaColors=[[0.6, 0.6, 0.65, 1]] * n,
                                       physicsClientId=cid)
    links = TINE_X if kind == "fork" else ()
    tine_half = [TINE_HALF[0], TINE_HALF[1], TINE_LENGTH / 2]
    tcol = [p.createCollisionShape(p.GEOM_BOX, halfExtents=tine_half, physicsClientId=cid) for _ in links]
    tvis = [p.createVisualShape(p.GEOM_BOX, halfExtents=tine_half, rgbaColor=[0.6, 0.6, 0.65, 1],
                                physicsClientId=cid) if visual else -1 for _ in links]
    body = p.createMultiBody(
        FORK_MASS, col, vis, basePosition=pos, baseOrientation=orn, baseInertialFramePosition=[0, 0, 0],
        linkMasses=[0.001] * len(links), linkCollisionShapeIndices=tcol, linkVisualShapeIndices=tvis,
        linkPositions=[[x, 0, -TINE_LENGTH / 2] for x in links], linkOrientations=[[0, 0, 0, 1]] * len(links),
        linkInertialFramePositions=[[0, 0, 0]] * len(links), linkInertialFrameOrientations=[[0, 0, 0, 1]] * len(links),
        linkParentIndices=[0] * len(links), linkJointTypes=[p.JOINT_FIXED] * len(links),
        linkJointAxis=[[0, 0, 1]] * len(links), physicsClientId=cid)
    p.changeDynamics(body, -1, lateralFriction=0.4, restitution=0.0, physicsClientId=cid)
    for link in range(len(links)):   # steel tine tips bite: high friction against food
        p.changeDynamics(body, link, lateralFriction=1.5, restitution=0.0, physicsClientId=cid)
    # sample points along each tine (utensil frame), for the length of tine inside a piece
    z = -TINE_LENGTH * (np.arange(TINE_SAMPLES) + 0.5) / TINE_SAMPLES
    samples = np.array([[x, 0.0, zz] for x in links for zz in z]).reshape(-1, 3)
    tips = np.array([[x, 0.0, 0.0] for x in links]).reshape(-1, 3)
    return {"body": body, "kind": kind, "tines": list(range(len(links))), "tine_samples": np.vstack([samples, tips]),
            "tip_rows": np.arange(len(samples), len(samples) + len(tips)), "n_samples": len(samples),
            "sample_length": TINE_LENGTH / TINE_SAMPLES}
