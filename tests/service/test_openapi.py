"""``openapi.json`` is generated from the app, complete, and committed up to date."""

from __future__ import annotations

import importlib.util
import json
from pathlib import Path
from types import ModuleType
from typing import Any

import pytest

from scanclean.service.problems import PROBLEM_TYPES

REPO = Path(__file__).resolve().parents[2]


def _export_script() -> ModuleType:
    spec = importlib.util.spec_from_file_location(
        "export_openapi", REPO / "scripts/export_openapi.py"
    )
    assert spec is not None
    assert spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


EXPORT = _export_script()


def openapi_document() -> dict[str, Any]:
    doc: dict[str, Any] = EXPORT.openapi_document()
    return doc


def render() -> str:
    text: str = EXPORT.render()
    return text


@pytest.fixture(scope="module")
def doc() -> dict[str, Any]:
    return openapi_document()


def operations(doc: dict[str, Any]) -> list[tuple[str, str, dict[str, Any]]]:
    return [
        (path, method, op) for path, item in doc["paths"].items() for method, op in item.items()
    ]


def test_committed_openapi_matches_the_app() -> None:
    committed = (REPO / "openapi.json").read_text(encoding="utf-8")
    assert committed == render(), "openapi.json drifted: run python scripts/export_openapi.py"


def test_every_operation_is_documented(doc: dict[str, Any]) -> None:
    ops = operations(doc)
    assert {(p, m) for p, m, _ in ops} >= {
        ("/v1/jobs", "post"), ("/v1/jobs/{job_id}", "get"), ("/v1/jobs/{job_id}", "delete"),
        ("/v1/jobs/{job_id}/result", "get"), ("/v1/jobs/{job_id}/labels", "get"),
        ("/v1/denoise", "post"), ("/v1/params/schema", "get"), ("/healthz", "get"),
        ("/readyz", "get"), ("/metrics", "get"), ("/problems/{slug}", "get"),
    }  # fmt: skip
    for path, method, op in ops:
        assert op.get("summary"), (path, method)
        assert op.get("description"), (path, method)
        for status, response in op["responses"].items():
            assert response.get("description"), (path, method, status)
            if status.startswith(("4", "5")) and path not in ("/readyz",):
                assert list(response["content"]) == ["application/problem+json"], (path, status)


def test_no_fastapi_validation_schema_leaks(doc: dict[str, Any]) -> None:
    # 422s are problem documents, not FastAPI's HTTPValidationError
    assert "HTTPValidationError" not in doc["components"]["schemas"]


def test_uploads_are_documented_as_multipart(doc: dict[str, Any]) -> None:
    for path in ("/v1/jobs", "/v1/denoise"):
        body = doc["paths"][path]["post"]["requestBody"]["content"]["multipart/form-data"]
        assert body["schema"] == {"$ref": "#/components/schemas/JobUpload"}
    upload = doc["components"]["schemas"]["JobUpload"]
    assert upload["required"] == ["scan"]
    assert upload["properties"]["scan"]["format"] == "binary"
    assert upload["properties"]["params"]["$ref"] == "#/components/schemas/DenoiseParams"


def test_every_schema_field_is_described(doc: dict[str, Any]) -> None:
    schemas = doc["components"]["schemas"]

    def described(sub: dict[str, Any]) -> bool:
        if sub.get("description"):
            return True
        ref = sub.get("$ref", "")  # a field typed by a model is described by that model
        return bool(ref) and bool(schemas[ref.rsplit("/", 1)[-1]].get("description"))

    missing = [
        f"{name}.{field}"
        for name, schema in schemas.items()
        for field, sub in schema.get("properties", {}).items()
        if not described(sub)
    ]
    assert missing == []


def test_every_problem_type_is_reachable_from_some_operation(doc: dict[str, Any]) -> None:
    text = json.dumps(doc)
    documented = {slug for slug in PROBLEM_TYPES if f"`{slug}`" in text}
    # problems that only appear inside a job's `error` are listed on the one-shot endpoint
    assert documented >= set(PROBLEM_TYPES) - {
        "not-found", "method-not-allowed", "not-acceptable", "job-failed", "internal-error",
        "server-restarted",
    }  # fmt: skip
