"""Schemathesis against the committed ``openapi.json``: no input a client can send gets a 5xx,
and every response conforms to the document (status, content type, schema, headers).

Uploads are small *valid* PLY files most of the time (so the parameters get fuzzed, not only
the parser), in all three encodings; bounded at 30 examples per operation, derandomized by the
suite's Hypothesis profile.
"""

from __future__ import annotations

import atexit
import shutil
import tempfile
from collections import defaultdict
from pathlib import Path
from typing import Any

import pytest
import schemathesis
from _svc import REPO, make_ply, settings_for
from hypothesis import HealthCheck, settings
from hypothesis import strategies as st
from schemathesis.specs.openapi.checks import positive_data_acceptance

from scanclean.service.app import create_app

KEY = "fuzz-key"
#: Status codes seen per operation.
SEEN: defaultdict[str, set[int]] = defaultdict(set)
DATA_DIR = Path(tempfile.mkdtemp(prefix="scanclean-fuzz-"))
atexit.register(shutil.rmtree, DATA_DIR, True)

schema = schemathesis.openapi.from_path(REPO / "openapi.json")
schema.app = create_app(
    settings_for(DATA_DIR, api_keys=(KEY,), queue_size=64, job_timeout_s=300, max_points=2000)
)

small_plys = st.builds(
    make_ply,
    n=st.integers(min_value=0, max_value=80),
    seed=st.integers(min_value=0, max_value=2**16),
    outliers=st.integers(min_value=0, max_value=5),
    encoding=st.sampled_from(["ascii", "binary_little_endian", "binary_big_endian"]),
)


@schema.hook
def flatmap_body(context: Any, body: Any) -> Any:
    """Replace most generated `scan` parts by a small valid PLY."""
    if isinstance(body, dict) and "scan" in body:
        return st.one_of(small_plys, small_plys, small_plys, st.just(body["scan"])).map(
            lambda ply: {**body, "scan": ply}
        )
    return st.just(body)


@pytest.mark.slow
@schema.parametrize()
@settings(max_examples=30, deadline=None, suppress_health_check=list(HealthCheck))
def test_api_conforms_to_openapi(case: schemathesis.Case) -> None:
    # A schema-valid upload can still be refused with a documented 4xx: the schema cannot say
    # "a PLY file" (malformed-ply) nor which parameter values suit a given cloud (the one-shot
    # endpoint answers degenerate-input / invalid-params). Every other check stays on.
    excluded = [positive_data_acceptance] if case.operation.method.upper() == "POST" else []
    response = case.call_and_validate(
        headers={"Authorization": f"Bearer {KEY}"}, excluded_checks=excluded
    )
    SEEN[f"{case.operation.method.upper()} {case.operation.path}"].add(response.status_code)


@pytest.mark.slow
def test_fuzzing_reached_the_pipeline() -> None:
    """The upload strategy really produced accepted uploads (runs after the test above)."""
    assert SEEN, "run this test together with test_api_conforms_to_openapi"
    assert 202 in SEEN["POST /v1/jobs"]
    assert 200 in SEEN["POST /v1/denoise"]
    assert SEEN["POST /v1/denoise"] & {422}  # and some were refused (params or file)
