"""core.fuzzy: batched improved fuzzy c-means against a textbook loop and known answers."""

from __future__ import annotations

import numpy as np
import pytest

from scanclean.core.fuzzy import fuzzy_c_means, initial_centres


def _axes(nb: np.ndarray, mask: np.ndarray) -> np.ndarray:
    """First principal axis of every set (what the pipeline passes)."""
    out = np.empty((len(nb), 3))
    for b in range(len(nb)):
        pts = nb[b][mask[b]]
        out[b] = np.linalg.eigh(np.cov(pts.T, bias=True))[1][:, -1]
    return out


def _two_blobs(
    rng: np.random.Generator, sizes: tuple[int, int], gap: float = 10.0, spread: float = 0.5
) -> tuple[np.ndarray, np.ndarray]:
    direction = rng.normal(size=3)
    direction /= np.linalg.norm(direction)
    centre = rng.normal(size=3)
    a = centre + rng.normal(scale=spread, size=(sizes[0], 3))
    b = centre + gap * direction + rng.normal(scale=spread, size=(sizes[1], 3))
    return a, b


def _textbook_fcm(
    x: np.ndarray, init: np.ndarray, m: float, iters: int = 2000
) -> tuple[np.ndarray, np.ndarray]:
    """Bezdek's FCM, one point set, one loop: u_ij = 1 / Σ_l (d_ij / d_il)^(2/(m-1))."""
    v = init.copy()
    for _ in range(iters):
        d = np.linalg.norm(x[:, None, :] - v[None, :, :], axis=2)
        u = 1.0 / ((d[:, :, None] / d[:, None, :]) ** (2 / (m - 1))).sum(axis=2)
        new = (u**m).T @ x / (u**m).sum(axis=0)[:, None]
        if np.max(np.abs(new - v)) < 1e-14:
            v = new
            break
        v = new
    d = np.linalg.norm(x[:, None, :] - v[None, :, :], axis=2)
    u = 1.0 / ((d[:, :, None] / d[:, None, :]) ** (2 / (m - 1))).sum(axis=2)
    return v, u


def _batch(sets: list[np.ndarray], fill: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
    """Pad point sets into (b, K, 3) with a mask; padded slots hold ``fill``."""
    k = max(len(s) for s in sets)
    nb = np.full((len(sets), k, 3), fill)
    mask = np.zeros((len(sets), k), dtype=bool)
    for i, s in enumerate(sets):
        nb[i, : len(s)] = s
        mask[i, : len(s)] = True
    return nb, mask


@pytest.mark.parametrize("gamma", [0.0, 1.0])
def test_two_separated_blobs_give_centres_at_the_blob_means(
    rng: np.random.Generator, gamma: float
) -> None:
    sets, means = [], []
    for sizes in [(30, 30), (20, 44), (50, 14)]:
        a, b = _two_blobs(rng, sizes)
        sets.append(np.vstack([a, b])[rng.permutation(sum(sizes))])
        means.append((a.mean(axis=0), b.mean(axis=0)))
    nb, mask = _batch(sets)
    init = initial_centres(nb, mask, _axes(nb, mask), 2)
    res = fuzzy_c_means(nb, mask, init, gamma=gamma, max_iterations=200, tolerance=1e-10)
    for i, (ma, mb) in enumerate(means):
        c = res.centres[i]
        # Order-free: match each centre to the nearer blob mean.
        if np.linalg.norm(c[0] - ma) > np.linalg.norm(c[0] - mb):
            c = c[::-1]
        # Cross-blob memberships are ~(spread/gap)² -> a bias far below the blob spread.
        np.testing.assert_allclose(c[0], ma, atol=0.02)
        np.testing.assert_allclose(c[1], mb, atol=0.02)


def test_memberships_sum_to_one_on_real_slots_and_zero_on_padding(
    rng: np.random.Generator,
) -> None:
    sets = [rng.normal(size=(n, 3)) for n in (5, 17, 3, 12)]
    nb, mask = _batch(sets, fill=123.0)
    for c in (2, 3, 4):
        init = initial_centres(nb, mask, _axes(nb, mask), c)
        u = fuzzy_c_means(nb, mask, init, max_iterations=30).memberships
        assert u.shape == (4, nb.shape[1], c)
        np.testing.assert_allclose(u.sum(axis=2)[mask], 1.0, atol=1e-12)
        np.testing.assert_array_equal(u[~mask], 0.0)
        assert np.all(u >= 0)


def test_padding_content_does_not_change_the_result(rng: np.random.Generator) -> None:
    sets = [rng.normal(size=(n, 3)) for n in (9, 16, 4)]
    results = []
    for fill in (0.0, -7.5, 1e6):
        nb, mask = _batch(sets, fill=fill)
        init = initial_centres(nb, mask, _axes(nb, mask), 2)
        results.append(fuzzy_c_means(nb, mask, init, max_iterations=40))
    for other in results[1:]:
        np.testing.assert_allclose(other.centres, results[0].centres, atol=1e-12)
        np.testing.assert_allclose(other.memberships, results[0].memberships, atol=1e-12)


def test_one_cluster_gives_the_masked_mean(rng: np.random.Generator) -> None:
    sets = [rng.normal(size=(n, 3)) for n in (4, 11, 7)]
    nb, mask = _batch(sets, fill=50.0)
    init = initial_centres(nb, mask, _axes(nb, mask), 1)
    res = fuzzy_c_means(nb, mask, init)
    assert res.centres.shape == (3, 1, 3)
    for i, s in enumerate(sets):
        np.testing.assert_allclose(init[i, 0], s.mean(axis=0))
        np.testing.assert_allclose(res.centres[i, 0], s.mean(axis=0))
    np.testing.assert_array_equal(res.memberships[..., 0], mask.astype(float))


@pytest.mark.parametrize("m", [2.0, 1.5, 3.0])
def test_gamma_zero_equals_textbook_fcm(rng: np.random.Generator, m: float) -> None:
    a, b = _two_blobs(rng, (12, 9), gap=2.0, spread=0.7)  # overlapping: memberships matter
    x = np.vstack([a, b, rng.uniform(-2, 2, size=(4, 3))])
    nb, mask = x[None], np.ones((1, len(x)), dtype=bool)
    # Start off the data points: textbook FCM divides by zero at a centre on a point.
    init = initial_centres(nb, mask, _axes(nb, mask), 2) + 0.01
    res = fuzzy_c_means(nb, mask, init, fuzziness=m, gamma=0.0, max_iterations=500, tolerance=1e-13)
    v, u = _textbook_fcm(x, init[0], m)
    np.testing.assert_allclose(res.centres[0], v, atol=1e-8)
    np.testing.assert_allclose(res.memberships[0], u, atol=1e-8)


def test_improved_fcm_gives_crisper_memberships(rng: np.random.Generator) -> None:
    # "Short distances shorter, long ones longer": the same data, sharper memberships.
    sets = []
    for _ in range(8):
        a, b = _two_blobs(rng, (20, 20), gap=3.0, spread=0.8)
        sets.append(np.vstack([a, b]))
    nb, mask = _batch(sets)
    init = initial_centres(nb, mask, _axes(nb, mask), 2)
    plain = fuzzy_c_means(nb, mask, init, gamma=0.0, max_iterations=200).memberships
    improved = fuzzy_c_means(nb, mask, init, gamma=1.0, max_iterations=200).memberships
    assert improved.max(axis=2)[mask].mean() > plain.max(axis=2)[mask].mean() + 0.02


def test_initial_centres_are_extremes_along_the_axis_then_farthest_points() -> None:
    x = np.array([[0, 0, 0], [5, 0, 0], [-3, 0, 0], [1, 4, 0], [2, 0.5, 0]], dtype=float)
    nb, mask = x[None], np.ones((1, 5), dtype=bool)
    axis = np.array([[1.0, 0.0, 0.0]])
    two = initial_centres(nb, mask, axis, 2)[0]
    np.testing.assert_array_equal(two, [x[2], x[1]])
    three = initial_centres(nb, mask, axis, 3)[0]
    np.testing.assert_array_equal(three[2], x[3])  # farthest from both extremes


@pytest.mark.parametrize("gamma", [0.0, 1.0])
def test_fcm_is_deterministic_and_converges_on_clustered_sets(
    rng: np.random.Generator, gamma: float
) -> None:
    sets = [np.vstack(_two_blobs(rng, (15, 15), gap=4.0)) for _ in range(5)]
    nb, mask = _batch(sets)
    init = initial_centres(nb, mask, _axes(nb, mask), 2)
    one = fuzzy_c_means(nb, mask, init, gamma=gamma, max_iterations=300, tolerance=1e-9)
    two = fuzzy_c_means(nb, mask, init, gamma=gamma, max_iterations=300, tolerance=1e-9)
    assert one.centres.tobytes() == two.centres.tobytes()
    assert one.memberships.tobytes() == two.memberships.tobytes()
    assert one.iterations < 100
