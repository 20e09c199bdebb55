"""The food frame as the robot stack perceives it, from a top-down depth image of the scene.

ada_feeding (personalrobotics/ada_feeding, ada_feeding/ada_feeding/behaviors/acquisition/compute_food_frame.py,
ComputeFoodFrame.update, about lines 164-170 at commit 5eb8517) de-projects the centre of the mask's bounding box at
the mask's average depth: the frame's origin is the middle of the food's footprint, at the mean height of its visible
top surface, not on the plate under it. Its +X is the longer side of the mask's minimum-area rectangle
(cv.minAreaRect, the lines after), projected onto the table plane. The action's pre_offset is then relative to that
origin (ada_feeding's library: z -0.025 to -0.04 m, below the visible surface).

The depth image here is a grid of vertical rays (pybullet.rayTestBatch) over the plate, one per `pixel` metres; a ray
that first hits a food body is a mask pixel, its hit height that pixel's depth.
"""
from __future__ import annotations

import cv2
import numpy as np

from stages.common.sim._pb import p

PIXEL = 0.001        # m between rays (a RealSense D415 at 35 cm sees about 0.6 mm a pixel)
HALF_FIELD = 0.06    # m: the rays cover +-6 cm around the plate centre (a piece lies within +-1 cm of it)
COARSE = 0.004       # m: a first, coarse pass finds the food's box; the fine rays cover only that (+ COARSE)
MAX_RAYS = 16384     # pybullet's batch limit (MAX_RAY_INTERSECTION_BATCH_SIZE)


def _grid(lo, hi, step: float) -> np.ndarray:
    xs, ys = (np.arange(a, b + step / 2, step) for a, b in zip(lo, hi))
    X, Y = np.meshgrid(xs, ys, indexing="ij")
    return np.column_stack([X.ravel(), Y.ravel()])


def _hits(cid: int, xy: np.ndarray, ids: set, group: int, top: float) -> np.ndarray:
    pts = []
    for k in range(0, len(xy), MAX_RAYS):
        chunk = xy[k:k + MAX_RAYS]
        start = np.column_stack([chunk, np.full(len(chunk), top)])
        end = np.column_stack([chunk, np.full(len(chunk), -0.05)])
        hits = p.rayTestBatch(start.tolist(), end.tolist(), collisionFilterMask=group, physicsClientId=cid)
        pts += [h[3] for h in hits if h[0] in ids]
    return np.asarray(pts, dtype=float).reshape(-1, 3)


def food_mask(cid: int, food_ids, group: int = -1, centre=(0.0, 0.0), top: float = 0.3) -> np.ndarray:
    """The mask's points (N, 3): where a vertical ray first meets a food body (world frame), one ray every PIXEL over
    the food's box. group: the food's collision group (the rays then test only the food's bodies; the plate lies
    below it anyway)."""
    ids = set(int(b) for b in food_ids)
    c = np.asarray(centre, dtype=float)
    coarse = _hits(cid, _grid(c - HALF_FIELD, c + HALF_FIELD, COARSE), ids, group, top)
    if not len(coarse):
        return coarse
    lo, hi = coarse[:, :2].min(axis=0) - COARSE, coarse[:, :2].max(axis=0) + COARSE
    lo, hi = np.floor(lo / PIXEL) * PIXEL, np.ceil(hi / PIXEL) * PIXEL   # fine rays on the same lattice always
    return _hits(cid, _grid(lo, hi, PIXEL), ids, group, top)


def frame_from_mask(pts: np.ndarray) -> tuple[np.ndarray, float]:
    """(origin (3,), yaw): the bounding box's centre at the mask's mean height, and the direction of the longer side
    of its minimum-area rectangle (yaw in (-pi/2, pi/2]: the rectangle gives no sign, nor does ada_feeding's)."""
    if not len(pts):
        raise ValueError("the depth image shows no food")
    lo, hi = pts[:, :2].min(axis=0), pts[:, :2].max(axis=0)
    origin = np.array([(lo[0] + hi[0]) / 2, (lo[1] + hi[1]) / 2, float(pts[:, 2].mean())])
    (_, _), (w, h), ang = cv2.minAreaRect((pts[:, :2] / PIXEL).astype(np.float32))
    yaw = np.radians(ang if w >= h else ang + 90.0)
    yaw = (yaw + np.pi / 2) % np.pi - np.pi / 2   # one of the two directions, deterministically
    return origin, float(yaw)
