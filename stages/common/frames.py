"""Shared rigid-body math: every stage and tool uses these, none writes its own.

Conventions (see ../shared/docs/dataset-format.md):
- Transforms are 4x4 homogeneous matrices, batched as (N, 4, 4); T_a_b maps points in frame b into frame a.
- Dataset CSV angles: R = Rz(yaw) Ry(pitch) Rx(roll)  -> scipy "ZYX" with [yaw, pitch, roll].
- Schema angles (paper CSV, twists): intrinsic X-Y-Z Euler -> scipy "XYZ".
- The dataset's fork-tip frame is turned into the robot's by R_robot = R_file * Rz(+90 deg).
"""
from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation

FILE_TO_ROBOT_FORK = Rotation.from_euler("z", np.pi / 2)


def rotation_from_file_euler(roll, pitch, yaw) -> Rotation:
    """Rotation(s) from the dataset CSVs' roll/pitch/yaw (R = Rz(yaw) Ry(pitch) Rx(roll))."""
    angles = np.column_stack([np.atleast_1d(yaw), np.atleast_1d(pitch), np.atleast_1d(roll)])
    return Rotation.from_euler("ZYX", angles)


def file_euler_from_rotation(rot: Rotation) -> np.ndarray:
    """(N, 3) roll, pitch, yaw in the dataset CSV convention."""
    ypr = np.atleast_2d(rot.as_euler("ZYX"))
    return ypr[:, ::-1]


def robot_fork_rotation(rot_file: Rotation) -> Rotation:
    """Dataset fork-tip orientation -> robot fork-tip orientation."""
    return rot_file * FILE_TO_ROBOT_FORK


def dataset_fork_rotation(rot_robot: Rotation) -> Rotation:
    """Robot fork-tip orientation -> dataset fork-tip orientation (inverse of robot_fork_rotation)."""
    return rot_robot * FILE_TO_ROBOT_FORK.inv()


def xyz_euler(rot: Rotation) -> np.ndarray:
    """(N, 3) intrinsic XYZ Euler angles, the schema's angle convention."""
    return np.atleast_2d(rot.as_euler("XYZ"))


def from_xyz_euler(angles) -> Rotation:
    return Rotation.from_euler("XYZ", np.atleast_2d(np.asarray(angles, dtype=float)))


def make_transforms(translation, rotation: Rotation) -> np.ndarray:
    """(N, 4, 4) transforms from (N, 3) translations and N rotations (either may broadcast from 1)."""
    t = np.atleast_2d(np.asarray(translation, dtype=float))
    m = np.atleast_3d(rotation.as_matrix()).reshape(-1, 3, 3)
    n = max(len(t), len(m))
    out = np.zeros((n, 4, 4))
    out[:, :3, :3] = m
    out[:, :3, 3] = t
    out[:, 3, 3] = 1.0
    return out


def invert(T: np.ndarray) -> np.ndarray:
    """Inverse of (..., 4, 4) rigid transforms."""
    R = T[..., :3, :3]
    t = T[..., :3, 3]
    out = np.zeros_like(T)
    Rt = np.swapaxes(R, -1, -2)
    out[..., :3, :3] = Rt
    out[..., :3, 3] = -np.einsum("...ij,...j->...i", Rt, t)
    out[..., 3, 3] = 1.0
    return out


def apply(T: np.ndarray, points: np.ndarray) -> np.ndarray:
    """Apply (4, 4) or (N, 4, 4) transforms to (N, 3) points."""
    p = np.atleast_2d(points)
    return np.einsum("...ij,...j->...i", T[..., :3, :3], p) + T[..., :3, 3]


def rotation_of(T: np.ndarray) -> Rotation:
    return Rotation.from_matrix(np.asarray(T)[..., :3, :3])


def unwrap_jumps(angles: np.ndarray, threshold: float = 0.75) -> np.ndarray:
    """Undo 2*pi wraps between consecutive samples, as the reference does for roll and yaw.

    A step larger than threshold * 2 pi is taken as a wrap and undone; unlike np.unwrap the
    decision uses the *raw* neighbour (the reference compares each raw sample with the previous
    corrected one only in sign and magnitude of the raw step), and the correction accumulates.
    """
    a = np.asarray(angles, dtype=float)
    if a.size < 2:
        return a.copy()
    step = np.diff(a)
    wrap = np.where(step < -2 * np.pi * threshold, 2 * np.pi, np.where(step > 2 * np.pi * threshold, -2 * np.pi, 0.0))
    return a + np.concatenate([[0.0], np.cumsum(wrap)])


def z_rotation(angle: float) -> Rotation:
    return Rotation.from_euler("z", angle)
