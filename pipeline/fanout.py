"""Fan-out of a stage over a key (a trial, a food, a rollout): slicing the input tables by key, calling the stage once
per key, and joining the per-key results in key order. The runner sends chunks of keys to workers with these; tests
and benchmarks call a stage per key through invoke.call_each, which uses the same code in-process.
"""
from __future__ import annotations

import contextlib
import gc
import importlib
import sys

import numpy as np
import pandas as pd
from threadpoolctl import ThreadpoolController

from pipeline.stage import StageError

_NO_ROWS = np.array([], dtype=np.intp)


def concat(frames: list[pd.DataFrame]) -> pd.DataFrame:
    """Row-wise concatenation in order; empty frames are dropped (their dtypes must not widen the others')."""
    frames = [f for f in frames if f is not None]
    nonempty = [f for f in frames if len(f)]
    if nonempty:
        return pd.concat(nonempty, ignore_index=True)
    return frames[0].iloc[0:0].reset_index(drop=True) if frames else pd.DataFrame()


def merge(results: list[dict]) -> dict:
    """Per-key results as one result: each table concatenated in key order, "files" merged.

    A table no key returned stays absent, so concatenating chunk results equals concatenating the per-key results
    they replace."""
    out = {name: concat([r.get(name) for r in results])
           for name in dict.fromkeys(n for r in results for n in r if n != "files")}
    files = {rel: data for r in results for rel, data in sorted((r.get("files") or {}).items())}
    if files:
        out["files"] = files
    return out


def keys_of(tables: dict, key: str, driver: str) -> list:
    """The fan-out keys: the sorted distinct values of `key` in the driver table."""
    df = tables[driver]
    return sorted(df[key].dropna().unique().tolist()) if key in df else []


def chunk_items(tables: dict, key: str, chunks: list[list]) -> list[tuple[list, dict, dict]]:
    """(keys, tables, offsets) per chunk: every table holding the key cut to the chunk's rows (one slice per chunk and
    table, not one per key), with each key's (starts, stops) in that cut; other tables go whole."""
    groups = {name: (df.groupby(key, sort=False).indices if key in df.columns else None)
              for name, df in tables.items()}
    items = []
    for chunk in chunks:
        part, offsets = {}, {}
        for name, df in tables.items():
            idx = groups[name]
            if idx is None:
                part[name], offsets[name] = df, None
                continue
            rows = [idx.get(k, _NO_ROWS) for k in chunk]
            part[name], offsets[name] = _cut(df, rows)
        items.append((chunk, part, offsets))
    return items


def _cut(df: pd.DataFrame, rows: list[np.ndarray]) -> tuple[pd.DataFrame, tuple[np.ndarray, np.ndarray]]:
    """The rows of a chunk's keys (rows[i]: key i's row numbers, ascending) as one frame, and each key's (start, stop)
    in it. Tables the runner wrote are in key order, so this is nearly always one view from the chunk's first row to
    its last (rows of keys outside the chunk, such as excluded trials, stay in it unread); otherwise the rows are
    taken in key order."""
    lens = np.array([len(r) for r in rows], dtype=np.intp)
    firsts = np.array([r[0] if len(r) else -1 for r in rows], dtype=np.intp)
    lasts = np.array([r[-1] if len(r) else -1 for r in rows], dtype=np.intp)
    have = lens > 0
    if not have.any():
        return _rows(df, 0, 0), (np.zeros(len(rows), np.intp), np.zeros(len(rows), np.intp))
    first, last, count = firsts[have], lasts[have], lens[have]
    if ((last - first + 1) == count).all() and (first[1:] > last[:-1]).all():  # each key one run, runs in key order
        lo, hi = int(first[0]), int(last[-1]) + 1
        starts = np.where(have, firsts - lo, 0)
        return _rows(df, lo, hi), (starts, starts + lens)
    stops = np.cumsum(lens)
    return df.take(np.concatenate(rows)).reset_index(drop=True), (stops - lens, stops)


_controller: list = [None, -1]  # the process's ThreadpoolController and len(sys.modules) when it was made


def one_thread():
    """Every loaded BLAS / OpenMP pool limited to one thread, as threadpool_limits(1) does, but without its scan of
    the process's shared libraries on every call (~2.5 ms, once per task): the scan is redone only when modules were
    imported since the last one (a native library comes with an import)."""
    if _controller[0] is None or _controller[1] != len(sys.modules):
        _controller[1] = len(sys.modules)
        _controller[0] = ThreadpoolController()
    return _controller[0].limit(limits=1)


# Per-key pandas work allocates many short-lived containers. At the collector's default gen-0 threshold (700) a
# paper-size extraction ran ~1300 collections, 11 of them full ones walking the whole heap: 0.75 s of the run, measured
# with gc.callbacks; 0.09 s at this threshold. Reference counting still frees everything at once; only reference cycles
# wait a little longer.
GC_GEN0_THRESHOLD = 10_000


@contextlib.contextmanager
def fewer_collections():
    """The cyclic collector's gen-0 threshold raised to GC_GEN0_THRESHOLD while stage work runs, then restored."""
    old = gc.get_threshold()
    gc.set_threshold(max(old[0], GC_GEN0_THRESHOLD), *old[1:])
    try:
        yield
    finally:
        gc.set_threshold(*old)


def _rows(df: pd.DataFrame, start: int, stop: int) -> pd.DataFrame:
    """df.iloc[start:stop].reset_index(drop=True), at half its cost: the slice is a new frame (a view, copy-on-write),
    so it takes the new RangeIndex itself instead of being copied once more by reset_index."""
    part = df.iloc[start:stop]
    part.index = pd.RangeIndex(stop - start)
    return part


def call(stage_name: str, key: str, work):
    """work(), with any error turned into a StageError that names the stage and the key."""
    try:
        return work()
    except StageError:
        raise
    except Exception as exc:  # noqa: BLE001 - re-raised with context
        raise StageError(stage_name, key, f"{type(exc).__name__}: {exc}") from exc


class Parts:
    """A partitioned input (datasets.PartitionedTable) as a task receives it: the folder and the parts that hold the
    task's keys; read on the worker, only those keys' rows (so the driver never holds the whole table)."""

    def __init__(self, folder, parts: list[dict], key: str):
        self.folder, self.parts, self.key = str(folder), parts, key

    def paths(self) -> list:
        from pipeline import fs
        return [fs.path(self.folder) / p["file"] for p in self.parts]

    def load(self, keys: list) -> pd.DataFrame:
        from pipeline import datasets, fs
        return datasets.PartitionedTable(fs.path(self.folder), {"key": self.key, "parts": self.parts}).load(keys=keys)


class Out:
    """Where a task writes its outputs as parts of partitioned tables: the artifact root, the task's position (the
    part's number), the fan-out key, the names of the outputs."""

    def __init__(self, root, position: int, key: str, outputs: list[str]):
        self.root, self.position, self.key, self.outputs = str(root), position, key, list(outputs)

    def write(self, result: dict) -> dict:
        """The result with each non-empty output table written as a part and replaced by what the index records
        of it (under "parts"); empty tables stay (the driver needs their columns only if no part has a row)."""
        from pipeline import fs, store
        names = [n for n in self.outputs if result.get(n) is not None and len(result[n])]
        records = store.write_parts([(store.parts_dir(fs.path(self.root), n), self.position, result.pop(n), self.key)
                                     for n in names])
        if names:
            result["parts"] = dict(zip(names, records))
        return result


def _resolve_parts(tables: dict, offsets: dict, keys: list, key: str) -> tuple[dict, dict]:
    """The task's tables with every Parts input read (only the task's keys) and cut as chunk_items cuts tables."""
    if not any(isinstance(t, Parts) for t in tables.values()):
        return tables, offsets
    tables, offsets = dict(tables), dict(offsets)
    from pipeline import store   # every remote part the task reads, fetched in one round first
    store.fetch_parts([p for t in tables.values() if isinstance(t, Parts) for p in t.paths()])
    for name, t in list(tables.items()):
        if isinstance(t, Parts):
            df = t.load(keys)
            idx = df.groupby(key, sort=False).indices
            tables[name], offsets[name] = _cut(df, [idx.get(k, _NO_ROWS) for k in keys])
    return tables, offsets


def run_chunk(item):
    """One task: the stage once per key of a chunk, each call on that key's rows only (the stage contract); with an
    Out, its output tables written as parts on this worker."""
    module, name, params, keys, tables, offsets, *rest = item
    out = rest[0] if rest else None
    run = importlib.import_module(module).run
    if out is not None:
        tables, offsets = _resolve_parts(tables, offsets, keys, out.key)
    results = []
    # One BLAS thread in every stage call, whatever the scheduler: a threaded BLAS reduction (a long dot product)
    # sums in an order set by its thread count, and dask workers run with 1 thread (distributed even sets
    # OPENBLAS_NUM_THREADS=1 in the environment of the process that starts a cluster), so results would otherwise
    # differ between schedulers in the last bit.
    with one_thread(), fewer_collections():
        for i, key in enumerate(keys):
            # A key's rows are contiguous in the chunk: slicing is a cheap view (copy-on-write keeps it safe).
            part = {t: df if offsets[t] is None else _rows(df, int(offsets[t][0][i]), int(offsets[t][1][i]))
                    for t, df in tables.items()}
            results.append(call(name, str(key), lambda: run(part, params)))
    merged = merge(results)
    return out.write(merged) if out is not None else merged


def run_sources(item):
    """One task of a stage fanning out over a folder (datasets.DirectorySource): read each item it discovered with
    the folder's reader module and run the stage on the item's tables."""
    from pipeline import graph
    module, name, reader, found, params, *rest = item
    out = rest[0] if rest else None
    reader = graph.resolve(reader)
    read = reader.read
    run = importlib.import_module(module).run
    if hasattr(reader, "prefetch"):   # a reader may fetch the task's objects together first (raw.prefetch)
        found = reader.prefetch(found)
    with one_thread(), fewer_collections():  # as in run_chunk
        merged = merge([call(name, source["path"], lambda s=source: run(read(s, params), params))
                        for source in found])
    return out.write(merged) if out is not None else merged
