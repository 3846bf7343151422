"""Why each point was removed (``Result.reasons``), ``user_data``, and "everything removed"."""

from __future__ import annotations

import json

import numpy as np
import pytest
from pydantic import ValidationError

from scanclean.core.params import USER_DATA_MAX_BYTES, DenoiseParams
from scanclean.core.pipeline import (
    USER_DATA_COMMENT,
    EverythingRemovedWarning,
    Label,
    Reason,
    denoise,
    denoise_cloud,
)
from scanclean.core.plyio import PlyCloud, ply_bytes, read_ply
from scanclean.core.synthetic import make_scan


def _scan(rng: np.random.Generator) -> np.ndarray:
    points = make_scan("sphere", 1200, noise=0.01, outliers=0.05, rng=rng).points.copy()
    points[[7, 70]] = [np.nan, 0.0, np.inf]
    points[11] = [50.0, 50.0, 50.0]  # far from everything: the count test must take it
    return points


def test_every_removed_point_has_the_test_that_removed_it(rng: np.random.Generator) -> None:
    points = _scan(rng)
    r = denoise(points)
    assert r.reasons.shape == r.labels.shape
    assert r.reasons.dtype == np.uint8
    np.testing.assert_array_equal(r.reasons == Reason.NONE, r.labels == Label.KEPT)
    np.testing.assert_array_equal(r.reasons == Reason.INVALID, r.labels == Label.INVALID)
    outlier = np.isin(r.reasons, [Reason.COUNT_TEST, Reason.RESIDUAL_TEST])
    np.testing.assert_array_equal(outlier, r.labels == Label.OUTLIER)
    assert r.reasons[11] == Reason.COUNT_TEST
    assert set(np.flatnonzero(r.reasons == Reason.INVALID)) == {7, 70}
    assert r.counts["count_test"] == np.count_nonzero(r.reasons == Reason.COUNT_TEST) > 0
    assert r.counts["residual_test"] == np.count_nonzero(r.reasons == Reason.RESIDUAL_TEST)
    assert r.counts["count_test"] + r.counts["residual_test"] == r.counts["outlier"]


def test_without_the_residual_test_no_point_has_its_reason(rng: np.random.Generator) -> None:
    params = DenoiseParams.model_validate({"large_scale": {"residual_threshold": None}})
    r = denoise(_scan(rng), params)
    assert r.counts["residual_test"] == 0
    assert r.counts["count_test"] == r.counts["outlier"] > 0


def test_the_output_carries_reason_for_kept_and_removed_points(
    rng: np.random.Generator,
) -> None:
    cloud = PlyCloud.from_points(_scan(rng))
    params = DenoiseParams.model_validate({"output": {"removed": "keep"}})
    out, r = denoise_cloud(cloud, params)
    np.testing.assert_array_equal(out.vertex_property("scalar_reason"), r.reasons)
    dropped, _ = denoise_cloud(cloud)
    np.testing.assert_array_equal(dropped.vertex_property("scalar_reason"), 0)


def test_user_data_is_echoed_in_the_params_and_the_comments(rng: np.random.Generator) -> None:
    user_data = {"station": "line-3", "run": 17, "tags": ["a", "b"], "note": "two\nlines"}
    params = DenoiseParams.model_validate({"user_data": user_data})
    out, r = denoise_cloud(PlyCloud.from_points(_scan(rng)), params)
    assert r.params.user_data == user_data
    back = read_ply(ply_bytes(out, encoding="ascii"))  # one header line, read back intact
    echoed = [c for c in back.comments if c.startswith(USER_DATA_COMMENT + " ")]
    assert [json.loads(c[len(USER_DATA_COMMENT) + 1 :]) for c in echoed] == [user_data]


@pytest.mark.parametrize(
    ("user_data", "message"),
    [
        ({"blob": "x" * USER_DATA_MAX_BYTES}, rf"at most {USER_DATA_MAX_BYTES}"),
        (["not", "an", "object"], r"dict"),
    ],
)
def test_user_data_must_be_a_small_object(user_data: object, message: str) -> None:
    with pytest.raises(ValidationError, match=message):
        DenoiseParams.model_validate({"user_data": user_data})


def test_everything_removed_is_an_empty_result_with_a_warning(
    rng: np.random.Generator,
) -> None:
    cloud = PlyCloud.from_points(make_scan("sphere", 300, noise=0.01, rng=rng).points)
    params = DenoiseParams.model_validate({"large_scale": {"min_neighbors": 10_000}})
    with pytest.warns(EverythingRemovedWarning, match=r"every one of the 300 points was removed"):
        out, r = denoise_cloud(cloud, params)
    assert r.counts["kept"] == 0
    assert r.counts["count_test"] == 300
    assert r.points.shape == (0, 3)
    assert np.all(r.reasons == Reason.COUNT_TEST)
    assert out.vertex_count == 0
    assert read_ply(ply_bytes(out)).vertex_count == 0  # still a valid file
