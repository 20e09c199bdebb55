"""Where a run reads and writes (RunConfig), and the run's catalog: every dataset it names (run_catalog)."""
from __future__ import annotations

from pathlib import Path

from pipeline import fs, provenance, sources, workspace
from pipeline.catalog import Catalog
from pipeline.stage import Stage


class RunConfig:
    """Where a run reads and writes, and how it runs. A path left None comes from the workspace
    (pipeline/workspace.py): given, else found upward from the current directory; with none, only fully explicit
    paths work.

    The inputs no stage makes are the stage package's SOURCES (pipeline/sources.py): each is a keyword here, by its
    name (RunConfig(raw=DIR, schema_csv=FILE)), and an attribute afterwards (cfg.raw); `sources` holds every one's
    location as resolved (None: not part of the run)."""

    def __init__(self, data: Path | None = None, reports: Path | None = None, manifests: Path | None = None,
                 scheduler: str | None = None, workers: int | None = None, overrides: dict | None = None,
                 force: set | None = None, workspace: Path | None = None, settings=None, use_cache: bool = True,
                 chunk_size: int = 64, min_tasks: int = 8, **locations):
        sources.check_names(locations)
        self.data, self.reports, self.manifests = data, reports, manifests   # default: <workspace>/data, ...
        self.scheduler = scheduler               # a dask.distributed address, or None for local processes
        self.workers = workers
        self.overrides = dict(overrides or {})   # {stage: {param: value}}
        self.force = set(force or ())
        self.workspace = workspace
        self.settings = settings                 # the workspace file's parameters and cache limit (default: read it)
        self.use_cache = use_cache               # restore stage outputs (and finished tasks) from the run cache
        self.given = {k: v for k, v in locations.items() if v is not None}   # the locations named by the caller
        # Fan-out granularity: keys per task, at most chunk_size, but few enough per task that there are at least
        # min_tasks tasks (a stage with few heavy keys still spreads over the workers). It depends only on the keys,
        # never on the workers, so task boundaries are the same on every scheduler. A task costs its own requests on
        # an object store (its result kept, a part per output table) and its scheduling: tasks of 16 trials had
        # about 0.13 s of work each per extraction stage; 64 (at least 8 a stage) pay that cost a quarter as often
        # and leave a quarter of the parts (README "Running on a cluster", Task size).
        self.chunk_size, self.min_tasks = chunk_size, min_tasks
        self._resolve()

    def _resolve(self):
        if self.data is not None and self.workspace is None:
            self.workspace = workspace.find()
        ws_data = Path(self.workspace).resolve() / "data" if self.workspace is not None else None
        # In a workspace, another data root keeps its own reports and manifests (outside one, every path is explicit)
        if self.data is not None and ws_data is not None and fs.resolve(self.data) != ws_data:
            self.reports = self.reports or fs.path(self.data) / "reports"
            self.manifests = self.manifests or fs.path(self.data) / "manifests" / "runs"
        if None in (self.data, self.reports, self.manifests):
            root = workspace.require(self.workspace, "acqlib") if self.workspace is None else Path(self.workspace)
            if not (root / workspace.MARKER).is_file():
                raise workspace.WorkspaceError(f"{root} is not an acqlib workspace (no {workspace.MARKER}); "
                                               f"make it one with `acqlib init {root}`")
            self.workspace = root
            self.data = self.data or root / "data"
            self.reports = self.reports or root / "reports"
            self.manifests = self.manifests or root / "manifests" / "runs"
        elif self.workspace is None:
            self.workspace = workspace.find()
        self.data = fs.path(self.data)   # a local path, or a URL (pipeline/fs.py)
        self.reports, self.manifests = fs.path(self.reports), fs.path(self.manifests)
        ws = Path(self.workspace) if self.workspace is not None else None
        self.sources = {name: sources.location(name, self.given, self.data, ws) for name in sources.declarations()}
        if self.settings is None:
            self.settings = workspace.settings(self.workspace)

    def __getattr__(self, name):   # cfg.<source>: only called for names that are not attributes
        found = self.__dict__.get("sources", {})
        if name in found:
            return found[name]
        raise AttributeError(f"{type(self).__name__} has no attribute {name!r}")

    def where(self) -> dict:
        """The artifact root and every source's location, as a manifest records them."""
        return {"data": str(fs.resolve(self.data)),
                **{n: str(fs.resolve(p)) for n, p in self.sources.items() if p is not None}}


def run_catalog(cfg: RunConfig) -> Catalog:
    """Every dataset a run reads or writes: stage outputs and declared files under cfg.data ("reports/..." files under
    cfg.reports), the stage package's sources at their locations, and each import that was given (a source that
    "stands_for" a stage output) under the name of the output it replaces."""
    found, imports = {}, {}
    for name, decl in sources.declarations().items():
        where = cfg.sources.get(name)
        if "stands_for" in decl:
            if where is not None:
                imports[decl["stands_for"]] = sources.dataset(name, where)
        else:
            found[name] = sources.dataset(name, where)
    return Catalog(cfg.data, cfg.reports, sources=found, imports=imports)


def writes_pages(stage: Stage) -> bool:
    """Whether a stage writes report pages (declared files under the reports root)."""
    return any(f.startswith("reports/") for f in stage.files)


def run_info(cfg: RunConfig, catalog: Catalog, changed: dict) -> dict:
    """The engine's part of a run's context (what its pages were made from): the data root, the recordings, the
    imports, the parameters that differ from the defaults, the commit."""
    git = provenance.git_state()
    return {**cfg.where(), "imports": {n: str(getattr(d, "path", "")) for n, d in catalog.imports.items()},
            "changed": dict(sorted(changed.items())),
            "commit": (git or {}).get("commit"), "dirty": (git or {}).get("dirty")}
