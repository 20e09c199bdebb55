"""The catalog: every artifact name maps to a dataset (pipeline/datasets.py) that loads, saves and hashes it. The
runner and notebooks use the same one.

    from pipeline import catalog
    catalog.list()                    # names of the artifacts that exist
    poses = catalog.load("poses")     # a pandas DataFrame

The artifact root is the explicit `root` argument, else the ACQLIB_DATA environment variable, else the data/ folder of
the workspace found upward from the current directory (pipeline/workspace.py). A root that does not exist, or holds
no artifacts, is an error that names the path looked in. "exclusions" joins the exclusion rows of every stage.
Loading a table reads Parquet only: no stage code is imported.

What a name is (Catalog.dataset): a stage output is a Parquet Table under the root; "exclusions" is every stage's
exclusion Table joined; a run adds the inputs no stage produces (`sources`: the recordings, the manual exclusion list,
the instance masks) and outside tables that stand in for a stage's output (`imports`: `--schema-csv`), and routes a
stage's declared files to the artifact or the reports root (`files`).
"""
from __future__ import annotations

import os
from pathlib import Path

import pandas as pd

from pipeline import datasets, fs, store, workspace


class Catalog:
    """The datasets under one artifact root. sources: {name: dataset} of inputs no stage produces; imports: {name:
    dataset} read from outside in place of the stage that makes `name`; reports: the root of "reports/..." files."""

    def __init__(self, data: Path, reports: Path | None = None, sources: dict | None = None,
                 imports: dict | None = None):
        self.data = fs.path(data)
        self.sources = dict(sources or {})
        self.imports = dict(imports or {})
        self.files = datasets.Files({"": self.data, **({"reports/": fs.path(reports)} if reports else {})})
        self.written: dict = {}   # the tables saved through this catalog (datasets.Table: loaded without a re-read)
        self._partitioned: dict = {}   # {name: whether the table is partitioned}, as first found or last written
        self._partitioned_tables: dict = {}   # {name: its datasets.PartitionedTable}

    def dataset(self, name: str):
        """The dataset called `name`: a source; "exclusions", every stage's exclusion rows in graph order; else the
        Parquet table a stage (or an import) writes."""
        if name in self.sources:
            return self.sources[name]
        if name == "exclusions":
            return self.joined_exclusions(self.stage_order())
        return self.table(name)

    def table(self, name: str, partitioned: bool | None = None):
        """A stage's output: a PartitionedTable when {name}/_parts.json exists (or partitioned=True: about to be
        written so), else the single Parquet file (datasets.Table)."""
        if partitioned is None:
            partitioned = self._partitioned.get(name)
        if partitioned is None:
            partitioned = (store.parts_dir(self.data, name) / store.PARTS_INDEX).exists()
        self._partitioned[name] = partitioned
        if partitioned:   # one object a name: its index is parsed once while the file keeps its stat stamp
            table = self._partitioned_tables.get(name)
            if table is None:
                table = self._partitioned_tables[name] = datasets.PartitionedTable(store.parts_dir(self.data, name))
            return table
        return datasets.Table(store.table_path(self.data, name), self.written)

    def stage_order(self) -> list[str]:
        """Stage names in the graph's order, as the runner records it in the lock file, without importing any stage
        (that would import pybullet & co); a file left by a stage no longer in the graph is not listed there."""
        lock = store.load_lock(self.data)
        if lock.get("order"):
            return [*lock["order"]]
        import importlib.util
        import pkgutil
        from pipeline.graph import STAGE_PACKAGE
        spec = importlib.util.find_spec(STAGE_PACKAGE)  # a top-level package: found, not imported
        return sorted(i.name for i in pkgutil.iter_modules(spec.submodule_search_locations or []) if not i.ispkg)

    def exclusions(self, stage: str) -> datasets.Table:
        """The exclusion rows one stage produced."""
        return datasets.Table(store.exclusions_path(self.data, stage), self.written)

    def joined_exclusions(self, stages: list[str]) -> datasets.Exclusions:
        """The exclusion rows of these stages, in this order ("exclusions" as a stage input or in a notebook)."""
        return datasets.Exclusions([self.exclusions(s) for s in stages])

    def tables(self) -> list[str]:
        """Names of the Parquet tables that exist, plus "exclusions" when a stage has written exclusion rows."""
        names = sorted(p.stem for p in fs.fresh(self.data).glob("*.parquet"))
        names += [p.parent.name for p in self.data.glob(f"*/{store.PARTS_INDEX}")]
        if any(fs.fresh(self.data / "exclusions").glob("*.parquet")):
            names.append("exclusions")
        return sorted(names)


class CatalogError(FileNotFoundError):
    """No artifact root, or no such artifact in it."""


def root_dir(root=None) -> Path:
    if root:
        return fs.path(root)   # a local path or an fsspec URL (s3://bucket/prefix: credentials as s3fs reads them)
    if os.environ.get("ACQLIB_DATA"):
        return fs.path(os.environ["ACQLIB_DATA"])
    ws = workspace.find()
    if ws is None:
        raise CatalogError(f"{Path.cwd()} is not inside an acqlib workspace (no {workspace.MARKER} here or above), "
                           f"and neither root= nor $ACQLIB_DATA is set: pass catalog.load(name, root='path/to/data')")
    return ws / "data"


def _existing_root(root) -> Path:
    r = root_dir(root)
    if not fs.fresh(r).is_dir():
        raise CatalogError(f"artifact root {fs.resolve(r)} does not exist; run `acqlib run` or pass root=")
    return r


def list(root=None) -> list[str]:  # noqa: A001 - the name users asked for
    r = _existing_root(root)
    names = Catalog(r).tables()
    if not names:
        raise CatalogError(f"no artifacts under {fs.resolve(r)}; run `acqlib run` there first")
    return names


def path(name: str, root=None) -> Path:
    return store.table_path(root_dir(root), name)


def load(name: str, root=None, partition=None, columns: list[str] | None = None) -> pd.DataFrame:
    """The artifact as one DataFrame (`columns`: only those). partition=KEY: only the rows of that fan-out key of a
    partitioned table (a fanned-out stage's output), read from the part that holds it alone."""
    r = _existing_root(root)
    cat = Catalog(r)
    ds = cat.dataset(name)  # "exclusions": only the stages in the graph, so rows an older version left never count
    if name == "exclusions" and not ds.exists():
        raise CatalogError(f"no exclusion tables under {fs.resolve(r / 'exclusions')}; run `acqlib run` first")
    if not ds.exists():
        available = ", ".join(n for n in cat.tables() if n != "exclusions") or "none"
        raise CatalogError(f"no artifact {name!r} under {fs.resolve(r)} (available: {available}); "
                           f"run `acqlib run {name}`")
    if partition is None:
        return ds.load(columns) if columns else ds.load()
    if not isinstance(ds, datasets.PartitionedTable):
        raise CatalogError(f"{name!r} under {fs.resolve(r)} is not a partitioned table: load it whole")
    return ds.load(columns, partition=partition)
