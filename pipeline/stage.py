"""How a stage is declared.

Each module under stages/ that is a pipeline step defines, at module level:

    STAGE = {
        "name": "smooth",                      # unique stage name
        "inputs": ["poses", "trials"],         # artifact names it reads ("raw" = the raw recordings directory)
        "outputs": ["smoothed_poses"],         # artifact names it writes (one Parquet table each)
        "params": {"window": 16},              # every tunable number, with its default
        "per_trial": True,                     # run once per trial, in parallel (see below)
        "trials_from": "trials",               # per-trial only: whose trial_id values drive the fan-out
        # or, to fan out over another key:  "partition_by": "food", "trials_from": "food_models"
        "files": [],                           # optional: non-table files it writes, relative paths
    }

    def run(tables: dict[str, pandas.DataFrame], params: dict) -> dict[str, pandas.DataFrame]:
        ...

`run` is a pure function: it never opens a path. It returns one DataFrame per declared output, and may also return
- "exclusions": rows with columns EXCLUSION_COLUMNS (the runner fills "stage"), one per trial it dropped;
- "files": {relative path: bytes} for the declared non-table files ("reports/..." paths go to the reports
  directory, every other path is relative to the artifact root).

Per-trial stages get every input table that has a "trial_id" column sliced to one trial (tables without it
whole) and are mapped over trials with dask; the runner concatenates their outputs in trial order, so the
result does not depend on the scheduler. (Trials travel to the workers in chunks of consecutive trials, one task
per chunk, but `run` is still called once per trial.) A trial a per-trial stage excludes simply has no output rows.
"partition_by" generalises this to any key column (e.g. one task per food); per_trial is partition_by "trial_id".
"""
from __future__ import annotations

import ast
import hashlib
import importlib
import pkgutil
import sys
import types
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

EXCLUSION_COLUMNS = ["trial_id", "stage", "rule", "file", "value", "threshold", "reason"]
ALWAYS_VERSIONED = ("numpy", "pandas", "pyarrow")


class StageError(Exception):
    """A stage raised: carries the stage, the key it was working on (a trial, a food; "" for whole-table stages) and
    the original error as text, so the message and the run manifest say where it happened."""

    def __init__(self, stage: str, key: str, error: str):
        super().__init__(stage, key, error)
        self.stage, self.key, self.error = stage, key, error

    def __str__(self) -> str:
        where = f" on {self.key}" if self.key else ""
        return f"stage {self.stage} failed{where}: {self.error}"


@dataclass(frozen=True)
class Stage:
    name: str
    module: str
    func: Callable
    inputs: tuple[str, ...]
    outputs: tuple[str, ...]
    params: dict = field(default_factory=dict)
    per_trial: bool = False
    trials_from: str | None = None
    partition_by: str = "trial_id"
    files: tuple[str, ...] = ()
    choices: dict = field(default_factory=dict)   # {param: allowed values}, checked before a run (pipeline.params)
    ranges: dict = field(default_factory=dict)    # {param: [low, high]}
    kinds: dict = field(default_factory=dict)     # {param: JSON kinds}, where the default's type is too narrow
    versions: tuple[str, ...] = ()                 # distributions whose version decides the outputs (code hash)

    @classmethod
    def from_module(cls, module_name: str) -> "Stage":
        mod = importlib.import_module(module_name)
        spec = mod.STAGE
        fan_out = bool(spec.get("per_trial", False) or spec.get("partition_by"))
        return cls(
            name=spec["name"],
            module=module_name,
            func=mod.run,
            inputs=tuple(spec["inputs"]),
            outputs=tuple(spec["outputs"]),
            params=dict(spec.get("params", {})),
            per_trial=fan_out,
            trials_from=spec.get("trials_from") or (spec["inputs"][0] if fan_out else None),
            partition_by=spec.get("partition_by", "trial_id"),
            files=tuple(spec.get("files", ())),
            choices=dict(spec.get("choices", {})),
            ranges=dict(spec.get("ranges", {})),
            versions=tuple(spec.get("versions", ())),
            kinds=dict(spec.get("kinds", {})),
        )

    def code_hash(self) -> str:
        """Hash of the stage's code: its module, every project module it uses (transitively), the data files next to
        those modules (*.toml, *.json, *.csv), and for a stage reading "raw" the readers in pipeline.raw."""
        names = _project_modules(sys.modules[self.module])
        if "raw" in self.inputs:
            import pipeline.raw as raw_pkg
            for info in pkgutil.iter_modules(raw_pkg.__path__, "pipeline.raw."):
                importlib.import_module(info.name)
                names.add(info.name)
            names.add("pipeline.raw")
        h = hashlib.sha256()
        data_files = set()
        for name in sorted(names):
            mod = sys.modules[name]
            h.update(name.encode())
            h.update(_source(mod).encode())
            folder = Path(mod.__file__).parent
            data_files.update(p for ext in ("*.toml", "*.json", "*.csv") for p in folder.glob(ext))
        for path in sorted(data_files):
            h.update(path.name.encode())
            h.update(path.read_bytes())
        # Upgrading a library that decides the numbers reruns the stage: every stage writes its tables through
        # numpy/pandas/pyarrow, and declares the rest (e.g. opencv for the image stages) in STAGE["versions"].
        from pipeline.provenance import dist_version
        for dist in sorted({*ALWAYS_VERSIONED, *self.versions}):
            h.update(f"{dist}=={dist_version(dist)}".encode())
        return h.hexdigest()


def _source(module: types.ModuleType) -> str:
    return Path(module.__file__).read_text()


def _imported_stage_modules(module: types.ModuleType) -> set[str]:
    """stages.* modules named by the module's import statements (so imported constants count too)."""
    names = set()
    for node in ast.walk(ast.parse(_source(module))):
        if isinstance(node, ast.Import):
            names.update(a.name for a in node.names)
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            names.add(node.module)
            names.update(f"{node.module}.{a.name}" for a in node.names)  # `from stages.common import schema`
    # A package (stages.common) is only a namespace here: its attributes are whatever submodules happen to be loaded.
    return {n for n in names if n.startswith("stages.") and n in sys.modules and not hasattr(sys.modules[n], "__path__")}


def _project_modules(root: types.ModuleType) -> set[str]:
    """The module and every stages.* module it imports or refers to, transitively."""
    seen: set[str] = set()
    todo = [root.__name__]
    while todo:
        name = todo.pop()
        if name in seen or name not in sys.modules:
            continue
        seen.add(name)
        refs = _imported_stage_modules(sys.modules[name])
        for value in vars(sys.modules[name]).values():
            ref = value.__name__ if isinstance(value, types.ModuleType) else getattr(value, "__module__", None)
            if isinstance(ref, str) and ref.startswith("stages.") and not hasattr(sys.modules.get(ref), "__path__"):
                refs.add(ref)
        todo.extend(refs - seen)
    return seen
