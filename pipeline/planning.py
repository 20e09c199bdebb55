"""Planning: which stages a run needs, in graph order. Pure graph logic over the declarations, no I/O."""
from __future__ import annotations

from pipeline import graph
from pipeline.stage import Stage
from pipeline.values import UsageError, suggest


def _sources_read(stages: list[Stage], producer: dict[str, Stage]) -> set[str]:
    """The inputs no stage produces (graph.source_names) that these stages read, directly or through their
    upstream."""
    found, seen, todo = set(), set(), list(stages)
    while todo:
        st = todo.pop()
        if st.name in seen:
            continue
        seen.add(st.name)
        found |= set(st.inputs) & graph.source_names()
        todo.extend(producer[i] for i in st.inputs if i in producer)
    return found


class Plan:
    """The graph a run works on: every stage but those an import replaces (`imports`: the outputs read from
    outside). An import stands in for a stage's output: that stage is left out, and a run without targets builds
    what the imports feed, without the stages reading the sources the left-out stage read (`bypassed`)."""

    def __init__(self, stages: list[Stage], imports=()):
        self.imports = set(imports)
        replaced = [s for s in stages if set(s.outputs) & self.imports]
        self.bypassed = _sources_read(replaced, graph.producers(stages))
        self.stages = [s for s in stages if s.name not in {r.name for r in replaced}]
        self.by_name = {s.name: s for s in self.stages}
        self.producer = graph.producers(self.stages)

    def plan(self, targets: list[str] | None) -> list[Stage]:
        """The stages needed for the targets (stage or artifact names), in graph order."""
        if not targets:
            wanted = {s.name for s in self.stages if not s.on_demand and (
                      not self.imports or (any(self.depends_on(s, i) for i in self.imports)
                                                      and not any(self.depends_on(s, b) for b in self.bypassed)))}
        else:
            wanted = set()
            for t in targets:
                if t in self.by_name:
                    wanted.add(t)
                elif t in self.producer:
                    wanted.add(self.producer[t].name)
                else:
                    raise UsageError(f"unknown target {t!r}: neither a stage nor an artifact"
                                     f"{suggest(t, [*self.by_name, *self.producer])}")
        needed, todo = set(), list(wanted)
        while todo:
            name = todo.pop()
            if name in needed:
                continue
            needed.add(name)
            for inp in self.by_name[name].inputs:
                if inp == "exclusions":  # every stage before it that produces exclusions: all its ancestors do
                    continue
                if inp in self.by_name[name].optional_inputs:   # read when there, never built for it
                    continue
                if inp in self.producer:
                    todo.append(self.producer[inp].name)
        return [s for s in self.stages if s.name in needed]

    def depends_on(self, stage: Stage, artifact: str) -> bool:
        if artifact in stage.inputs:
            return True
        return any(self.depends_on(self.producer[i], artifact) for i in stage.inputs if i in self.producer)

    def upstream(self, stage: Stage) -> list[Stage]:
        return [s for s in self.plan([stage.name]) if s.name != stage.name]
