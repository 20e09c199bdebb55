"""Shared 1-D signal filtering for the per-trial stages."""
from __future__ import annotations

import numpy as np
from scipy.ndimage import median_filter


def window_samples(params: dict) -> int:
    """The pose smoothing window in samples, from the shared expected_hz and window_hz: int(50 / 3) = 16. Counted in
    samples, not seconds, as the released script does; every stage that needs the window takes it from here."""
    return int(params["expected_hz"] / params["window_hz"])


def median(a: np.ndarray, window: int) -> np.ndarray:
    """scipy.ndimage.median_filter along the first axis only (size (window, 1, ...), mode "reflect").

    A 1-D input takes scipy's 1-D routine, a 2-D one its n-D routine. An input shorter than the window is reflected
    here first (scipy's "reflect" is numpy's "symmetric"): scipy then reads past its buffer, and its values differ
    from run to run (e.g. [1, -2] with size 16 gave 1.6e-322).
    """
    a = np.asarray(a)
    n = a.shape[0]
    size = (window,) + (1,) * (a.ndim - 1)
    if 0 < n < window:
        pad = ((window, window),) + ((0, 0),) * (a.ndim - 1)
        return median_filter(np.pad(a, pad, mode="symmetric"), size=size)[window:window + n]
    return median_filter(a, size=size)
