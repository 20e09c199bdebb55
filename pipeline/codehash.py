"""The code hash that makes a stage stale: its module, every module of the stage package it uses (transitively), the
data files those modules declare, the code its inputs read through, and the versions of the libraries that decide
its numbers."""
from __future__ import annotations

import functools
import hashlib
import re
import sys
import types
from pathlib import Path

from pipeline import provenance
from pipeline.stage import STAGE_PACKAGE, Stage

ALWAYS_VERSIONED = ("numpy", "pandas", "pyarrow")   # every stage writes its tables through them


def code_hash(stage: Stage, readers=()) -> str:
    """Hash of the stage's code: its module, every project module it uses (transitively), the data files those
    modules declare in DATA_FILES (paths relative to the module, e.g. ("foods.toml",)), the modules in `readers`
    (those its input datasets read through: see datasets.Dataset.code_modules), and the versions of the
    libraries that decide its numbers. A file nobody declares is not covered: editing it reruns nothing."""
    return _modules_hash(_project_modules(sys.modules[stage.module]) | set(readers), stage.versions)


def object_hash(obj) -> str:
    """The code hash of a function (or module) of the stage package, as code_hash takes a stage's: its module, the
    project modules that one uses (transitively), their data files and the versions of numpy, pandas and pyarrow
    (e.g. the exclusion summary hook's, so its remembered result stands only for the same code)."""
    module = obj.__name__ if isinstance(obj, types.ModuleType) else obj.__module__
    return _modules_hash(_project_modules(sys.modules[module]), ())


def _modules_hash(names: set[str], versions) -> str:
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
    for dist in sorted({*ALWAYS_VERSIONED, *versions}):
        h.update(f"{dist}=={provenance.dist_version(dist)}".encode())
    return h.hexdigest()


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
