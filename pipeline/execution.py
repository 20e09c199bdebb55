"""Execution: a stale stage run on its inputs (whole tables, or fanned out over its keys on the executor, each
finished task kept in the run cache), its outputs, exclusion rows and files written atomically and recorded in the
lock; or a cached run of it restored.

A mixin of runner.Runner: it reads the run's configuration, catalog, hash cache, lock, run cache, log and the
Staleness methods."""
from __future__ import annotations

import json
import time

import pandas as pd

from pipeline import cache as run_cache, datasets, fanout, invoke, store
from pipeline.execute import Executor
from pipeline.stage import Stage, StageError, exclusion_columns, exclusion_key
from pipeline.values import canonical


def keyed_exclusions(exc: pd.DataFrame, stage: Stage) -> pd.DataFrame:
    """A stage's exclusion rows as saved: the key (a row's "key", else its value in the package's EXCLUSION_KEY
    column), its kind (a row's own, else the stage's: Stage.excludes), the EXCLUSION_KEY column on rows of that kind
    only, the stage's name; every column as text, a missing value as ""."""
    exc = exc.copy()
    main = exclusion_key()
    key = exc["key"] if "key" in exc else pd.Series(None, index=exc.index, dtype=object)
    if main in exc:
        key = key.where(key.notna() & (key.astype(str) != ""), exc[main])
    exc["key"] = key
    kind = exc["key_kind"] if "key_kind" in exc else pd.Series(None, index=exc.index, dtype=object)
    exc["key_kind"] = kind.where(kind.notna() & (kind.astype(str) != ""), stage.excludes)
    if main:
        exc[main] = exc["key"].where(exc["key_kind"] == main, "")
    exc = exc.reindex(columns=exclusion_columns())
    exc["stage"] = stage.name
    # cast first: pandas refuses "" as a float column's fill
    return exc.astype(object).where(exc.notna(), "").astype(str)


class Execution:
    def _load_inputs(self, stage: Stage, by: str | None = None) -> dict:
        """Every input's table; an optional input that does not exist is left out. by: the stage's fan-out key; an
        input partitioned by it is not loaded (its PartitionedTable comes instead: each task reads its own keys)."""
        tables = {}
        for name in stage.inputs:
            ds = self.input(name, stage)
            if name not in stage.optional_inputs or ds.exists():
                tables[name] = ds if by and isinstance(ds, datasets.PartitionedTable) and ds.key == by \
                    else ds.load()
        return tables

    def _parts_exist(self, result) -> bool:
        """Every part a (cached) task result names is still there."""
        return all((store.parts_dir(self.cfg.data, name) / p["file"]).exists()
                   for name, p in (result.get("parts") or {}).items())

    def _chunks(self, keys: list, stage: Stage) -> list[list]:
        per_task = max(1, min(stage.keys_per_task or self.cfg.chunk_size, len(keys) // max(self.cfg.min_tasks, 1)))
        return [keys[i:i + per_task] for i in range(0, len(keys), per_task)]

    def _map_cached(self, stage: Stage, executor: Executor, func, items: list, keys: list[list], label: str,
                    stage_key: str | None) -> list:
        """executor.map(func, items), each task's result kept in the run cache as it finishes, and the tasks an
        interrupted run of the same stage (same code, parameters and inputs) finished taken from there: a rerun
        resumes at the first unfinished task. keys: the fan-out keys each item holds."""
        sizes = [len(k) for k in keys]
        if stage_key is None or len(items) < 2:
            return executor.map(func, items, sizes=sizes, label=label)
        tkeys = [run_cache.task_key(stage_key, k) for k in keys]
        cached = {}
        for i, tk in enumerate(tkeys):
            hit = self.run_cache.task_get(stage_key, tk)
            if hit is not None and self._parts_exist(hit):
                cached[i] = hit
        todo = [i for i in range(len(items)) if i not in cached]
        if cached:
            self.log(f"  {stage.name}: resuming: {len(cached)} of {len(items)} tasks finished by an earlier run "
                     f"are taken from the run cache")

        def keep(j, result):
            self.run_cache.task_put(stage_key, tkeys[todo[j]], result)

        fresh = executor.map(func, [items[i] for i in todo], sizes=[sizes[i] for i in todo], label=label,
                             on_result=keep, done_before=sum(sizes[i] for i in cached), total=sum(sizes))
        out = dict(cached)
        out.update(zip(todo, fresh))
        self._tasks_resumed = len(cached)
        return [out[i] for i in range(len(items))]

    def _execute(self, stage: Stage, executor: Executor, stage_key: str | None = None) -> tuple[list[dict], int, int]:
        """(results, keys, tasks): one result per task (a chunk of keys), in key order."""
        params = self.call_params(stage)
        if not stage.fans_out:
            return [invoke.call(stage, self._load_inputs(stage), params)], 1, 1
        driver = self.input(stage.fan_out_from, stage)
        if isinstance(driver, datasets.DirectorySource):  # a folder: each item read on the worker that runs it
            chunks = self._chunks(driver.load(), stage)
            items = [(stage.module, stage.name, driver.reader_name, chunk, params,
                      fanout.Out(self.cfg.data, i, stage.fan_out_by, stage.outputs) if stage.partitioned else None)
                     for i, chunk in enumerate(chunks)]
            n = sum(map(len, chunks))
            what = getattr(driver.reader(), "WHAT", "items")
            results = self._map_cached(stage, executor, fanout.run_sources, items,
                                       [[s.get("path", "") for s in c] for c in chunks],
                                       f"{stage.name} ({n} {what}, {len(items)} tasks)", stage_key)
        else:
            key = stage.fan_out_by
            tables = self._load_inputs(stage, by=key)
            parted = {n: t for n, t in tables.items() if isinstance(t, datasets.PartitionedTable)}
            loaded = {n: t for n, t in tables.items() if n not in parted}
            keys = parted[stage.fan_out_from].keys() if stage.fan_out_from in parted else \
                fanout.keys_of(loaded, key, stage.fan_out_from)
            items = []
            for i, (chunk, part, offsets) in enumerate(fanout.chunk_items(loaded, key, self._chunks(keys, stage))):
                for n, t in parted.items():   # read on the worker: only the parts holding the chunk's keys
                    # (none holds them: the first part, for the table's columns; no row of it is a chunk key's)
                    part[n], offsets[n] = fanout.Parts(t.folder, t.parts_for(chunk) or t.index()["parts"][:1],
                                                       key), None
                part = {n: part[n] for n in tables}   # in the declared order of the inputs
                items.append((stage.module, stage.name, params, chunk, part, offsets,
                              fanout.Out(self.cfg.data, i, key, stage.outputs) if stage.partitioned else
                              fanout.Out(self.cfg.data, i, key, [])))
            n = len(keys)
            results = self._map_cached(stage, executor, fanout.run_chunk, items, [it[3] for it in items],
                                       f"{stage.name} ({n} {key}s, {len(items)} tasks)", stage_key)
        for r in results:  # what each task returned, checked as invoke.call checks a whole-table result
            invoke.check_result(stage, {k: v for k, v in r.items() if k != "parts"}, whole=False)
        return results, n, len(items)

    def run_stage(self, stage: Stage, executor: Executor, reasons: list[str]) -> dict:
        t0 = time.perf_counter()
        # The code and inputs are hashed before the stage runs: an edit made while it runs must leave it stale,
        # not record the new code against outputs of the old.
        code, inputs = self.code_hash(stage), {n: self.input_hash(n, stage) for n in stage.inputs}
        key = self.cache_key(stage, code, inputs) if self.cfg.use_cache else None
        self._tasks_resumed = 0
        results, n_keys, n_tasks = self._execute(stage, executor, key)
        record = {"stage": stage.name, "ran": True, "reasons": reasons, "keys": n_keys, "tasks": n_tasks,
                  "tasks_resumed": self._tasks_resumed, "scheduler": executor.description,
                  "params": self.call_params(stage),
                  "param_sources": {k: v for k, v in self.param_sources(stage).items() if v != "default"},
                  "code": code, "inputs": inputs, "outputs": {}, "files": {}}
        # (results are checked: undeclared tables or files are errors, never dropped silently)
        exc = keyed_exclusions(fanout.concat([r.get("exclusions") for r in results]), stage)
        record["excluded"] = {"keys": {k: int(n) for k, n in exc.groupby("key_kind")["key"].nunique().items()},
                              "by_rule": {k: int(v) for k, v in exc["rule"].value_counts().sort_index().items()}}
        parts_written = {}
        for name in stage.outputs:
            # A partitioned stage's tables: each task wrote its part; only the index is written here, so the driver
            # never holds every key's rows. Any other stage's table is one Parquet file.
            parts = [r["parts"][name] for r in results if name in (r.get("parts") or {})]
            table = self.catalog.table(name, partitioned=stage.partitioned)
            if not parts:
                df = fanout.concat([r.get(name) for r in results])
                if df.columns.empty:  # every key excluded: still write the table's columns, so readers see them
                    df = pd.DataFrame(columns=stage.columns.get(name, []))
                if not stage.partitioned:
                    record["outputs"][name] = {"hash": table.save(df), "rows": len(df), "path": str(table.path)}
                    continue
                parts = [store.write_part(table.folder, 0, df, stage.fan_out_by)]
            by = stage.fan_out_by if all(p["keys"] is not None for p in parts) else None
            record["outputs"][name] = {"hash": table.commit(parts, by), "rows": sum(p["rows"] for p in parts),
                                       "path": str(table.folder), "parts": len(parts)}
            parts_written.update(table.part_paths())
            self.cache.wrote_table(table.folder, record["outputs"][name]["hash"])
        exc_hash = self.catalog.exclusions(stage.name).save(exc)
        empty = [name for name in stage.nonempty if not record["outputs"][name]["rows"]]
        if empty:   # its tables are saved, to be read, but not recorded in the lock: the stage stays stale, and fails
            by_rule = ", ".join(f"{r} {n}" for r, n in sorted(record["excluded"]["by_rule"].items(),  # again
                                                              key=lambda kv: -kv[1])[:5])
            n = sum(record["excluded"]["keys"].values())
            raise StageError(stage.name, "", f"{stage.nonempty[empty[0]]}: {n} excluded"
                             f"{f' ({by_rule})' if by_rule else ''}; nothing after {stage.name} was built or "
                             f"changed; `acqlib show exclusions` lists the rows")
        for r in results:
            record["files"].update(self.catalog.files.save(dict(sorted((r.get("files") or {}).items()))))
        # Files this stage wrote last time but not now (e.g. the PNGs of trials no longer sampled) would linger
        # unlinked; remove them, but only when they are still exactly what the stage wrote.
        for rel, digest in (self.lock["stages"].get(stage.name) or {}).get("files", {}).items():
            if rel not in record["files"]:
                self.catalog.files.remove(rel, digest, self.cache)
        record["wall_time_s"] = round(time.perf_counter() - t0, 3)
        self.lock["stages"][stage.name] = {
            "code": record["code"], "params": json.loads(canonical(record["params"])), "inputs": record["inputs"],
            "outputs": {n: o["hash"] for n, o in record["outputs"].items()}, "exclusions": exc_hash,
            "files": record["files"],
        }
        # Remember the new files' hashes now, so the next run finds everything cached and need not rewrite the lock;
        # they are the hashes of the bytes just written, so nothing is read back.
        written = {self.catalog.files.path(rel): digest for rel, digest in record["files"].items()}
        written[self.catalog.exclusions(stage.name).path] = exc_hash
        written.update({self.catalog.dataset(n).path: o["hash"] for n, o in record["outputs"].items()})
        written.update(parts_written)
        for path, digest in written.items():
            self.cache.remember(path, digest)
        store.save_lock(self.cfg.data, self.lock)  # after every stage, so an interrupted run keeps finished stages
        if key is not None:
            self._keep(stage, key, record)
        return record

    def _keep(self, stage: Stage, key: str, record: dict) -> None:
        """Put a stage run that just finished into the run cache (its outputs, exclusion rows and files)."""
        entry = self.lock["stages"][stage.name]
        paths = {f"outputs/{n}": (self.catalog.dataset(n).path, h) for n, h in entry["outputs"].items()}
        for n in entry["outputs"]:   # a partitioned table: its parts too (restore finds them from its index)
            ds = self.catalog.dataset(n)
            if isinstance(ds, datasets.PartitionedTable):
                paths.update({f"outputs/{n}/{p.name}": (p, h) for p, h in ds.part_paths().items()})
        paths["exclusions"] = (self.catalog.exclusions(stage.name).path, entry["exclusions"])
        paths.update({f"files/{rel}": (self.catalog.files.path(rel), h) for rel, h in entry["files"].items()})
        cache_entry = {"stage": stage.name, "lock": json.loads(json.dumps(entry)), "excluded": record["excluded"],
                       "rows": {n: o["rows"] for n, o in record["outputs"].items()},
                       "wall_time_s": record["wall_time_s"]}
        self.run_cache.later(self._keep_now, key, cache_entry, paths)   # the next stage need not wait for the copies
        self._cache_grew = True

    def _keep_now(self, key: str, entry: dict, paths: dict) -> None:
        if self.run_cache.put(key, entry, paths):
            self.run_cache.tasks_done(key)   # after every task result the stage handed over: one thread, in order

    def restore(self, stage: Stage, entry: dict) -> dict | None:
        """Put a cached run's outputs, exclusion rows and files back (each written atomically, only where the bytes
        differ) and record it in the lock as if it had just run; None (nothing written) when an object is missing
        or damaged."""
        lock_entry = entry["lock"]
        targets, indexes = {}, {}
        for n, h in lock_entry["outputs"].items():
            blob = self.run_cache.read(h)
            if blob is None:
                return None
            if blob[:4] == b"PAR1":   # a single Parquet file
                targets[self.catalog.table(n, partitioned=False).path] = h
                continue
            table = self.catalog.table(n, partitioned=True)   # a partitioned table's index: its parts first
            indexes[n] = (table, json.loads(blob))
            targets.update({table.folder / p["file"]: p["sha256"] for p in indexes[n][1]["parts"]})
        targets[self.catalog.exclusions(stage.name).path] = lock_entry["exclusions"]
        targets.update({self.catalog.files.path(rel): h for rel, h in lock_entry["files"].items()})
        data = {}
        for path, digest in targets.items():
            if self.cache(path) == digest:
                continue   # already there, byte for byte
            blob = self.run_cache.read(digest)
            if blob is None:
                return None
            data[path] = blob
        for path, blob in data.items():
            store.write_atomic(path, blob)
        for table, index in indexes.values():   # the index last: it commits the parts
            table.commit(index["parts"], index.get("key"))
            targets[table.path] = lock_entry["outputs"][table.folder.name]
            self.cache.wrote_table(table.folder, targets[table.path])
        for path, digest in targets.items():
            self.cache.remember(path, digest)
        for rel, digest in (self.lock["stages"].get(stage.name) or {}).get("files", {}).items():
            if rel not in lock_entry["files"]:
                self.catalog.files.remove(rel, digest, self.cache)
        self.lock["stages"][stage.name] = json.loads(json.dumps(lock_entry))
        store.save_lock(self.cfg.data, self.lock)
        return {"stage": stage.name, "ran": False, "restored": True, "rows": entry.get("rows", {}),
                "excluded": entry.get("excluded"), "written": len(data)}

    def cached(self, stage: Stage) -> dict | None:
        """The run cache's entry for the stage as this run would run it (None: not cached, or caching is off)."""
        if not self.cfg.use_cache or stage.name in self.cfg.force:
            return None
        return self.run_cache.get(self.cache_key(stage))

    def _import(self, name: str, source) -> dict:
        """An import (`--schema-csv`) read and saved as the table it stands in for; its manifest entry."""
        df = source.load()
        return {"stage": source.name, "ran": True, "inputs": {source.name: str(source.path)},
                "outputs": {name: {"hash": self.catalog.dataset(name).save(df), "rows": len(df)}}}
