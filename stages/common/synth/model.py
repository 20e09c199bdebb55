"""One synthetic trial in memory, before it is written in either layout (CSV/PNG/JPG or MCAP).

Both writers take exactly this, so the two layouts carry the same recording.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import pandas as pd


@dataclass
class SynthTrial:
    participant: int
    food: str                      # folder spelling, one word, no underscore (e.g. "broccoli")
    trial: int
    poses: pd.DataFrame            # t (UNIX s), x, y, z (world, m), roll, pitch, yaw (dataset CSV convention,
                                   # dataset fork-tip frame), with tracking dropouts already removed
    wrenches: pd.DataFrame         # t, fx, fy, fz, tx, ty, tz
    static: pd.DataFrame           # parent, child, x, y, z, roll, pitch, yaw (dataset CSV convention)
    images: list                   # [(stamp_int, rgb_bgr_uint8 HxWx3, depth_uint16_mm HxW)], first one first
    stamp_unit: float              # seconds per stem unit (1e-9 for ns stems, 1e-3 for ms, ...)
    truth: dict = field(default_factory=dict)   # ground truth for scoring (schema point, segment times, food pose)

    @property
    def trial_id(self) -> str:
        return f"subject{self.participant}_{self.food}/{self.trial}"


@dataclass
class Camera:
    frame_id: str
    width: int
    height: int
    fx: float
    fy: float
    cx: float
    cy: float
    distortion: str = "plumb_bob"

    def matrix(self) -> np.ndarray:
        return np.array([[self.fx, 0, self.cx], [0, self.fy, self.cy], [0, 0, 1.0]])
