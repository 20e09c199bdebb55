"""The 26-parameter acquisition schema: column names (the paper CSV's, exactly) and its forward model.

The forward model is the one the paper's authors used to check their extraction (Appendix B): a straight
line from the initial utensil transform to the target offset at constant orientation, then the grasp twist
and the extraction twist, each applied from the pose where the previous phase ended, with the linear part
in the approach frame and the angular part (XYZ Euler angles per second) in the utensil frame.
The synthetic generator, the extraction diagnostics and the simulator all execute schema points through it.
"""
from __future__ import annotations

import numpy as np

from stages.common import frames

KEY_COLUMNS = ["Save Timestamp", "Participant", "Food", "Trial"]
TIME_COLUMNS = [
    "Trial_Start_Time", "Action_Start_Time", "Action_Contact_Time", "Action_Extraction_Time", "Action_End_Time",
    "Trial_Duration",
]
FOOD_FRAME_COLUMNS = [f"Food_Reference_Frame_{k}_{a}" for k in ("Translation", "Rotation") for a in "XYZ"]
XYZ = ("X", "Y", "Z")
TARGET_OFFSET = [f"Pre_Grasp_Target_Offset_{a}" for a in XYZ]
INITIAL_TRANSLATION = [f"Pre_Grasp_Initial_Utensil_Transform_Translation_{a}" for a in XYZ]
INITIAL_ROTATION = [f"Pre_Grasp_Initial_Utensil_Transform_Rotation_{a}" for a in XYZ]
APPROACH_ROTATION = [f"Approach_Frame_Rotation_{a}" for a in XYZ]
GRASP_LINEAR = [f"Grasp_In_Food_Twist_Linear_{a}" for a in XYZ]
GRASP_ANGULAR = [f"Grasp_In_Food_Twist_Angular_{a}" for a in XYZ]
EXTRACTION_LINEAR = [f"Extraction_Out_Of_Food_Twist_Linear_{a}" for a in XYZ]
EXTRACTION_ANGULAR = [f"Extraction_Out_Of_Food_Twist_Angular_{a}" for a in XYZ]

SCHEMA_COLUMNS = (
    TARGET_OFFSET + INITIAL_TRANSLATION + INITIAL_ROTATION + ["Pre_Grasp_Force_Threshold"] + APPROACH_ROTATION
    + GRASP_LINEAR + GRASP_ANGULAR + ["Grasp_Force_Threshold", "Grasp_Torque_Threshold", "Grasp_Duration"]
    + EXTRACTION_LINEAR + EXTRACTION_ANGULAR + ["Extraction_Duration"]
)
PAPER_COLUMNS = KEY_COLUMNS + TIME_COLUMNS + FOOD_FRAME_COLUMNS + SCHEMA_COLUMNS  # 45 columns

# The 23 clustering features, in the order of the paper's medoid file (the paper's released clustering script).
CLUSTER_FEATURES = [
    c for c in SCHEMA_COLUMNS if c not in TARGET_OFFSET and c not in APPROACH_ROTATION
]

# The paper's clustering script normalises these food-folder variants.
FOOD_ALIASES = {
    "bagels": "bagel",
    "chicken": "chickentenders",
    "doughnuthole": "donutholes",
    "doughnutholes": "donutholes",
    "mashedpotato": "mashedpotatoes",
    "mashedpotatos": "mashedpotatoes",
}


def normalise_food(name: str) -> str:
    n = str(name).strip().lower()
    return FOOD_ALIASES.get(n, n)


def approach_angle(initial_translation) -> float:
    """Rotation of the approach frame about the food frame's +Z: +X points from the utensil toward the food."""
    x, y = float(initial_translation[0]), float(initial_translation[1])
    return float(np.arctan2(-y, -x))


def food_transform(translation, rotation_xyz) -> np.ndarray:
    """world <- food, from the paper CSV's Food_Reference_Frame_* values (translation, XYZ Euler)."""
    return frames.make_transforms(translation, frames.from_xyz_euler(rotation_xyz))[0]


def _row_vector(row, cols) -> np.ndarray:
    return np.array([float(row[c]) for c in cols])


def apply_twist(T_start: np.ndarray, T_world_approach: np.ndarray, linear, angular, duration: float,
                fractions: np.ndarray) -> np.ndarray:
    """Poses (N, 4, 4) reached after fractions (0..1] of a twist applied from T_start (world <- utensil).

    Angular velocity is XYZ Euler angles per second in the utensil frame at the phase start; linear velocity
    is in the approach frame, rotated into the utensil frame at the phase start.
    """
    s = np.asarray(fractions, dtype=float) * duration
    R_start_approach = T_start[:3, :3].T @ T_world_approach[:3, :3]
    delta = frames.make_transforms(
        (np.asarray(linear, dtype=float)[None, :] * s[:, None]) @ R_start_approach.T,
        frames.from_xyz_euler(np.asarray(angular, dtype=float)[None, :] * s[:, None]),
    )
    return T_start[None] @ delta


# The two twists of an action: (linear velocity columns, angular velocity columns, duration column).
TWISTS = ((GRASP_LINEAR, GRASP_ANGULAR, "Grasp_Duration"), (EXTRACTION_LINEAR, EXTRACTION_ANGULAR, "Extraction_Duration"))


def retimed(linear, angular, duration, speed: float):
    """The same twists at angular speed `speed` (rad/s): linear (N, 3) and angular (N, 3) velocities times s and the
    durations (N,) divided by s, s = speed / |angular|, so each covers the same path (apply_twist is linear in
    time). A twist without rotation or duration, or speed <= 0, is returned unchanged."""
    lin, ang = np.atleast_2d(np.asarray(linear, float)), np.atleast_2d(np.asarray(angular, float))
    dur = np.atleast_1d(np.asarray(duration, float))
    w = np.nan_to_num(np.linalg.norm(ang, axis=1))
    # already at that speed (an exported robot library run again): unchanged to the bit
    ok = (w > 0) & np.isfinite(dur) & (dur > 0) & (speed > 0) & ~np.isclose(w, speed, rtol=1e-9, atol=0.0)
    s = np.where(ok, speed / np.where(ok, w, 1.0), 1.0)
    return lin * s[:, None], ang * s[:, None], dur / s


def forward_path(row, T_world_food: np.ndarray, steps: int = 20) -> dict:
    """Execute one schema point (a mapping with the schema column names) from a food frame (world <- food).

    Returns world poses (N, 4, 4) of the utensil tip and a phase label per pose: 0 approach, 1 grasp, 2 extraction.
    Phase boundaries: the first pose is the initial transform, the pose with index `steps` is the contact pose.
    """
    T_food_utensil = frames.make_transforms(_row_vector(row, INITIAL_TRANSLATION),
                                            frames.from_xyz_euler(_row_vector(row, INITIAL_ROTATION)))[0]
    T_start = T_world_food @ T_food_utensil
    target_world = frames.apply(T_world_food, _row_vector(row, TARGET_OFFSET)[None])[0]
    alpha = np.linspace(0.0, 1.0, steps + 1)
    approach = np.repeat(T_start[None], steps + 1, axis=0)
    approach[:, :3, 3] = (1 - alpha)[:, None] * T_start[:3, 3] + alpha[:, None] * target_world
    T_world_approach = T_world_food @ frames.make_transforms(
        np.zeros(3), frames.z_rotation(approach_angle(_row_vector(row, INITIAL_TRANSLATION))))[0]
    frac = np.arange(1, steps + 1) / steps
    grasp = apply_twist(approach[-1], T_world_approach, _row_vector(row, GRASP_LINEAR),
                        _row_vector(row, GRASP_ANGULAR), float(row["Grasp_Duration"]), frac)
    extraction = apply_twist(grasp[-1], T_world_approach, _row_vector(row, EXTRACTION_LINEAR),
                             _row_vector(row, EXTRACTION_ANGULAR), float(row["Extraction_Duration"]), frac)
    poses = np.concatenate([approach, grasp, extraction])
    phase = np.concatenate([np.zeros(steps + 1, int), np.ones(steps, int), np.full(steps, 2)])
    return {"poses": poses, "phase": phase, "T_world_approach": T_world_approach}


def trial_id(participant, food, trial) -> str:
    """The project's trial key, the same for the CSV layout, MCAP files and the paper CSV."""
    return f"subject{int(participant)}_{food}/{trial}"


def from_paper_csv(df):
    """The paper CSV's rows as a `schema_points` table: same columns, normalised food names, plus trial_id.

    Trials in the paper CSV are strings like "1_2021" (it was extracted from rosbags), so "Trial" stays a string.
    """
    out = df[PAPER_COLUMNS].copy()
    out["Food"] = out["Food"].map(normalise_food)
    out["Trial"] = out["Trial"].astype(str)
    out.insert(0, "trial_id", [trial_id(p, f, t) for p, f, t in zip(out["Participant"], out["Food"], out["Trial"])])
    return out.reset_index(drop=True)
