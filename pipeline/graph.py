"""The stage graph: every stage module, in an order where each stage comes after the stages it reads from."""
from __future__ import annotations

from pipeline.stage import Stage

STAGE_MODULES = [
    "stages.ingest",
    "stages.smooth",
]

# Inputs no stage produces: the runner supplies them (see runner.Sources).
SOURCES = {"raw", "manual_exclusions", "instance_masks"}


def load_stages() -> list[Stage]:
    stages = [Stage.from_module(m) for m in STAGE_MODULES]
    producers: dict[str, str] = {}
    for st in stages:
        for out in st.outputs:
            if out in producers:
                raise ValueError(f"artifact {out!r} is produced by both {producers[out]} and {st.name}")
            producers[out] = st.name
        for inp in st.inputs:
            if inp not in producers and inp not in SOURCES:
                raise ValueError(f"stage {st.name} reads {inp!r}, which no earlier stage produces")
    return stages


def producers(stages: list[Stage]) -> dict[str, Stage]:
    return {out: st for st in stages for out in st.outputs}
