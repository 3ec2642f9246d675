"""Pipelines: the ordered stages of a job and the queue each stage's shards run on.

The API creates stage rows from these names; workers map each name to its
implementation (``workers/stages``).
"""

from __future__ import annotations

from dataclasses import dataclass

from services.spec import STAGE_ORDER


@dataclass(frozen=True)
class StageDef:
    name: str
    queue: str  # "cpu" | "gpu"


PIPELINES: dict[str, tuple[StageDef, ...]] = {
    "wanda": (
        StageDef("ingest", "cpu"),
        StageDef("reconstruct", "cpu"),
        StageDef("configure", "cpu"),
        StageDef("plan", "cpu"),
        StageDef("render", "gpu"),
        StageDef("package", "cpu"),
        StageDef("report", "cpu"),
    ),
    # Labelled synthetic work for scheduler benchmarks and reliability tests: shards sleep a fixed
    # time and write one artifact; `gather` checks each work output exists exactly once.
    "synthetic": (StageDef("synthetic_work", "cpu"), StageDef("synthetic_gather", "cpu")),
}
QUEUES = ("cpu", "gpu")


class UnknownPipelineError(ValueError):
    pass


def stages_of(pipeline: str, stop_after: str | None = None) -> tuple[StageDef, ...]:
    """The stages of ``pipeline``, cut after ``stop_after`` (a name of :data:`services.spec.STAGE_ORDER`);
    a stage that has not landed yet cuts after the last landed stage before it."""
    try:
        defs = PIPELINES[pipeline]
    except KeyError:
        raise UnknownPipelineError(f"unknown pipeline {pipeline!r}; known: {sorted(PIPELINES)}") from None
    if stop_after is None or pipeline != "wanda":
        return defs
    last = STAGE_ORDER.index(stop_after)
    return tuple(d for d in defs if STAGE_ORDER.index(d.name) <= last)
