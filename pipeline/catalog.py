"""Notebook access to the artifacts.

    from pipeline import catalog
    catalog.list()                    # names of the artifacts that exist
    poses = catalog.load("poses")     # a pandas DataFrame

The artifact root is the explicit `root` argument, else the ACQLIB_DATA environment variable, else data/.
"exclusions" joins the exclusion rows of every stage.
"""
from __future__ import annotations

import os
from pathlib import Path

import pandas as pd

from pipeline import store


def root_dir(root=None) -> Path:
    return Path(root or os.environ.get("ACQLIB_DATA") or "data")


def list(root=None) -> list[str]:  # noqa: A001 - the name users asked for
    r = root_dir(root)
    names = sorted(p.stem for p in r.glob("*.parquet"))
    if any((r / "exclusions").glob("*.parquet")):
        names.append("exclusions")
    return sorted(names)


def path(name: str, root=None) -> Path:
    return store.table_path(root_dir(root), name)


def load(name: str, root=None) -> pd.DataFrame:
    r = root_dir(root)
    if name == "exclusions":
        from pipeline.graph import load_stages
        order = {s.name: i for i, s in enumerate(load_stages())}
        # only the stages in the graph: a file left by a stage an older version had would count its trials twice
        parts = sorted((p for p in (r / "exclusions").glob("*.parquet") if p.stem in order), key=lambda p: order[p.stem])
        frames = [store.read_table(p) for p in parts]
        frames = [f for f in frames if len(f)] or frames[:1]
        return pd.concat(frames, ignore_index=True) if frames else pd.DataFrame()
    p = store.table_path(r, name)
    if not p.exists():
        available = ", ".join(list(r)) or "none"
        raise FileNotFoundError(f"no artifact {name!r} under {r} (available: {available}); run `acqlib run {name}`")
    return store.read_table(p)
