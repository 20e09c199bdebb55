"""Notebook access to the artifacts.

    from pipeline import catalog
    catalog.list()                    # names of the artifacts that exist
    poses = catalog.load("poses")     # a pandas DataFrame

The artifact root is the explicit `root` argument, else the ACQLIB_DATA environment variable, else the data/ folder of
the workspace found upward from the current directory (pipeline/workspace.py). A root that does not exist, or holds
no artifacts, is an error that names the path looked in. "exclusions" joins the exclusion rows of every stage.
Loading a table reads Parquet only: no stage code is imported.
"""
from __future__ import annotations

import os
from pathlib import Path

import pandas as pd

from pipeline import store, workspace


class CatalogError(FileNotFoundError):
    """No artifact root, or no such artifact in it."""


def root_dir(root=None) -> Path:
    if root:
        return Path(root)
    if os.environ.get("ACQLIB_DATA"):
        return Path(os.environ["ACQLIB_DATA"])
    ws = workspace.find()
    if ws is None:
        raise CatalogError(f"{Path.cwd()} is not inside an acqlib workspace (no {workspace.MARKER} here or above), "
                           f"and neither root= nor $ACQLIB_DATA is set: pass catalog.load(name, root='path/to/data')")
    return ws / "data"


def _existing_root(root) -> Path:
    r = root_dir(root)
    if not r.is_dir():
        raise CatalogError(f"artifact root {r.resolve()} does not exist; run `acqlib run` or pass root=")
    return r


def _stages_in(r: Path) -> list[str]:
    """Stage names in the graph's order, as the runner records it in the lock file, without importing any stage
    (that would import pybullet & co); a file left by a stage no longer in the graph is not listed there."""
    lock = store.load_lock(r)
    if lock.get("order"):
        return [*lock["order"]]  # (list is this module's own function)
    import importlib.util
    import pkgutil
    from pipeline.graph import STAGE_PACKAGE
    spec = importlib.util.find_spec(STAGE_PACKAGE)  # a top-level package: found, not imported
    return sorted(i.name for i in pkgutil.iter_modules(spec.submodule_search_locations or []) if not i.ispkg)


def list(root=None) -> list[str]:  # noqa: A001 - the name users asked for
    r = _existing_root(root)
    names = sorted(p.stem for p in r.glob("*.parquet"))
    if any((r / "exclusions").glob("*.parquet")):
        names.append("exclusions")
    if not names:
        raise CatalogError(f"no artifacts under {r.resolve()}; run `acqlib run` there first")
    return sorted(names)


def path(name: str, root=None) -> Path:
    return store.table_path(root_dir(root), name)


def load(name: str, root=None) -> pd.DataFrame:
    r = _existing_root(root)
    if name == "exclusions":
        order = {s: i for i, s in enumerate(_stages_in(r))}
        # only the stages in the graph: a file left by a stage an older version had would count its trials twice
        parts = sorted((p for p in (r / "exclusions").glob("*.parquet") if p.stem in order), key=lambda p: order[p.stem])
        if not parts:
            raise CatalogError(f"no exclusion tables under {(r / 'exclusions').resolve()}; run `acqlib run` first")
        frames = [store.read_table(p) for p in parts]
        frames = [f for f in frames if len(f)] or frames[:1]
        return pd.concat(frames, ignore_index=True)
    p = store.table_path(r, name)
    if not p.exists():
        available = ", ".join(sorted(q.stem for q in r.glob("*.parquet"))) or "none"
        raise CatalogError(f"no artifact {name!r} under {r.resolve()} (available: {available}); "
                           f"run `acqlib run {name}`")
    return store.read_table(p)
