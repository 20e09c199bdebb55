"""The stage graph: every stage module, in an order where each stage comes after the stages it reads from."""
from __future__ import annotations

from pipeline.stage import Stage

STAGE_MODULES = [
    # recordings -> tables
    "stages.ingest",
    # extraction (paper Sec. 4.2.1, Appendix B)
    "stages.smooth",
    "stages.first_frame",
    "stages.segment_time",
    "stages.exclude",
    "stages.segment_food",
    "stages.fit_schema",
    "stages.report_extraction",
    "stages.report_food",
    # action library (Sec. 4.2.2-4.2.3)
    "stages.cluster_sweep",
    "stages.cluster",
    "stages.library",
    "stages.report_library",
    # simulated validation (Experiment 1)
    "stages.food_models",
    "stages.rollout_plan",
    "stages.rollouts",
    "stages.coverage",
    "stages.report_validation",
    # SCONE's per-food template library, simulated on the same food instances
    "stages.templates",
    "stages.template_rollouts",
    # online action selection (Experiment 2)
    "stages.online_pool",
    "stages.online_runs",
    "stages.online",
    "stages.online_summary",
    "stages.report_online",
]

# Inputs no stage produces: the runner supplies them (see runner.Sources).
SOURCES = {"raw", "manual_exclusions", "instance_masks"}
# "exclusions" as an input means the exclusion rows of every stage upstream of the reader.
DERIVED = {"exclusions"}


def load_stages() -> list[Stage]:
    stages = [Stage.from_module(m) for m in STAGE_MODULES]
    producers: dict[str, str] = {}
    for st in stages:
        for out in st.outputs:
            if out in producers:
                raise ValueError(f"artifact {out!r} is produced by both {producers[out]} and {st.name}")
            producers[out] = st.name
        for inp in st.inputs:
            if inp not in producers and inp not in SOURCES | DERIVED:
                raise ValueError(f"stage {st.name} reads {inp!r}, which no earlier stage produces")
    return stages


def producers(stages: list[Stage]) -> dict[str, Stage]:
    return {out: st for st in stages for out in st.outputs}
