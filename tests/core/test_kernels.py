"""core._kernels: the vectorisable exp, the two SIMD kernels and the masked row median and mean
against references.

``mean_shift_modes`` and ``trilateral_shift`` sum over the neighbours in SIMD lanes
(reassociated) with a polynomial exp; the references below are the scalar loops they replaced
(``math.exp``, a ``continue`` for every neighbour outside the h_s sphere or of weight 0, sums in
neighbour order), in plain Python. The two must agree to rounding.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
import pytest
from numba import njit

from scanclean.core._kernels import (
    _EXP_HI,
    _EXP_LO,
    _SIMD,
    _exp,
    masked_row_mean,
    masked_row_median,
    mean_shift_modes,
    trilateral_shift,
)
from scanclean.core.features import local_frames
from scanclean.core.mean_shift import Modes, cluster_modes
from scanclean.core.neighbors import build_tree, knn

K = 16


@njit(fastmath=_SIMD)
def _exp_loop(x: np.ndarray) -> Any:
    """_exp over an array, inlined and vectorised with the kernels' fast-math flags."""
    out = np.empty_like(x)
    for i in range(x.size):
        out[i] = _exp(x[i])
    return out


def _ulps(got: np.ndarray, want: np.ndarray) -> np.ndarray:
    """|got − want| in units in the last place of want."""
    out: np.ndarray = np.abs(got - want) / np.spacing(want)
    return out


def test_exp_is_within_one_ulp_of_math_exp(rng: np.random.Generator) -> None:
    x = np.concatenate(
        [
            np.linspace(_EXP_LO, 709.43, 1_000_001),
            rng.uniform(-50.0, 0.0, 200_000),
            -rng.exponential(3.0, 200_000),  # the kernels' arguments: −r²/2
            rng.uniform(-1e-8, 1e-8, 1000),
            [0.0, -0.0, _EXP_LO, 709.43],
        ]
    )
    want = np.array([math.exp(v) for v in x])
    for got in (_exp_loop(x), np.array([_exp(v) for v in x[::97]])):
        sub = want if len(got) == len(want) else want[::97]
        assert np.all(np.isfinite(got))
        assert np.max(_ulps(got, sub)) <= 1.0
    assert _exp(0.0) == 1.0


def test_exp_underflows_to_zero_and_overflows_to_inf() -> None:
    # Below the smallest normal result: 0 (math.exp is subnormal down to −745.1, then 0).
    x = np.concatenate([np.linspace(-745.2, _EXP_LO, 10_001)[:-1], [-800.0, -1e300, -np.inf]])
    assert np.all(_exp_loop(x) == 0.0)
    assert all(_exp(v) == 0.0 for v in x[::500])
    tiny = np.array([math.exp(v) for v in x])
    assert np.max(tiny) < 2.3e-308  # what was flushed was subnormal indeed
    # Just above: normal and accurate.
    edge = np.linspace(_EXP_LO, _EXP_LO + 1.0, 10_001)
    assert np.max(_ulps(_exp_loop(edge), np.array([math.exp(v) for v in edge]))) <= 1.0
    big = np.array([709.79, 710.0, 1e300, np.inf])
    assert np.all(_exp_loop(big) == np.inf)
    assert math.isnan(_exp(math.nan))
    assert np.isnan(_exp_loop(np.array([np.nan, 0.0])))[0]
    # Between 709.43 and the overflow, n is clamped at 1023: finite, to ~10⁻¹³ relative.
    top = np.linspace(709.43, _EXP_HI - 1e-10, 10_001)
    rel = np.abs(_exp_loop(top) / np.array([math.exp(v) for v in top]) - 1.0)
    assert np.max(rel) < 1e-13


def _ref_mean_shift(
    points: np.ndarray,
    normals: np.ndarray,
    curvature: np.ndarray,
    idx: np.ndarray,
    h_s: float,
    h_n: float,
    h_k: float,
    gaussian: bool,
    max_iter: int,
    step: float,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The scalar kernel of commit 2fd4600, in Python."""
    pos, nrm, cur = points.copy(), normals.copy(), curvature.copy()
    for i in range(len(idx)):
        y = points[i].tolist()
        nv = normals[i].tolist()
        yk = float(curvature[i])
        for _ in range(max_iter):
            sw, sp, st, sk = 0.0, [0.0] * 3, [0.0] * 3, 0.0
            for j in idx[i]:
                p, m = points[j].tolist(), normals[j].tolist()
                if sum((p[a] - y[a]) ** 2 for a in range(3)) > h_s * h_s:
                    continue
                dot = m[0] * nv[0] + m[1] * nv[1] + m[2] * nv[2]
                dk = float(curvature[j]) - yk
                r2 = max(2.0 - 2.0 * abs(dot), 0.0) / (h_n * h_n) + dk * dk / (h_k * h_k)
                w = math.exp(-0.5 * r2) if gaussian else max(1.0 - r2, 0.0)
                if w == 0.0:
                    continue
                sgn = w if dot >= 0.0 else -w
                sw += w
                sp = [sp[a] + w * p[a] for a in range(3)]
                st = [st[a] + sgn * m[a] for a in range(3)]
                sk += w * float(curvature[j])
            if sw == 0.0:
                break
            o = [v / sw for v in sp]
            norm = math.sqrt(sum(v * v for v in st))
            turned = 0.0
            if norm > 0.0:
                m = [v / norm for v in st]
                dot = m[0] * nv[0] + m[1] * nv[1] + m[2] * nv[2]
                turned = max(2.0 - 2.0 * abs(dot), 0.0) / (h_n * h_n)
                nv = m
            ok = sk / sw
            moved = sum((o[a] - y[a]) ** 2 for a in range(3)) / (h_s * h_s)
            moved = max(moved, turned, (ok - yk) ** 2 / (h_k * h_k))
            y, yk = o, ok
            if moved <= step * step:
                break
        pos[i] = y
        if np.dot(nv, normals[i]) < 0.0:
            nv = [-v for v in nv]
        nrm[i] = nv
        cur[i] = yk
    return pos, nrm, cur


def _ref_trilateral(
    points: np.ndarray,
    normals: np.ndarray,
    curvature: np.ndarray,
    segments: np.ndarray,
    idx: np.ndarray,
    s1: float,
    s2: float,
    s3: float,
    h_n: float,
    h_k: float,
    gaussian: bool,
) -> np.ndarray:
    """The scalar kernel of commit 2fd4600, in Python."""
    shift = np.zeros(len(idx))
    for i in range(len(idx)):
        num = den = 0.0
        for j in idx[i]:
            d = (points[j] - points[i]).tolist()
            nv = normals[i].tolist()
            h = d[0] * nv[0] + d[1] * nv[1] + d[2] * nv[2]
            dk = float(curvature[j] - curvature[i])
            big_g = math.exp(s1 * (d[0] ** 2 + d[1] ** 2 + d[2] ** 2) + s2 * h * h + s3 * dk * dk)
            if segments[j] == segments[i]:
                big_g *= 2.0
            m = normals[j].tolist()
            dot = m[0] * nv[0] + m[1] * nv[1] + m[2] * nv[2]
            r2 = max(2.0 - 2.0 * abs(dot), 0.0) / (h_n * h_n) + dk * dk / (h_k * h_k)
            g = math.exp(-0.5 * r2) if gaussian else max(1.0 - r2, 0.0)
            num += big_g * g * h
            den += big_g * g
        if den > 0.0:
            shift[i] = num / den
    return shift


def _cloud(rng: np.random.Generator, n: int = 500) -> dict[str, Any]:
    """A noisy quarter sphere with a crease-free bump and 10 % outliers, PCA normals of random
    sign, the pipeline's default bandwidths (DESIGN §2)."""
    surface = rng.normal(size=(int(0.9 * n), 3))
    surface /= np.linalg.norm(surface, axis=1, keepdims=True)
    surface = np.abs(surface) + 0.01 * rng.normal(size=surface.shape)
    outliers = rng.uniform(-0.2, 1.2, size=(n - len(surface), 3))
    points = np.concatenate([surface, outliers])
    dist, idx = knn(build_tree(points), points, K)
    frames = local_frames(points, idx)
    flip = rng.random(n) < 0.5
    normals = np.where(flip[:, None], -frames.normals, frames.normals)
    return {
        "points": points,
        "normals": np.ascontiguousarray(normals),
        "curvature": frames.curvature,
        "idx": idx,
        "h_s": float(np.median(dist[:, -1])),
        "h_n": 0.5,
        "h_k": max(2.0 * float(np.std(frames.curvature)), 0.02),
    }


@pytest.mark.parametrize("gaussian", [True, False])
def test_mean_shift_modes_equal_the_scalar_reference(
    rng: np.random.Generator, gaussian: bool
) -> None:
    c = _cloud(rng)
    args = (c["points"], c["normals"], c["curvature"], c["idx"], c["h_s"], c["h_n"], c["h_k"])
    got = mean_shift_modes(*args, gaussian, 20, 1e-3)
    want = _ref_mean_shift(*args, gaussian, 20, 1e-3)
    # The modes moved (the comparison is not of inputs that stayed put).
    assert np.median(np.linalg.norm(want[0] - c["points"], axis=1)) > 1e-3 * c["h_s"]
    np.testing.assert_allclose(got[0], want[0], rtol=0, atol=1e-12 * c["h_s"])
    np.testing.assert_allclose(got[1], want[1], rtol=0, atol=1e-12)
    np.testing.assert_allclose(got[2], want[2], rtol=0, atol=1e-12 * c["h_k"])
    # The filtered normals keep the side of the input normals (both signs occur).
    assert np.all(np.sum(got[1] * c["normals"], axis=1) >= 0.0)
    bw = {"spatial_bandwidth": c["h_s"], "normal_bandwidth": c["h_n"],
          "curvature_bandwidth": c["h_k"]}  # fmt: skip
    np.testing.assert_array_equal(
        cluster_modes(Modes(*got), c["idx"], **bw), cluster_modes(Modes(*want), c["idx"], **bw)
    )


@pytest.mark.parametrize("gaussian", [True, False])
def test_trilateral_shift_equals_the_scalar_reference(
    rng: np.random.Generator, gaussian: bool
) -> None:
    c = _cloud(rng)
    segments = (c["points"][:, 0] > 0.5).astype(np.int32)  # two segments, both weights occur
    h_s = c["h_s"]
    args = (c["points"], c["normals"], c["curvature"], segments, c["idx"],
            -0.5 / (h_s / 2) ** 2, -0.5 / (0.01) ** 2, -0.5 / 0.05**2, c["h_n"], c["h_k"],
            gaussian)  # fmt: skip
    got = trilateral_shift(*args)
    want = _ref_trilateral(*args)
    assert np.median(np.abs(want)) > 1e-3 * h_s
    np.testing.assert_allclose(got, want, rtol=0, atol=1e-12 * h_s)


def test_masked_row_median_equals_numpys_median_of_the_usable_neighbours(
    rng: np.random.Generator,
) -> None:
    """Column 0 (the row itself) never counts; a row without a usable neighbour gets NaN."""
    n, k = 300, 9
    values = rng.normal(size=n)
    idx = rng.integers(0, n, size=(n, k)).astype(np.int32)
    usable = rng.random(n) < 0.6
    usable[idx[0, 1:]] = False  # row 0: none usable
    got = masked_row_median(values, idx, usable)
    for i in range(n):
        nb = idx[i, 1:][usable[idx[i, 1:]]]
        want = np.median(values[nb]) if len(nb) else np.nan
        np.testing.assert_equal(got[i], want)
    assert np.isnan(got[0])


def test_masked_row_mean_counts_only_usable_finite_neighbours(rng: np.random.Generator) -> None:
    n, k = 300, 9
    values = rng.normal(size=n)
    values[rng.random(n) < 0.1] = np.inf
    idx = rng.integers(0, n, size=(n, k)).astype(np.int32)
    usable = rng.random(n) < 0.6
    usable[idx[0, 1:]] = False
    mean, count = masked_row_mean(values, idx, usable)
    for i in range(n):
        nb = idx[i, 1:][usable[idx[i, 1:]] & np.isfinite(values[idx[i, 1:]])]
        assert count[i] == len(nb)
        np.testing.assert_allclose(mean[i], values[nb].mean() if len(nb) else 0.0, rtol=1e-12)
    assert count[0] == 0
