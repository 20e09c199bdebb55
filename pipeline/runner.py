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

import pandas as pd

from pipeline import cache as run_cache, codehash, fanout, fs, graph, manifest, store
from pipeline.config import RunConfig, run_catalog, run_info, writes_pages
from pipeline.execute import Executor
from pipeline.execution import Execution, keyed_exclusions
from pipeline.planning import Plan
from pipeline.staleness import Staleness
from pipeline.stage import Stage, StageError, exclusion_columns, exclusion_key
from pipeline.values import CONTEXT, SHARED, UsageError, canonical, check_values, parse_override, suggest

__all__ = ["RunConfig", "Runner", "UsageError", "keyed_exclusions", "parse_override", "run_catalog"]


# ---------------------------------------------------------------- the runner


class Runner(Staleness, Execution):
    """A run over one artifact root: the graph it plans over, the parameters as the run takes them, the lock file,
    and the run itself (staleness.Staleness decides what is stale; execution.Execution runs or restores it)."""

    def __init__(self, cfg: RunConfig, log=print, verbose: bool = False):
        self.cfg = cfg
        self.log = log
        self.verbose = verbose   # also log the stages that are up to date
        self._cache_grew = False
        self._input_hashes = None   # while a step runs: its inputs' hashes (Staleness.input_hash)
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

    SUMMARY_FORMAT = 1   # of the summary remembered in the lock file (a change to what the engine gives the hook)

    def exclusion_summary(self) -> dict | None:
        """The stage package's account of the run's exclusions (its "exclusion_summary" hook, given every stage's
        rows and a loader of artifacts), e.g. every input accepted or excluded; None without the hook.

        Remembered in the lock file (under "summary") with what it was made from: the hook's code hash, the hash of
        every exclusion table it was given and of every artifact it loaded. When all of these are the same, the
        remembered summary is the one the hook would give (a no-op run at 16 times the paper's size reads no Parquet
        part for it); any other content, code or table reruns the hook."""
        try:
            summarise = graph.hook("exclusion_summary")
        except Exception:  # noqa: BLE001 - a stage package without the hook: no summary
            return None
        main = exclusion_key()
        columns = [*([main] if main else []), "key", "key_kind", "rule"]
        tables = [(s.name, t) for s in self.stages if (t := self.catalog.exclusions(s.name)).exists()]
        made_from = {"format": self.SUMMARY_FORMAT, "code": codehash.object_hash(summarise), "columns": columns,
                     "exclusions": [[name, t.hash(self.cache)] for name, t in tables]}
        recorded = self.lock.get("summary")
        if isinstance(recorded, dict) and canonical(recorded.get("made_from")) == canonical(made_from) \
                and isinstance(recorded.get("loaded"), dict) and isinstance(recorded.get("value"), str) \
                and all(self.catalog.dataset(name).hash(self.cache) == digest
                        for name, digest in recorded["loaded"].items()):
            return json.loads(recorded["value"])
        parts = [t.load(columns) for _, t in tables]
        rows = pd.concat(parts, ignore_index=True) if parts else pd.DataFrame(columns=exclusion_columns())
        loaded = {}

        def load(name, columns=None):
            ds = self.catalog.dataset(name)
            loaded[name] = ds.hash(self.cache)   # before it is read: a later edit makes the record stale
            return ds.load(columns) if ds.exists() else None
        summary = summarise(rows, load)
        try:
            value = json.dumps(summary)
        except (TypeError, ValueError):   # not JSON: not remembered (the manifest writes it with str())
            self.lock.pop("summary", None)
        else:
            self.lock["summary"] = {"made_from": made_from, "loaded": loaded, "value": value}
        return summary

    def run(self, targets: list[str] | None = None) -> dict:
        with fs.listings_snapshot():   # the recordings on an object store: listed once for the whole run
            return self._locked_run(targets)

    def _locked_run(self, targets: list[str] | None) -> dict:
        cfg = self.cfg
        self.preflight(targets)
        if not fs.is_remote(cfg.data):   # an object store has no folders to make
            cfg.data.mkdir(parents=True, exist_ok=True)
        with store.run_lock(cfg.data):  # one run at a time per artifact root
            # The lock file is (re)read only now that this run holds the root: a run that waited for another sees
            # what that one built, instead of redoing it from the copy read before waiting.
            self._reload_lock()
            with fanout.fewer_collections():  # also while tables are concatenated, encoded and saved
                return self._run(targets)

    def _reload_lock(self):
        # the lock file as read at start-up is kept when it has not changed since (its stat stamp, as for any
        # file): parsing a large dataset's lock twice costs a no-op run half a second
        lock_path = fs.path(self.cfg.data) / store.LOCK_NAME
        now = store.stamp(lock_path) if not fs.is_remote(lock_path) else None
        if now is None or now != getattr(self, "_lock_stamp", None):
            self.lock = store.load_lock(self.cfg.data)
            self._lock_stamp = now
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
        record = manifest.start(cfg, targets)
        record["stages"].extend(self._import(name, source) for name, source in self.catalog.imports.items())
        executor = Executor(cfg.scheduler, cfg.workers)
        failure, completed = None, False
        try:
            plan = self.plan(targets)
            for k, st in enumerate(plan):
                self._forget_tables(plan[k:])
                entry = self._step(st, executor)
                record["stages"].append(entry)
                if entry.get("failed"):
                    failure = entry.pop("exception")
                    record["failed"] = {"stage": failure.stage, "key": failure.key, "error": failure.error}
                    break
            completed = True
        finally:
            executor.close()
            for error in self.run_cache.drain():   # the run cache's background writes, done before the run ends
                self.log(f"  warning: the run cache did not keep a write: {type(error).__name__}: {error}")
            try:   # before the lock is saved: it remembers the summary (exclusion_summary)
                summary = self.exclusion_summary()
            except Exception:  # noqa: BLE001 - a summary must never hide the run's own outcome
                summary = None
            if self.lock.changed():  # a no-op run leaves the lock file alone
                store.save_lock(cfg.data, self.lock)
            manifest.finish(record, set(self.by_name), failure is not None, completed, summary)
            if self._cache_grew:
                try:
                    self.run_cache.gc()   # keep the cache within its limit, least recently used runs first
                except OSError:
                    pass
            manifest.write(cfg.manifests, record)
        if failure is not None:
            failure.manifest = record["path"]
            raise failure
        return record

    def _step(self, st: Stage, executor: Executor) -> dict:
        """One planned stage: left alone when up to date, restored from the run cache when it holds this run of it,
        else run; its manifest entry (a failure's carries the StageError under "exception")."""
        self._input_hashes = {}   # each input hashed once this step (Staleness.input_hash)
        try:
            return self._step_once(st, executor)
        finally:
            self._input_hashes = None

    def _step_once(self, st: Stage, executor: Executor) -> dict:
        # Inputs are hashed from disk here, after their producers ran: an upstream rerun that wrote identical bytes
        # does not make this stage stale.
        reasons = self.stale_reasons(st)
        if not reasons:
            if self.verbose:
                self.log(f"  {st.name}: up to date")
            return {"stage": st.name, "ran": False}
        hit = self.cached(st)
        restored = self.restore(st, hit) if hit else None
        if restored is not None:
            restored["reasons"] = reasons
            self.log(f"  {st.name}: restored from the run cache ({'; '.join(reasons)}; "
                     f"{restored['written']} file(s) written)")
            return restored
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
            return {"stage": st.name, "ran": False, "failed": True, "reasons": reasons, "key": failure.key,
                    "error": failure.error, "exception": failure}
        excluded = ", ".join(f"{n} by {kind}" for kind, n in record["excluded"]["keys"].items())
        rows = ", ".join([*(f"{n} {o['rows']} rows" for n, o in record["outputs"].items()),
                          *([f"{len(record['files'])} file(s)"] if record["files"] else [])])
        self.log(f"  {st.name}: done in {record['wall_time_s']:.1f} s ({rows}"
                 f"{f'; excluded {excluded}' if excluded else ''})")
        return record
