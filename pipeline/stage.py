"""How a stage is declared.

Each module under stages/ that is a pipeline step defines, at module level:

    STAGE = {
        "name": "smooth",                      # unique stage name
        "inputs": ["poses", "trials"],         # dataset names it reads ("raw" = the recordings; pipeline/catalog.py)
        "outputs": ["smoothed_poses"],         # artifact names it writes (one Parquet table each)
        "params": {"window": 16},              # every tunable number, with its default
        "fan_out_by": "trial_id",              # run once per value of this key column, in parallel (see below)
        "fan_out_from": "trials",              # the input whose key values drive the fan-out (default: the first)
        "files": [],                           # optional: non-table files it writes (relative paths or globs)
        # optional: "shared" (names from the package's SHARED), "columns", "choices", "ranges", "kinds", "versions";
        # see DECLARATION_KEYS. Any other key is an error, checked when the declaration is read (Stage.from_module).
    }

    def run(tables: dict[str, pandas.DataFrame], params: dict) -> dict[str, pandas.DataFrame]:
        ...

`run` is a pure function: it never opens a path. It gets its parameters complete (defaults, shared values, overrides:
call it through pipeline.invoke's call / call_each, as the runner does). It returns one DataFrame per declared output, and may also
return
- "exclusions": rows with columns exclusion_columns(), one per key it dropped: "key" (or the column named by the
  package's EXCLUSION_KEY) names it, and the runner fills "key_kind" (the stage's fan-out column, or its
  "exclusion_key", else the package's EXCLUSION_KEY), that column (the key, on rows of its kind only: only they
  count in the run's exclusion summary) and "stage";
- "files": {relative path: bytes} for the declared non-table files (the catalog puts "reports/..." paths in the
  reports directory, every other path under the artifact root).

A stage that fans out gets every input table that has the fan_out_by column sliced to one key (tables without it
whole) and is mapped over the keys with dask; the runner concatenates the outputs in key order, so the result does
not depend on the scheduler. (Keys travel to the workers in chunks of consecutive keys, one task per chunk, but
`run` is still called once per key.) A key the stage excludes simply has no output rows.
"""
from __future__ import annotations

import importlib
from dataclasses import dataclass, field
from typing import Callable

STAGE_PACKAGE = "stages"   # the package whose modules are the stages (named as a string: pipeline/ imports none)
# The columns of every exclusion row after the stage package's EXCLUSION_KEY (exclusion_columns)
EXCLUSION_FIELDS = ["key", "key_kind", "stage", "rule", "file", "value", "threshold", "reason"]


def exclusion_key(package: str = STAGE_PACKAGE) -> str | None:
    """The key most exclusion rows name, as the stage package declares it (EXCLUSION_KEY): its rows are the ones
    the run's exclusion summary counts, and the tables carry it as a column of its own."""
    return getattr(importlib.import_module(package), "EXCLUSION_KEY", None)


def exclusion_columns(package: str = STAGE_PACKAGE) -> list[str]:
    """The columns of a saved exclusion table: the package's EXCLUSION_KEY, then EXCLUSION_FIELDS."""
    key = exclusion_key(package)
    return [*([key] if key else []), *EXCLUSION_FIELDS]


class StageError(Exception):
    """A stage raised: carries the stage, the key it was working on (a trial, a food; "" for whole-table stages) and
    the original error as text, so the message and the run manifest say where it happened."""

    def __init__(self, stage: str, key: str, error: str):
        super().__init__(stage, key, error)
        self.stage, self.key, self.error = stage, key, error

    def __str__(self) -> str:
        where = f" on {self.key}" if self.key else ""
        return f"stage {self.stage} failed{where}: {self.error}"


class StageDeclarationError(ValueError):
    """A STAGE declaration that is inconsistent; the message says what was expected and what came."""


# Every key a STAGE dict may have; anything else is a mistake (a typo, or a feature the runner does not have).
DECLARATION_KEYS = {
    "name": "unique stage name",
    "inputs": "artifact names it reads",
    "outputs": "artifact names it writes (one Parquet table each)",
    "optional_inputs": "inputs it reads only when they exist (e.g. an on-demand stage's output): a run never builds "
                       "them for it, and without them it gets no table of that name; they still count for staleness",
    "params": "every tunable value, with its default",
    "fan_out_by": "run once per value of this key column, in parallel (a whole-table stage omits it)",
    "fan_out_from": "the input whose distinct key values are the keys (default: the first input)",
    "keys_per_task": "most keys one worker task takes (default: the runner's chunk_size); 1 for keys whose cost "
                     "varies a lot, so that no long chunk is left running alone at the end",
    "files": "non-table files it writes (relative paths; glob patterns such as reports/x/*.png)",
    "shared": "names of shared parameters (the stage package's SHARED, stages/__init__.py) the stage reads in its params",
    "choices": "{param: allowed values}",
    "ranges": "{param: [low, high]}",
    "kinds": "{param: JSON kinds it takes}",
    "versions": "distributions whose version decides the outputs",
    "nonempty": "{output: what it means when the output has no row} (e.g. every key excluded): an output left empty "
                "fails the stage before anything of it is saved but its exclusion rows, so nothing downstream is "
                "built from no data",
    "exclusion_key": "the key column its exclusion rows name, for a stage that does not fan out (default: the "
                     "package's EXCLUSION_KEY; a row may name its own key_kind)",
    "partitioned": "true on a stage that fans out: each output is a partitioned table (datasets.PartitionedTable), "
                   "one part per task written by the worker that ran it, so the driver never holds every key's "
                   "rows (tables that grow with the number of keys)",
    "on_demand": "true: left out of a run without targets (minutes of work few runs need); `acqlib run NAME` runs it",
}


def _fail(module: str, what: str) -> None:
    raise StageDeclarationError(f"{module}: {what}")


@dataclass(frozen=True)
class Stage:
    name: str
    module: str
    func: Callable
    inputs: tuple[str, ...]
    outputs: tuple[str, ...]
    optional_inputs: tuple[str, ...] = ()   # inputs among `inputs` read only when they exist
    params: dict = field(default_factory=dict)
    fan_out_by: str | None = None      # the key column it runs once per (trial_id, food, ...), None = whole tables
    fan_out_from: str | None = None    # the input whose distinct key values are the keys
    files: tuple[str, ...] = ()
    columns: dict = field(default_factory=dict)   # {output: [columns]}
    shared: tuple[str, ...] = ()
    shared_defaults: dict = field(default_factory=dict)   # {name: declaration} of the shared values it reads
    choices: dict = field(default_factory=dict)   # {param: allowed values}, checked before a run (pipeline.params)
    ranges: dict = field(default_factory=dict)    # {param: [low, high]}
    kinds: dict = field(default_factory=dict)     # {param: JSON kinds}, where the default's type is too narrow
    versions: tuple[str, ...] = ()                 # distributions whose version decides the outputs (code hash)
    on_demand: bool = False                        # only run when asked for by name (or by what it makes)
    keys_per_task: int | None = None               # most keys per worker task (None: the runner's chunk_size)
    partitioned: bool = False                      # outputs written as parts by the tasks (a fanned-out stage)
    nonempty: dict = field(default_factory=dict)   # {output: message}: the stage fails when that output has no row
    exclusion_key: str | None = None               # what its exclusion rows name (default: the package's key)

    @property
    def excludes(self) -> str:
        """The key kind of this stage's exclusion rows unless a row says its own: the fan-out column, else the
        declared exclusion_key (which defaults to the package's EXCLUSION_KEY)."""
        return self.fan_out_by or self.exclusion_key or "key"

    @property
    def fans_out(self) -> bool:
        return self.fan_out_by is not None

    @classmethod
    def from_module(cls, module_name: str) -> "Stage":
        mod = importlib.import_module(module_name)
        spec = getattr(mod, "STAGE", None)
        if not isinstance(spec, dict):
            _fail(module_name, f"expected a module-level STAGE dict, got {type(spec).__name__}")
        unknown = sorted(set(spec) - set(DECLARATION_KEYS))
        if unknown:
            _fail(module_name, f"unknown STAGE key {unknown[0]!r}; expected one of {', '.join(DECLARATION_KEYS)}")
        for key in ("name", "inputs", "outputs"):
            if key not in spec:
                _fail(module_name, f"STAGE lacks {key!r} ({DECLARATION_KEYS[key]})")
        if not callable(getattr(mod, "run", None)):
            _fail(module_name, "expected a function run(tables, params)")
        name = spec["name"]
        inputs, outputs = list(spec["inputs"]), list(spec["outputs"])
        if not isinstance(name, str) or not name.isidentifier():
            _fail(module_name, f"STAGE name must be an identifier, got {name!r}")
        if name != module_name.rpartition(".")[2]:   # the catalog lists stages by module, importing none
            _fail(module_name, f"STAGE name {name!r} must be the module's name {module_name.rpartition('.')[2]!r}")
        for what, names in (("inputs", inputs), ("outputs", outputs)):
            if not all(isinstance(n, str) for n in names) or len(set(names)) != len(names):
                _fail(module_name, f"STAGE {what} must be distinct names, got {names!r}")
        if set(inputs) & set(outputs):
            _fail(module_name, f"STAGE reads and writes {sorted(set(inputs) & set(outputs))}")
        optional = list(spec.get("optional_inputs", ()))
        if set(optional) - set(inputs):
            _fail(module_name, f"STAGE optional_inputs names {sorted(set(optional) - set(inputs))[0]!r}, which is "
                               f"not one of its inputs")
        params = dict(spec.get("params", {}))
        for what in ("choices", "ranges", "kinds"):
            extra = sorted(set(spec.get(what, {})) - set(params))
            if extra:
                _fail(module_name, f"STAGE {what} names {extra[0]!r}, which is not a parameter")
        for param, allowed in spec.get("choices", {}).items():
            if params[param] not in allowed:
                _fail(module_name, f"default {params[param]!r} of {param!r} is not among its choices {allowed!r}")
        key = spec.get("fan_out_by")
        if key is not None and not (isinstance(key, str) and key):
            _fail(module_name, f"fan_out_by must be a column name, got {key!r}")
        driver = spec.get("fan_out_from") or (inputs[0] if key and inputs else None)
        if key and driver not in inputs:
            _fail(module_name, f"fans out by {key!r} from {driver!r}, which is not one of its inputs {inputs}")
        if not key and "fan_out_from" in spec:
            _fail(module_name, "STAGE has fan_out_from but no fan_out_by")
        per_task = spec.get("keys_per_task")
        if per_task is not None and (not key or not isinstance(per_task, int) or isinstance(per_task, bool)
                                     or per_task < 1):
            _fail(module_name, f"keys_per_task must be a positive int on a stage that fans out, got {per_task!r}")
        if spec.get("partitioned") and not key:
            _fail(module_name, "partitioned is for a stage that fans out (its tasks write the parts)")
        shared = list(spec.get("shared", ()))
        package = importlib.import_module(module_name.rpartition(".")[0] or module_name)
        declared = getattr(package, "SHARED", {})
        for s in shared:
            if s not in declared:
                _fail(module_name, f"STAGE shared names {s!r}, which the package's SHARED does not declare "
                                   f"(declared: {', '.join(declared) or 'none'})")
            if s in params:
                _fail(module_name, f"{s!r} is both a parameter and a shared value; declare it once, in SHARED")
        columns = _declared_columns(mod, outputs)
        extra = sorted(set(columns) - set(outputs))
        if extra:
            _fail(module_name, f"OUTPUT_COLUMNS names {extra[0]!r}, which is not an output")
        nonempty = dict(spec.get("nonempty", {}))
        extra = sorted(set(nonempty) - set(outputs))
        if extra:
            _fail(module_name, f"STAGE nonempty names {extra[0]!r}, which is not an output")
        return cls(name=name, module=module_name, func=mod.run, inputs=tuple(inputs), outputs=tuple(outputs),
                   optional_inputs=tuple(optional),
                   params=params, fan_out_by=key, fan_out_from=driver, files=tuple(spec.get("files", ())),
                   columns={k: list(v) for k, v in columns.items()}, shared=tuple(shared),
                   shared_defaults={s: dict(declared[s]) for s in shared},
                   choices=dict(spec.get("choices", {})), ranges=dict(spec.get("ranges", {})),
                   kinds=dict(spec.get("kinds", {})), versions=tuple(spec.get("versions", ())),
                   on_demand=bool(spec.get("on_demand", False)), keys_per_task=per_task,
                   partitioned=bool(spec.get("partitioned", False)),
                   exclusion_key=spec.get("exclusion_key") or getattr(package, "EXCLUSION_KEY", None),
                   nonempty=nonempty)

    def full_params(self, params: dict | None = None) -> dict:
        """Its defaults, the shared values' defaults, then `params` on top."""
        return {**self.params, **{s: d["default"] for s, d in self.shared_defaults.items()}, **(params or {})}


def _declared_columns(mod, outputs: list[str]) -> dict:
    """The columns of each output (what is written when it has no row), declared beside STAGE: OUTPUT_COLUMNS =
    {output: [...]}, or COLUMNS for a stage with one output."""
    declared = dict(getattr(mod, "OUTPUT_COLUMNS", {}))
    if len(outputs) == 1 and hasattr(mod, "COLUMNS") and outputs[0] not in declared:
        declared[outputs[0]] = list(mod.COLUMNS)
    return declared
