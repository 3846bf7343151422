"""Reference documents: the parameter schema and the problem types."""

from __future__ import annotations

from typing import Any

from fastapi import APIRouter

from scanclean.core.params import DenoiseParams
from scanclean.service.errors import ServiceError, problem_responses
from scanclean.service.models import ProblemTypeInfo
from scanclean.service.problems import PROBLEM_TYPES

router = APIRouter(tags=["reference"])


@router.get(
    "/v1/params/schema", operation_id="getParamsSchema", summary="JSON schema of the params field"
)
async def params_schema() -> dict[str, Any]:
    """The JSON schema of `params` (every field with its description, default and bounds)."""
    return DenoiseParams.model_json_schema()


@router.get(
    "/problems/{slug}",
    operation_id="getProblemType",
    summary="Describe a problem type",
    responses=problem_responses("not-found", "invalid-request"),
)
async def problem_type(slug: str) -> ProblemTypeInfo:
    """What a problem `type` URI (`/problems/<slug>`) means."""
    kind = PROBLEM_TYPES.get(slug)
    if kind is None:
        raise ServiceError("not-found", f"no problem type {slug!r}")
    return ProblemTypeInfo(
        type=kind.uri, title=kind.title, status=kind.status, description=kind.description
    )
