"""Staleness: whether a stage's recorded run (the lock file's entry) still stands for its code, parameters, inputs
and outputs, and the run cache's key of a stage as this run would run it.

A mixin of runner.Runner: it reads the run's graph (planning.Plan), catalog, hash cache, lock, configuration and
call_params."""
from __future__ import annotations

import json

from pipeline import cache as run_cache, codehash, graph
from pipeline.stage import Stage
from pipeline.values import canonical


class Staleness:
    def upstream(self, stage: Stage) -> list[Stage]:
        return self.graph.upstream(stage)

    def input(self, name: str, stage: Stage | None = None):
        """The dataset a stage reads as `name` ("exclusions": the exclusion rows of every stage upstream of it)."""
        if name in graph.DERIVED:
            return self.catalog.joined_exclusions([s.name for s in self.upstream(stage)])
        return self.catalog.dataset(name)

    def input_hash(self, name: str, stage: Stage | None = None) -> str | None:
        """The input's hash; within a runner's step (its `_input_hashes` set) made once for the staleness check, the
        run cache's key and the record alike: a stage never writes its own inputs (on an object store each hash is a
        listing of the table's parts)."""
        memo = self._input_hashes
        if memo is None:
            return self.input(name, stage).hash(self.cache)
        key = (name, stage.name if stage is not None else None)
        if key not in memo:
            memo[key] = self.input(name, stage).hash(self.cache)
        return memo[key]

    def code_hash(self, stage: Stage) -> str:
        """The stage's code, with the code its input datasets read through (the raw readers for recordings)."""
        return codehash.code_hash(stage, [m for n in stage.inputs if n not in graph.DERIVED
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

    def cache_key(self, stage: Stage, code: str | None = None, inputs: dict | None = None) -> str:
        """The run cache's key of the stage as this run would run it: its code, parameters and input hashes."""
        code = code or self.code_hash(stage)
        inputs = inputs if inputs is not None else {n: self.input_hash(n, stage) for n in stage.inputs}
        return run_cache.key(stage.name, code, json.loads(canonical(self.call_params(stage))), inputs)
