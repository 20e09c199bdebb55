"""pybullet, imported without its "pybullet build time" banner (the C module writes it to stderr on import, once per
process: once per dask worker)."""
from __future__ import annotations

import ctypes
import os
import sys


def _quiet_import():
    if "pybullet" in sys.modules:
        return sys.modules["pybullet"]
    sys.stderr.flush()
    try:
        saved, null = os.dup(2), os.open(os.devnull, os.O_WRONLY)
    except OSError:   # no file descriptor 2 (some embedded interpreters): import as is
        import pybullet
        return pybullet
    try:
        os.dup2(null, 2)
        import pybullet
        try:   # flush anything C buffered into /dev/null before stderr comes back
            ctypes.CDLL(None).fflush(None)
        except (OSError, AttributeError):
            pass
    finally:
        os.dup2(saved, 2)
        os.close(saved)
        os.close(null)
    return pybullet


p = _quiet_import()
