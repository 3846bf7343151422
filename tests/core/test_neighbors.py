"""core.neighbors: k-nearest and capped fixed-radius queries against an O(n²) search."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from scanclean.core.neighbors import CHUNK, build_tree, chunks, knn, median_spacing, self_knn

REPO = Path(__file__).resolve().parents[2]


def _brute(points: np.ndarray, queries: np.ndarray) -> np.ndarray:
    """(q, n) matrix of all query-to-point distances."""
    return np.asarray(np.linalg.norm(queries[:, None, :] - points[None, :, :], axis=2))


def _cloud_with_duplicates(rng: np.random.Generator, n: int) -> np.ndarray:
    points = rng.uniform(-1.0, 1.0, size=(n, 3))
    dup = rng.choice(n, size=n // 5, replace=False)
    points[dup[: len(dup) // 2]] = points[dup[len(dup) // 2 : 2 * (len(dup) // 2)]]
    return points


@pytest.mark.parametrize("k", [1, 2, 7, 16])
def test_knn_distances_equal_brute_force(rng: np.random.Generator, k: int) -> None:
    points = _cloud_with_duplicates(rng, 120)
    queries = np.vstack([points[:30], rng.uniform(-1.5, 1.5, size=(30, 3))])
    dist, idx = knn(build_tree(points), queries, k)
    full = _brute(points, queries)
    assert dist.shape == idx.shape == (60, k)
    assert idx.dtype == np.int32
    # Same k smallest distances, ascending ...
    np.testing.assert_allclose(dist, np.sort(full, axis=1)[:, :k], rtol=0, atol=1e-12)
    assert np.all(np.diff(dist, axis=1) >= 0)
    # ... and the indices really are at those distances (ties may pick either point).
    np.testing.assert_allclose(
        np.take_along_axis(full, idx.astype(np.int64), axis=1), dist, atol=1e-12
    )
    assert all(len(set(row)) == k for row in idx.tolist())


def test_knn_column_zero_is_the_point_itself_without_duplicates(
    rng: np.random.Generator,
) -> None:
    points = rng.normal(size=(200, 3))
    dist, idx = knn(build_tree(points), points, 5)
    np.testing.assert_array_equal(idx[:, 0], np.arange(200))
    np.testing.assert_array_equal(dist[:, 0], 0.0)


def test_knn_column_zero_is_coincident_with_duplicates(rng: np.random.Generator) -> None:
    points = _cloud_with_duplicates(rng, 150)
    dist, idx = knn(build_tree(points), points, 3)
    np.testing.assert_array_equal(dist[:, 0], 0.0)
    np.testing.assert_array_equal(points[idx[:, 0]], points)


def test_knn_clips_k_to_the_number_of_points(rng: np.random.Generator) -> None:
    points = rng.normal(size=(6, 3))
    dist, idx = knn(build_tree(points), points, 50)
    assert dist.shape == (6, 6)
    assert sorted(idx[0].tolist()) == list(range(6))


@pytest.mark.parametrize("radius", [0.05, 0.3, 0.8])
def test_capped_query_equals_brute_force_ball(rng: np.random.Generator, radius: float) -> None:
    points = _cloud_with_duplicates(rng, 150)
    n, k = len(points), 24
    dist, idx = knn(build_tree(points), points, k, upper_bound=radius)
    full = _brute(points, points)
    for i in range(n):
        inside = np.flatnonzero(full[i] < radius)
        found = idx[i][np.isfinite(dist[i])]
        if len(inside) <= k:
            # Every point of the ball, and nothing else.
            assert sorted(found.tolist()) == sorted(inside.tolist())
        else:
            # The k nearest of the ball (compare distances: ties are free).
            np.testing.assert_allclose(np.sort(full[i, found]), np.sort(full[i, inside])[:k])
        # Missing slots: the sentinel index n and infinite distance.
        missing = ~np.isfinite(dist[i])
        assert np.all(idx[i][missing] == n)
        assert np.all(np.isinf(dist[i][missing]))


def test_chunks_cover_the_range_once() -> None:
    parts = list(chunks(10, 3))
    assert [(p.start, p.stop) for p in parts] == [(0, 3), (3, 6), (6, 9), (9, 10)]
    assert list(chunks(0, 3)) == []


def test_median_spacing_equals_brute_force(rng: np.random.Generator) -> None:
    points = _cloud_with_duplicates(rng, 300)
    full = _brute(points, points)
    np.fill_diagonal(full, np.inf)
    expected = float(np.median(full.min(axis=1)))
    assert median_spacing(build_tree(points), points) == pytest.approx(expected, abs=1e-12)


def test_median_spacing_of_a_grid_is_the_step() -> None:
    g = np.arange(6) * 0.25
    points = np.stack(np.meshgrid(g, g, g), axis=-1).reshape(-1, 3)
    assert median_spacing(build_tree(points), points) == pytest.approx(0.25)


def test_median_spacing_is_zero_when_most_points_are_duplicated(
    rng: np.random.Generator,
) -> None:
    base = rng.normal(size=(40, 3))
    points = np.vstack([base, base, base[:10]])
    assert median_spacing(build_tree(points), points) == 0.0
    single = np.zeros((1, 3))
    assert median_spacing(build_tree(single), single) == 0.0


# Integer coordinates on a tiny grid: duplicates and distance ties are common.
_grid_clouds = arrays(
    np.float64,
    st.tuples(st.integers(2, 40), st.just(3)),
    elements=st.integers(-3, 3).map(float),
)


@given(points=_grid_clouds, k=st.integers(1, 12))
def test_knn_matches_brute_force_on_grid_clouds(points: np.ndarray, k: int) -> None:
    dist, idx = knn(build_tree(points), points, k)
    full = _brute(points, points)
    kk = min(k, len(points))
    np.testing.assert_allclose(dist, np.sort(full, axis=1)[:, :kk], atol=1e-12)
    np.testing.assert_allclose(
        np.take_along_axis(full, idx.astype(np.int64), axis=1), dist, atol=1e-12
    )


@given(points=_grid_clouds, radius=st.floats(0.5, 4.0))
def test_capped_counts_match_brute_force_on_grid_clouds(points: np.ndarray, radius: float) -> None:
    n = len(points)
    dist, _ = knn(build_tree(points), points, n, upper_bound=radius)
    full = _brute(points, points)
    # Grid distances are square roots of integers: keep clear of a tie with the radius.
    if np.any(np.isclose(full, radius, rtol=0, atol=1e-9)):
        return
    np.testing.assert_array_equal(np.isfinite(dist).sum(axis=1), (full < radius).sum(axis=1))


@pytest.mark.parametrize("k", [1, 5, 32])
def test_self_knn_last_only_is_the_last_column(rng: np.random.Generator, k: int) -> None:
    # More rows than one chunk, so the chunked path is the one checked.
    points = _cloud_with_duplicates(rng, CHUNK + 1000)
    dist, _ = self_knn(points, k)
    last, idx_last = self_knn(points, k, last_only=True)
    ref, _ = knn(build_tree(points), points, k)
    np.testing.assert_array_equal(dist, ref)
    np.testing.assert_array_equal(last[:, 0], ref[:, -1])
    got = np.linalg.norm(points[idx_last] - points[:, None, :], axis=2)
    np.testing.assert_allclose(got, ref, rtol=1e-12, atol=0)


#: A child process that queries under an address-space limit too low for a thread's stack.
#: Thread stacks are set to 256 MiB and the limit to 64 MiB above what the process has mapped:
#: no thread of the threaded query can start ("can't start new thread", as in a service worker
#: whose RLIMIT_AS budget its data has nearly used up), while the one-thread query's own
#: arrays fit (two chunks at k = 8 need about 24 MiB: measured). No thread runs before the
#: limit: glibc would keep an exited thread's stack mapped and reuse it.
_LIMITED_CHILD = """
import json, resource, sys, threading
import numpy as np
from scanclean.core.neighbors import CHUNK, build_tree, knn

seed, upper_bound = int(sys.argv[1]), float(sys.argv[2])
rng = np.random.default_rng(seed)
points = rng.uniform(-1.0, 1.0, size=(4000, 3))
queries = rng.uniform(-1.2, 1.2, size=(CHUNK + 500, 3))  # the fallback's chunk, and one after
tree = build_tree(points)
ref_d, ref_i = tree.query(queries, k=8, distance_upper_bound=upper_bound, workers=1)

def mapped():
    with open("/proc/self/status") as status:
        return next(int(line.split()[1]) * 1024 for line in status if line.startswith("VmSize"))

threading.stack_size(256 * 2**20)
resource.setrlimit(resource.RLIMIT_AS, (mapped() + 64 * 2**20, resource.RLIM_INFINITY))
try:
    tree.query(queries[:100], k=8, distance_upper_bound=upper_bound, workers=-1)
    refused = ""
except RuntimeError as error:
    refused = str(error)
dist, idx = knn(tree, queries, 8, upper_bound=upper_bound)
print(json.dumps({
    "refused": refused,
    "dist_equal": bool(np.array_equal(dist, ref_d)),
    "idx_equal": bool(np.array_equal(idx, ref_i)),
}))
"""


@pytest.mark.skipif((os.cpu_count() or 1) < 2, reason="one CPU: scipy's query starts no threads")
@pytest.mark.parametrize("upper_bound", [np.inf, 0.15])
def test_knn_without_threads_equals_the_one_thread_query(
    rng: np.random.Generator, upper_bound: float
) -> None:
    # A real address-space limit in a child process (RLIMIT_NPROC would not do: a process
    # with CAP_SYS_RESOURCE, as root here, is exempt from it: checked).
    seed = int(rng.integers(2**31))
    out = subprocess.run(
        [sys.executable, "-c", _LIMITED_CHILD, str(seed), str(upper_bound)],
        cwd=REPO, capture_output=True, text=True, check=False, timeout=120,
    )  # fmt: skip
    assert out.returncode == 0, out.stderr
    found = json.loads(out.stdout.strip().splitlines()[-1])
    # The condition is reproduced: scipy's threaded query cannot start its threads ...
    assert "can't start new thread" in found["refused"], found
    # ... and knn answers what the one-thread query answers, in every chunk.
    assert found["dist_equal"], found
    assert found["idx_equal"], found
