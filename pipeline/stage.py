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
call it through Stage.call / call_each, as the runner does). It returns one DataFrame per declared output, and may also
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

import fnmatch
import functools
import hashlib
import importlib
import re
import sys
import types
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

STAGE_PACKAGE = "stages"   # the package whose modules are the stages (named as a string: pipeline/ imports none)
# The columns of every exclusion row after the stage package's EXCLUSION_KEY (exclusion_columns)
EXCLUSION_FIELDS = ["key", "key_kind", "stage", "rule", "file", "value", "threshold", "reason"]
ALWAYS_VERSIONED = ("numpy", "pandas", "pyarrow")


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
    "columns": "{output: columns} of each output table (what is written when it has no row)",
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
    "on_demand": "true: left out of a run without targets (minutes of work few runs need); `acqlib run NAME` runs it",
}
RESULT_KEYS = ("exclusions", "files")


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
        shared = list(spec.get("shared", ()))
        package = importlib.import_module(module_name.rpartition(".")[0] or module_name)
        declared = getattr(package, "SHARED", {})
        for s in shared:
            if s not in declared:
                _fail(module_name, f"STAGE shared names {s!r}, which the package's SHARED does not declare "
                                   f"(declared: {', '.join(declared) or 'none'})")
            if s in params:
                _fail(module_name, f"{s!r} is both a parameter and a shared value; declare it once, in SHARED")
        columns = {**_legacy_columns(mod, outputs), **dict(spec.get("columns", {}))}
        extra = sorted(set(columns) - set(outputs))
        if extra:
            _fail(module_name, f"STAGE columns names {extra[0]!r}, which is not an output")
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
                   exclusion_key=spec.get("exclusion_key") or getattr(package, "EXCLUSION_KEY", None),
                   nonempty=nonempty)

    # --- calling a stage on tables (the runner, tests and benchmarks all go through these)

    def check_result(self, result, whole: bool) -> None:
        """A run() result must be a dict of the declared outputs (all of them for a whole-table stage; a fanned-out
        stage may return none for a key it excluded), "exclusions" and declared "files"."""
        if not isinstance(result, dict):
            raise StageError(self.name, "", f"run() returned {type(result).__name__}, expected a dict of tables")
        extra = sorted(set(result) - set(self.outputs) - set(RESULT_KEYS))
        if extra:
            raise StageError(self.name, "", f"run() returned {extra[0]!r}, which is not a declared output "
                                            f"(outputs: {', '.join(self.outputs) or 'none'})")
        missing = [o for o in self.outputs if o not in result]
        if whole and missing:
            raise StageError(self.name, "", f"run() returned no table for {missing}")
        for rel in result.get("files") or {}:
            if not any(fnmatch.fnmatchcase(rel, pattern) for pattern in self.files):
                raise StageError(self.name, "", f"run() wrote {rel!r}, which matches no declared file "
                                                f"({', '.join(self.files) or 'none declared'})")

    def full_params(self, params: dict | None = None) -> dict:
        """Its defaults, the shared values' defaults, then `params` on top."""
        return {**self.params, **{s: d["default"] for s, d in self.shared_defaults.items()}, **(params or {})}

    def call(self, tables: dict, params: dict | None = None) -> dict:
        """run() once on whole tables, with the defaults under `params`; the result checked."""
        from pipeline import fanout
        result = fanout.call(self.name, "", lambda: self.func(tables, self.full_params(params)))
        self.check_result(result, whole=not self.fans_out)
        return result

    def call_each(self, tables: dict, params: dict | None = None, keys: list | None = None) -> dict:
        """run() once per fan-out key on that key's rows (as the runner does it), results joined in key order."""
        from pipeline import fanout
        if not self.fans_out:
            return self.call(tables, params)
        keys = fanout.keys_of(tables, self.fan_out_by, self.fan_out_from) if keys is None else list(keys)
        [(chunk, part, offsets)] = fanout.chunk_items(tables, self.fan_out_by, [keys])
        result = fanout.run_chunk((self.module, self.name, self.full_params(params), chunk, part, offsets))
        self.check_result(result, whole=False)
        return result

    def code_hash(self, readers=()) -> str:
        """Hash of the stage's code: its module, every project module it uses (transitively), the data files those
        modules declare in DATA_FILES (paths relative to the module, e.g. ("foods.toml",)), the modules in `readers`
        (those its input datasets read through: see datasets.Dataset.code_modules), and the versions of the
        libraries that decide its numbers. A file nobody declares is not covered: editing it reruns nothing."""
        names = _project_modules(sys.modules[self.module]) | set(readers)
        h = hashlib.sha256()
        data_files = set()
        for name in sorted(names):
            mod = sys.modules[name]
            h.update(name.encode())
            h.update(_source(mod).encode())
            folder = Path(mod.__file__).parent
            data_files.update((folder / rel, f"{name}:{rel}") for rel in getattr(mod, "DATA_FILES", ()))
        for path, label in sorted(data_files, key=lambda x: x[1]):
            h.update(label.encode())
            h.update(path.read_bytes())
        # Upgrading a library that decides the numbers reruns the stage: every stage writes its tables through
        # numpy/pandas/pyarrow, and declares the rest (e.g. opencv for the image stages) in STAGE["versions"].
        from pipeline.provenance import dist_version
        for dist in sorted({*ALWAYS_VERSIONED, *self.versions}):
            h.update(f"{dist}=={dist_version(dist)}".encode())
        return h.hexdigest()


def _legacy_columns(mod, outputs: list[str]) -> dict:
    """Output columns a module declares beside STAGE: OUTPUT_COLUMNS = {output: [...]}, or COLUMNS for one output."""
    declared = dict(getattr(mod, "OUTPUT_COLUMNS", {}))
    if len(outputs) == 1 and hasattr(mod, "COLUMNS") and outputs[0] not in declared:
        declared[outputs[0]] = list(mod.COLUMNS)
    return declared


def _source(module: types.ModuleType) -> str:
    return Path(module.__file__).read_text()


_FROM_IMPORT = re.compile(r"^[ \t]*from[ \t]+([A-Za-z_][\w.]*)[ \t]+import[ \t]+(\([^)]*\)|[^\n]*)", re.M)
_IMPORT = re.compile(r"^[ \t]*import[ \t]+([^\n]*)", re.M)


def _names(text: str) -> list[str]:
    """`a.b as c, d` or `(x,\n y as z,)` -> the imported names (comments and aliases dropped)."""
    text = re.sub(r"#[^\n]*", "", text).strip().strip("()")
    return [part.split()[0] for part in text.split(",") if part.split()]


@functools.lru_cache(maxsize=None)
def _import_names(source: str) -> frozenset[str]:
    """Every module name an import statement in `source` names, at any depth (in functions, blocks, match cases):
    read from the import lines themselves, which costs a fraction of parsing the module (ast.parse of the ~40
    modules the stages share was a fifth of a no-op run). Relative imports are not followed, as before. A line in a
    docstring that reads like an import counts too: it can only add a module to a hash, never drop one."""
    source = source.replace("\\\n", " ")   # backslash continuations
    names = set()
    for m in _FROM_IMPORT.finditer(source):
        module = m.group(1)
        names.add(module)
        names.update(f"{module}.{n}" for n in _names(m.group(2)))   # `from stages.common import schema`
    for m in _IMPORT.finditer(source):
        names.update(_names(m.group(1).split(";")[0]))
    return frozenset(names)


def _imported_stage_modules(module: types.ModuleType) -> set[str]:
    """stages.* modules named by the module's import statements (so imported constants count too)."""
    names = _import_names(_source(module))
    # A package (stages.common) is only a namespace here: its attributes are whatever submodules happen to be loaded.
    return {n for n in names if n.startswith(STAGE_PACKAGE + ".") and n in sys.modules
            and not hasattr(sys.modules[n], "__path__")}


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
            if isinstance(ref, str) and ref.startswith(STAGE_PACKAGE + ".") \
                    and not hasattr(sys.modules.get(ref), "__path__"):
                refs.add(ref)
        todo.extend(refs - seen)
    return seen
