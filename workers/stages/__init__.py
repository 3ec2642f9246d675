"""Stage registry: pipeline stage name (``shared.pipeline``) -> implementation."""

from __future__ import annotations

from workers.stages.base import StageImpl
from workers.stages.ingest import IngestStage
from workers.stages.package import PackageStage
from workers.stages.plan import ConfigureStage, PlanStage
from workers.stages.reconstruct import ReconstructStage
from workers.stages.render import RenderStage
from workers.stages.report import ReportStage
from workers.stages.synthetic import SyntheticGather, SyntheticWork

_IMPLS: tuple[StageImpl, ...] = (
    IngestStage(),
    ReconstructStage(),
    ConfigureStage(),
    PlanStage(),
    RenderStage(),
    PackageStage(),
    ReportStage(),
    SyntheticWork(),
    SyntheticGather(),
)
STAGES: dict[str, StageImpl] = {s.name: s for s in _IMPLS}


def get_stage(name: str) -> StageImpl:
    try:
        return STAGES[name]
    except KeyError:
        raise LookupError(f"no implementation for stage {name!r}; registered: {sorted(STAGES)}") from None
