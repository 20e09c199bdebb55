"""The success criteria the validation and the online experiment share, declared once (stages/__init__.py SHARED):
`--set shared.benchmark=0.9` moves the benchmark in the coverage counts, the findings, the online rounds and every
report's lines and labels together."""
from __future__ import annotations

import numpy as np

DECLARATIONS = {
    "benchmark": {"default": 0.8, "ranges": [0.0, 1.0],
                  "doc": "success rate at which a food counts as covered and an online round reaches the benchmark "
                         "(the paper's 80% user benchmark)"},
    "acceptable": {"default": 0.7, "ranges": [0.0, 1.0],
                   "doc": "the lower bar of an action's usefulness (the paper's \"70% on some food\")"},
    "wilson_z": {"default": 1.959963984540054, "ranges": [0.0, None],
                 "doc": "normal quantile of every Wilson interval (1.96: 95%)"},
    "near_optimum": {"default": 0.9, "ranges": [0.0, 1.0],
                     "doc": "fraction of the optimum an online policy's near-optimum round reaches"},
}
DEFAULTS = {name: d["default"] for name, d in DECLARATIONS.items()}


def wilson(successes, n, z: float = DEFAULTS["wilson_z"]):
    """Wilson score interval (low, high) for successes out of n (arrays or scalars; scipy's binomtest); NaN where
    n = 0."""
    from scipy.stats import binomtest, norm  # imported here: every acqlib command imports every stage
    level = 2 * norm.cdf(z) - 1
    k = np.atleast_1d(np.asarray(successes, dtype=int))
    n = np.atleast_1d(np.asarray(n, dtype=int))
    lo, hi = np.full(k.shape, np.nan), np.full(k.shape, np.nan)
    for i in np.flatnonzero(n > 0):
        ci = binomtest(int(k[i]), int(n[i])).proportion_ci(confidence_level=level, method="wilson")
        lo[i], hi[i] = ci.low, ci.high
    return (lo, hi) if np.ndim(successes) or np.ndim(n) else (lo[0], hi[0])
