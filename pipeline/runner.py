"""The make-style runner: decides which stages are stale (content hashes, like DVC's lock file), runs them, writes
artifacts atomically, and records every run in a manifest.

Every name a stage reads or writes is a dataset of the run's catalog (config.run_catalog; the kinds are in
pipeline/datasets.py): the runner loads, saves and hashes through it and knows no recordings, CSV imports or report
folders itself.

A stage is stale when it never ran, its code changed, a parameter changed, an input's content changed, or one of its
outputs is missing or was modified. Up-to-date stages are not touched; a stage that reruns but produces byte-identical
outputs leaves the files (and so its descendants) alone.
"""
from __future__ import annotations

import json
import os
import time
from datetime import datetime, timezone

import pandas as pd

from pipeline import cache as run_cache, datasets, fanout, graph, provenance, store
from pipeline.config import RunConfig, run_catalog, run_info, writes_pages
from pipeline.execute import Executor
from pipeline.planning import Plan
from pipeline.stage import Stage, StageError, exclusion_columns, exclusion_key
from pipeline.values import CONTEXT, SHARED, UsageError, canonical, check_values, parse_override, suggest

__all__ = ["RunConfig", "Runner", "UsageError", "keyed_exclusions", "parse_override", "run_catalog"]


# ---------------------------------------------------------------- the runner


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


class Runner:
    def __init__(self, cfg: RunConfig, log=print, verbose: bool = False):
        self.cfg = cfg
        self.log = log
        self.verbose = verbose   # also log the stages that are up to date
        self._cache_grew = False
        stages = graph.load_stages()
        self.order = [s.name for s in stages]  # recorded in the lock, so the catalog need not import stages
        self._reload_lock()
        self.graph = Plan(stages, self.catalog.imports)   # without the stages an import replaces
        self.stages, self.by_name = self.graph.stages, self.graph.by_name
        self.producer, self.bypassed = self.graph.producer, self.graph.bypassed
        self.shared = graph.shared_declarations()
        self.all_stages = {s.name: s for s in stages}   # the workspace file may set a bypassed stage's parameters
        settings = cfg.settings
        check_values(settings.parameters, self.all_stages, self.shared,
                     lambda st, p: f"{settings.where(st, p)}: parameters", file=True)
        check_values(cfg.overrides, self.by_name, self.shared)
        self.run_cache = run_cache.RunCache(cfg.data, settings.cache_max_bytes
                                            if settings.cache_max_bytes is not None else run_cache.DEFAULT_MAX_BYTES)
        for name in cfg.force:
            if name not in self.by_name:
                raise UsageError(f"--force names unknown stage {name!r}{suggest(name, self.by_name)}")

    # --- graph

    def params(self, stage: Stage) -> dict:
        """Its parameters as this run uses them: defaults, the shared values it reads, then the workspace file's
        values, then --set overrides."""
        out = stage.full_params()
        for layer in (self.cfg.settings.parameters, self.cfg.overrides):
            shared = layer.get(SHARED, {})
            out.update({s: shared[s] for s in stage.shared if s in shared})
            out.update(layer.get(stage.name, {}))
        return out

    def call_params(self, stage: Stage) -> dict:
        """params(stage), and for a stage that writes report pages (files under "reports/") the run's context under
        CONTEXT: what the pages were made from (the stage package's "run_context" hook says it in its words). It is a
        parameter like the others: a page made from other data, parameters or code is stale."""
        params = self.params(stage)
        if writes_pages(stage):
            params[CONTEXT] = self.run_context()
        return params

    def run_context(self) -> dict:
        """The data root, the recordings, the parameters that differ from the defaults (and where they were set),
        the commit, and what the stage package adds from the artifacts (computed once per run, when first needed:
        after the stages before the first report ran)."""
        if self._context is None:
            changed = {}
            for st in self.stages:
                sources = self.param_sources(st)
                values = self.params(st)
                for name, src in sources.items():
                    if src == "default":
                        continue
                    label = f"shared.{name}" if name in st.shared else f"{st.name}.{name}"
                    changed[label] = {"value": values[name], "source": "--set" if src == "--set" else "workspace file"}
            info = run_info(self.cfg, self.catalog, changed)
            try:
                describe = graph.hook("run_context")
            except Exception:  # noqa: BLE001 - a stage package without the hook: the engine's part only
                describe = None

            def load(name, columns=None):
                ds = self.catalog.dataset(name)
                return ds.load(columns) if ds.exists() else None

            def param(stage, name):
                return self.params(self.all_stages[stage]).get(name) if stage in self.all_stages else None

            self._context = json.loads(canonical(describe(info, load, param) if describe else info))
        return self._context

    def param_sources(self, stage: Stage) -> dict[str, str]:
        """{param: where its value came from} for every parameter (and shared value) the stage reads: "default", the
        workspace file and line, or "--set"."""
        out = {}
        for name in stage.full_params():
            group = SHARED if name in stage.shared else stage.name
            if name in self.cfg.overrides.get(group, {}):
                out[name] = "--set"
            elif name in self.cfg.settings.parameters.get(group, {}):
                out[name] = self.cfg.settings.where(group, name)
            else:
                out[name] = "default"
        return out

    def plan(self, targets: list[str] | None) -> list[Stage]:
        """The stages needed for the targets (stage or artifact names), in graph order (planning.Plan)."""
        return self.graph.plan(targets)

    # --- staleness

    def upstream(self, stage: Stage) -> list[Stage]:
        return self.graph.upstream(stage)

    def input(self, name: str, stage: Stage | None = None):
        """The dataset a stage reads as `name` ("exclusions": the exclusion rows of every stage upstream of it)."""
        if name in graph.DERIVED:
            return self.catalog.joined_exclusions([s.name for s in self.upstream(stage)])
        return self.catalog.dataset(name)

    def input_hash(self, name: str, stage: Stage | None = None) -> str | None:
        return self.input(name, stage).hash(self.cache)

    def code_hash(self, stage: Stage) -> str:
        """The stage's code, with the code its input datasets read through (the raw readers for recordings)."""
        return stage.code_hash([m for n in stage.inputs if n not in graph.DERIVED
                                for m in self.catalog.dataset(n).code_modules()])

    def stale_reasons(self, stage: Stage) -> list[str]:
        entry = self.lock["stages"].get(stage.name)
        if entry is None:
            return ["never run"]
        reasons = []
        if stage.name in self.cfg.force:
            reasons.append("forced")
        if entry.get("code") != self.code_hash(stage):
            reasons.append("code changed")
        old, new = entry.get("params", {}), json.loads(canonical(self.call_params(stage)))
        changed = sorted(k for k in set(old) | set(new) if canonical(old.get(k)) != canonical(new.get(k)))
        if changed:
            reasons.append("params changed: " + ", ".join(changed))
        for name in stage.inputs:
            if entry.get("inputs", {}).get(name) != self.input_hash(name, stage):
                reasons.append(f"input {name} changed")
        for name in stage.outputs:
            h = self.catalog.dataset(name).hash(self.cache)
            if h is None:
                reasons.append(f"output {name} missing")
            elif h != entry.get("outputs", {}).get(name):
                reasons.append(f"output {name} modified")
        if self.catalog.exclusions(stage.name).hash(self.cache) != entry.get("exclusions"):
            reasons.append("exclusions missing or modified")
        for rel, digest in entry.get("files", {}).items():
            if self.catalog.files.hash(rel, self.cache) != digest:
                reasons.append(f"file {rel} missing or modified")
        return reasons

    def status(self, targets=None) -> list[tuple[str, list[str]]]:
        """[(stage, reasons)] for the planned stages; an empty list of reasons means up to date.

        A stage whose upstream is stale is reported stale too, since it will rerun once the upstream has.
        """
        out, stale_outputs = [], set()
        for st in self.plan(targets):
            reasons = self.stale_reasons(st)
            upstream = [i for i in st.inputs if i in stale_outputs]
            if "exclusions" in st.inputs and any(o in stale_outputs for u in self.upstream(st) for o in u.outputs):
                upstream.append("exclusions")
            if upstream and not reasons:
                reasons = [f"upstream {', '.join(upstream)} stale (reruns if they change)"]
            if reasons:
                stale_outputs.update(st.outputs)
            out.append((st.name, reasons))
        return out

    # --- execution

    def _load_inputs(self, stage: Stage) -> dict[str, pd.DataFrame]:
        """Every input's table; an optional input that does not exist is left out."""
        tables = {}
        for name in stage.inputs:
            ds = self.input(name, stage)
            if name not in stage.optional_inputs or ds.exists():
                tables[name] = ds.load()
        return tables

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
            if hit is not None:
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
            return [stage.call(self._load_inputs(stage), params)], 1, 1
        driver = self.input(stage.fan_out_from, stage)
        if isinstance(driver, datasets.DirectorySource):  # a folder: each item read on the worker that runs it
            chunks = self._chunks(driver.load(), stage)
            items = [(stage.module, stage.name, driver.reader_name, chunk, params) for chunk in chunks]
            n = sum(map(len, chunks))
            what = getattr(driver.reader(), "WHAT", "items")
            results = self._map_cached(stage, executor, fanout.run_sources, items,
                                       [[s.get("path", "") for s in c] for c in chunks],
                                       f"{stage.name} ({n} {what}, {len(items)} tasks)", stage_key)
        else:
            tables = self._load_inputs(stage)
            key = stage.fan_out_by
            keys = fanout.keys_of(tables, key, stage.fan_out_from)
            items = [(stage.module, stage.name, params, chunk, part, offsets)
                     for chunk, part, offsets in fanout.chunk_items(tables, key, self._chunks(keys, stage))]
            n = len(keys)
            results = self._map_cached(stage, executor, fanout.run_chunk, items, [it[3] for it in items],
                                       f"{stage.name} ({n} {key}s, {len(items)} tasks)", stage_key)
        for r in results:  # what each task returned, checked as Stage.call checks a whole-table result
            stage.check_result(r, whole=False)
        return results, n, len(items)

    def cache_key(self, stage: Stage, code: str | None = None, inputs: dict | None = None) -> str:
        """The run cache's key of the stage as this run would run it: its code, parameters and input hashes."""
        code = code or self.code_hash(stage)
        inputs = inputs if inputs is not None else {n: self.input_hash(n, stage) for n in stage.inputs}
        return run_cache.key(stage.name, code, json.loads(canonical(self.call_params(stage))), inputs)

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
        frames = {}
        for name in stage.outputs:
            df = fanout.concat([r.get(name) for r in results])
            if df.columns.empty:  # every trial excluded: still write the table's columns, so readers see its schema
                df = pd.DataFrame(columns=stage.columns.get(name, []))
            frames[name] = df
        exc = keyed_exclusions(fanout.concat([r.get("exclusions") for r in results]), stage)
        record["excluded"] = {"keys": {k: int(n) for k, n in exc.groupby("key_kind")["key"].nunique().items()},
                              "by_rule": {k: int(v) for k, v in exc["rule"].value_counts().sort_index().items()}}
        for name, df in frames.items():
            table = self.catalog.dataset(name)
            record["outputs"][name] = {"hash": table.save(df), "rows": len(df), "path": str(table.path)}
        exc_hash = self.catalog.exclusions(stage.name).save(exc)
        empty = [name for name in stage.nonempty if not len(frames[name])]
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
        paths["exclusions"] = (self.catalog.exclusions(stage.name).path, entry["exclusions"])
        paths.update({f"files/{rel}": (self.catalog.files.path(rel), h) for rel, h in entry["files"].items()})
        kept = self.run_cache.put(key, {"stage": stage.name, "lock": entry, "excluded": record["excluded"],
                                        "rows": {n: o["rows"] for n, o in record["outputs"].items()},
                                        "wall_time_s": record["wall_time_s"]}, paths)
        if kept:
            self.run_cache.tasks_done(key)
            self._cache_grew = True

    def restore(self, stage: Stage, entry: dict) -> dict | None:
        """Put a cached run's outputs, exclusion rows and files back (each written atomically, only where the bytes
        differ) and record it in the lock as if it had just run; None (nothing written) when an object is missing
        or damaged."""
        lock_entry = entry["lock"]
        targets = {self.catalog.dataset(n).path: h for n, h in lock_entry["outputs"].items()}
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

    def preflight(self, targets: list[str] | None) -> None:
        """Refuse, before anything is written, a run whose inputs cannot be right: no recordings where the plan
        ingests them (a listing, not discovery: a no-op run opens no file), a missing manual exclusion list, a
        missing import."""
        inputs = {i for s in self.plan(targets) for i in s.inputs}
        for name, source in self.catalog.sources.items():
            if name in inputs:
                source.check()
        for source in self.catalog.imports.values():
            source.check()

    def exclusion_summary(self) -> dict | None:
        """The stage package's account of the run's exclusions (its "exclusion_summary" hook, given every stage's
        rows and a loader of artifacts), e.g. every input accepted or excluded; None without the hook."""
        try:
            summarise = graph.hook("exclusion_summary")
        except Exception:  # noqa: BLE001 - a stage package without the hook: no summary
            return None
        main = exclusion_key()
        parts = [t.load([*([main] if main else []), "key", "key_kind", "rule"]) for s in self.stages
                 if (t := self.catalog.exclusions(s.name)).exists()]
        rows = pd.concat(parts, ignore_index=True) if parts else pd.DataFrame(columns=exclusion_columns())

        def load(name, columns=None):
            ds = self.catalog.dataset(name)
            return ds.load(columns) if ds.exists() else None
        return summarise(rows, load)

    def run(self, targets: list[str] | None = None) -> dict:
        cfg = self.cfg
        self.preflight(targets)
        cfg.data.mkdir(parents=True, exist_ok=True)
        with store.run_lock(cfg.data):  # one run at a time per artifact root
            # The lock file is (re)read only now that this run holds the root: a run that waited for another sees
            # what that one built, instead of redoing it from the copy read before waiting.
            self._reload_lock()
            with fanout.fewer_collections():  # also while tables are concatenated, encoded and saved
                return self._run(targets)

    def _reload_lock(self):
        self.lock = store.load_lock(self.cfg.data)
        self._lock_text = json.dumps(self.lock, sort_keys=True)
        self.cache = store.HashCache(self.lock)
        self.catalog = run_catalog(self.cfg)  # anew: the sources remember their hashes for one run
        self._context = None   # the run's context, computed anew once the run holds the root (run_context)

    def _forget_tables(self, remaining: list[Stage]) -> None:
        """Drop the tables this run saved (kept to be loaded without a read-back, datasets.Table) that none of the
        remaining stages reads, so a run holds in memory only what it will still load."""
        if not self.catalog.written:   # nothing saved yet (a no-op run saves nothing)
            return
        wanted = {self.catalog.dataset(i).path for s in remaining for i in s.inputs
                  if i not in graph.DERIVED and i not in self.catalog.sources}
        for path in [p for p in self.catalog.written if p not in wanted]:
            del self.catalog.written[path]

    def _run(self, targets: list[str] | None) -> dict:
        cfg = self.cfg
        for leftover in self.catalog.files.leftovers():
            leftover.unlink()  # half-written files of an interrupted run; the renamed ones are complete
        self.lock["order"] = self.order
        started = datetime.now(timezone.utc)
        manifest = {"started": started.isoformat(), **cfg.where(), "targets": targets or [],
                    "overrides": cfg.overrides,
                    "parameters": {"file": str(cfg.settings.path) if cfg.settings.path else None,
                                   "values": cfg.settings.parameters}, "forced": sorted(cfg.force), "environment": provenance.environment(),
                    "stages": []}
        manifest["stages"].extend(self._import(name, source) for name, source in self.catalog.imports.items())
        executor = Executor(cfg.scheduler, cfg.workers)
        failure, completed = None, False
        try:
            plan = self.plan(targets)
            for k, st in enumerate(plan):
                self._forget_tables(plan[k:])
                # Inputs are hashed from disk here, after their producers ran: an upstream rerun that wrote
                # identical bytes does not make this stage stale.
                reasons = self.stale_reasons(st)
                if not reasons:
                    if self.verbose:
                        self.log(f"  {st.name}: up to date")
                    manifest["stages"].append({"stage": st.name, "ran": False})
                    continue
                hit = self.cached(st)
                restored = self.restore(st, hit) if hit else None
                if restored is not None:
                    restored["reasons"] = reasons
                    self.log(f"  {st.name}: restored from the run cache ({'; '.join(reasons)}; "
                             f"{restored['written']} file(s) written)")
                    manifest["stages"].append(restored)
                    continue
                self.log(f"  {st.name}: running ({'; '.join(reasons)})")
                for name in st.inputs:
                    if name in self.catalog.sources:
                        for warning in self.catalog.sources[name].warnings():
                            self.log(f"  warning: {warning}")
                try:
                    record = self.run_stage(st, executor, reasons)
                except Exception as exc:  # recorded in the manifest, then re-raised with the stage and key
                    failure = exc if isinstance(exc, StageError) else StageError(st.name, "", f"{type(exc).__name__}: {exc}")
                    failure.__cause__ = exc.__cause__ or exc
                    manifest["stages"].append({"stage": st.name, "ran": False, "failed": True, "reasons": reasons,
                                               "key": failure.key, "error": failure.error})
                    manifest["failed"] = {"stage": failure.stage, "key": failure.key, "error": failure.error}
                    break
                excluded = ", ".join(f"{n} by {kind}" for kind, n in record["excluded"]["keys"].items())
                rows = ", ".join([*(f"{n} {o['rows']} rows" for n, o in record["outputs"].items()),
                                  *([f"{len(record['files'])} file(s)"] if record["files"] else [])])
                self.log(f"  {st.name}: done in {record['wall_time_s']:.1f} s ({rows}"
                         f"{f'; excluded {excluded}' if excluded else ''})")
                manifest["stages"].append(record)
            completed = True
        finally:
            executor.close()
            if json.dumps(self.lock, sort_keys=True) != self._lock_text:  # a no-op run leaves the lock file alone
                store.save_lock(cfg.data, self.lock)
            manifest["finished"] = datetime.now(timezone.utc).isoformat()
            manifest["executed"] = [s["stage"] for s in manifest["stages"] if s.get("ran")]
            manifest["restored"] = [s["stage"] for s in manifest["stages"] if s.get("restored")]
            manifest["planned"] = sum(1 for s in manifest["stages"] if s.get("stage") in self.by_name)
            manifest["status"] = "failed" if failure else "ok" if completed else "interrupted"
            try:
                manifest["exclusion_summary"] = self.exclusion_summary()
            except Exception:  # noqa: BLE001 - a summary must never hide the run's own outcome
                manifest["exclusion_summary"] = None
            if self._cache_grew:
                try:
                    self.run_cache.gc()   # keep the cache within its limit, least recently used runs first
                except OSError:
                    pass
            cfg.manifests.mkdir(parents=True, exist_ok=True)
            name = f"run-{started.strftime('%Y%m%dT%H%M%S%fZ')}-{os.getpid()}.json"
            store.write_atomic(cfg.manifests / name, json.dumps(manifest, indent=1, default=str).encode())
            manifest["path"] = str(cfg.manifests / name)
        if failure is not None:
            failure.manifest = manifest["path"]
            raise failure
        return manifest
