"""Pipelines: the ordered stages of a job and the queue each stage's shards run on.

The API creates stage rows from these names; workers map each name to its
implementation (``workers/stages``). Later stages (reconstruct, configure,
plan, render, package) are appended to ``wanda`` as they land.
"""

from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True)
class StageDef:
    name: str
    queue: str  # "cpu" | "gpu"


PIPELINES: dict[str, tuple[StageDef, ...]] = {
    "wanda": (StageDef("ingest", "cpu"),),
    # Labelled synthetic work for scheduler benchmarks and reliability tests: shards sleep a fixed
    # time and write one artifact; `gather` checks each work output exists exactly once.
    "synthetic": (StageDef("synthetic_work", "cpu"), StageDef("synthetic_gather", "cpu")),
}
QUEUES = ("cpu", "gpu")


class UnknownPipelineError(ValueError):
    pass


def stages_of(pipeline: str) -> tuple[StageDef, ...]:
    try:
        return PIPELINES[pipeline]
    except KeyError:
        raise UnknownPipelineError(f"unknown pipeline {pipeline!r}; known: {sorted(PIPELINES)}") from None
