"""Data published with the paper's own code, shipped with acqlib (BSD-3, see corl23/LICENSE and corl23/README.md).

    from stages import reference
    reference.path("action_schema_data.csv")    # the paper's 407 extracted schema points
    reference.path("kmedoids_centers_k_11.csv") # its 11 medoids
    reference.path("kmedoids_by_k.png")         # its elbow plot
    reference.path("manual_exclusions.csv")     # the paper's two manual exclusions (acqlib init copies it)

Files are package data, so an installed (not editable) acqlib finds them too.
"""
from __future__ import annotations

from importlib import resources
from pathlib import Path

FILES = ("action_schema_data.csv", "kmedoids_centers_k_11.csv", "kmedoids_by_k.png", "manual_exclusions.csv")
# What a stage that uses this module may read: its code hash covers them (the manual exclusion list is a source of
# the run instead, hashed as its input wherever it is).
DATA_FILES = tuple(f"corl23/{name}" for name in FILES if name != "manual_exclusions.csv")


def path(name: str) -> Path:
    """The shipped file `name`; a clear error if the installation lacks it."""
    if name not in FILES:
        raise KeyError(f"no reference file {name!r} (files: {', '.join(FILES)})")
    p = Path(str(resources.files(__package__) / "corl23" / name))
    if not p.is_file():
        raise FileNotFoundError(f"reference file {p} is missing from this acqlib installation; reinstall acqlib")
    return p


def manual_exclusions_file() -> Path:
    return path("manual_exclusions.csv")
