"""Calling a stage on tables: once on whole tables (call) or once per fan-out key (call_each), as the runner does,
the result checked against the declaration. The runner, tests and benchmarks all go through these."""
from __future__ import annotations

import fnmatch

from pipeline import fanout
from pipeline.stage import Stage, StageError

RESULT_KEYS = ("exclusions", "files")   # what a run() result may hold beside its declared outputs


def check_result(stage: Stage, result, whole: bool) -> None:
    """A run() result must be a dict of the declared outputs (all of them for a whole-table stage; a fanned-out
    stage may return none for a key it excluded), "exclusions" and declared "files"."""
    if not isinstance(result, dict):
        raise StageError(stage.name, "", f"run() returned {type(result).__name__}, expected a dict of tables")
    extra = sorted(set(result) - set(stage.outputs) - set(RESULT_KEYS))
    if extra:
        raise StageError(stage.name, "", f"run() returned {extra[0]!r}, which is not a declared output "
                                         f"(outputs: {', '.join(stage.outputs) or 'none'})")
    missing = [o for o in stage.outputs if o not in result]
    if whole and missing:
        raise StageError(stage.name, "", f"run() returned no table for {missing}")
    for rel in result.get("files") or {}:
        if not any(fnmatch.fnmatchcase(rel, pattern) for pattern in stage.files):
            raise StageError(stage.name, "", f"run() wrote {rel!r}, which matches no declared file "
                                             f"({', '.join(stage.files) or 'none declared'})")


def call(stage: Stage, tables: dict, params: dict | None = None) -> dict:
    """run() once on whole tables, with the defaults under `params`; the result checked."""
    result = fanout.call(stage.name, "", lambda: stage.func(tables, stage.full_params(params)))
    check_result(stage, result, whole=not stage.fans_out)
    return result


def call_each(stage: Stage, tables: dict, params: dict | None = None, keys: list | None = None) -> dict:
    """run() once per fan-out key on that key's rows (as the runner does it), results joined in key order."""
    if not stage.fans_out:
        return call(stage, tables, params)
    keys = fanout.keys_of(tables, stage.fan_out_by, stage.fan_out_from) if keys is None else list(keys)
    [(chunk, part, offsets)] = fanout.chunk_items(tables, stage.fan_out_by, [keys])
    result = fanout.run_chunk((stage.module, stage.name, stage.full_params(params), chunk, part, offsets))
    check_result(stage, result, whole=False)
    return result
