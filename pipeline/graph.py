"""The stage graph, derived: every module of the stage package (default `stages`) that declares a STAGE is a stage,
ordered so that each comes after the stages whose outputs it reads. Adding a stage means adding one module.

The engine names the stage package only as a string: pipeline/ imports nothing from it (import-linter checks that).
"""
from __future__ import annotations

import heapq
import importlib
import pkgutil

from pipeline.stage import STAGE_PACKAGE, Stage, StageDeclarationError

# "exclusions" as an input means the exclusion rows of every stage upstream of the reader.
DERIVED = {"exclusions"}


def stage_modules(package: str = STAGE_PACKAGE) -> list[str]:
    """Names of the package's top-level modules that declare a STAGE (subpackages hold shared code, not stages)."""
    pkg = importlib.import_module(package)
    names = [f"{package}.{info.name}" for info in pkgutil.iter_modules(pkg.__path__) if not info.ispkg]
    return sorted(m for m in names if hasattr(importlib.import_module(m), "STAGE"))


def order(stages: list[Stage]) -> list[Stage]:
    """Topological order by declared inputs and outputs; among stages ready at the same time, by name, so the order
    depends only on the declarations."""
    producer: dict[str, str] = {}
    for st in stages:
        for out in st.outputs:
            if out in producer:
                raise StageDeclarationError(f"artifact {out!r} is produced by both {producer[out]} and {st.name}")
            producer[out] = st.name
    by_name = {st.name: st for st in stages}
    if len(by_name) != len(stages):
        raise StageDeclarationError("two stage modules declare the same stage name")
    needs = {}
    for st in stages:
        for inp in st.inputs:
            if inp not in producer and inp not in source_names() | DERIVED:
                raise StageDeclarationError(f"stage {st.name} reads {inp!r}, which no stage produces")
        needs[st.name] = {producer[i] for i in st.inputs if i in producer}
    users = {name: [s for s, n in needs.items() if name in n] for name in by_name}
    waiting = {name: len(n) for name, n in needs.items()}
    ready = [name for name, n in waiting.items() if n == 0]
    heapq.heapify(ready)
    out = []
    while ready:
        name = heapq.heappop(ready)
        out.append(by_name[name])
        for user in users[name]:
            waiting[user] -= 1
            if waiting[user] == 0:
                heapq.heappush(ready, user)
    if len(out) != len(stages):
        stuck = sorted(set(by_name) - {s.name for s in out})
        raise StageDeclarationError(f"the stages {', '.join(stuck)} read each other's outputs in a cycle")
    return out


def load_stages(package: str = STAGE_PACKAGE) -> list[Stage]:
    return order([Stage.from_module(m) for m in stage_modules(package)])


def declared(name: str, default=None, package: str = STAGE_PACKAGE):
    """A declaration of the stage package (SHARED, SOURCES, EXCLUSION_KEY, LIBRARIES, COMMANDS, ENGINE_HOOKS)."""
    return getattr(importlib.import_module(package), name, default)


def shared_declarations(package: str = STAGE_PACKAGE) -> dict:
    """{name: {"default", "doc", ...}}: the values several stages share, declared once by the stage package."""
    return dict(declared("SHARED", {}, package))


def source_names(package: str = STAGE_PACKAGE) -> set[str]:
    """The inputs no stage produces, as the stage package's SOURCES declares them (pipeline/sources.py); an import
    (a source that "stands_for" a stage output) is not an input by its own name."""
    return {n for n, d in declared("SOURCES", {}, package).items() if "stands_for" not in d}


def resolve(ref: str):
    """"module" or "module:attribute" -> the object (a declaration's reference to domain code)."""
    module, _, attr = ref.partition(":")
    mod = importlib.import_module(module)
    return getattr(mod, attr) if attr else mod


def hook(name: str, package: str = STAGE_PACKAGE):
    """The domain object the stage package names for `name` in its ENGINE_HOOKS ("module" or "module:attribute")."""
    hooks = declared("ENGINE_HOOKS", {}, package)
    if name not in hooks:
        raise StageDeclarationError(f"the stage package {package!r} declares no {name!r} in ENGINE_HOOKS")
    return resolve(hooks[name])


def producers(stages: list[Stage]) -> dict[str, Stage]:
    return {out: st for st in stages for out in st.outputs}
