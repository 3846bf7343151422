"""Scale measurement and parameter resolution (core.defaults)."""

from __future__ import annotations

import numpy as np
import pytest

from scanclean.core.defaults import K_MIN, K_QUADRIC, check_lengths, measure_scale, resolve_params
from scanclean.core.errors import DegenerateInputError, ParameterError
from scanclean.core.neighbors import build_tree
from scanclean.core.params import DenoiseParams, LargeScaleParams, Scale
from scanclean.core.synthetic import make_scan, make_wall


def _grid(step: float, n: int = 60) -> np.ndarray:
    u, v = np.meshgrid(np.arange(n) * step, np.arange(n) * step)
    return np.column_stack([u.ravel(), v.ravel(), np.zeros(n * n)])


def test_spacing_of_a_grid_is_its_step() -> None:
    points = _grid(0.25)
    scale = measure_scale(points, build_tree(points))
    assert scale.spacing == pytest.approx(0.25)
    assert scale.noise == pytest.approx(0.0, abs=1e-12)
    # The 12th neighbour of a square grid point lies at distance 2 steps.
    assert scale.radius12 == pytest.approx(0.5)


@pytest.mark.parametrize("sigma_in_spacings", [0.2, 1.0, 2.0])
def test_noise_along_the_normal_is_measured(
    rng: np.random.Generator, sigma_in_spacings: float
) -> None:
    points = _grid(1.0, 120)
    sigma = sigma_in_spacings * 1.0
    points[:, 2] = rng.normal(scale=sigma, size=len(points))
    scale = measure_scale(points, build_tree(points))
    # Within 30 %: enough to set neighbourhood sizes and the residual floor.
    assert scale.noise == pytest.approx(sigma, rel=0.3)


def test_all_coincident_points_are_degenerate() -> None:
    points = np.ones((50, 3))
    with pytest.raises(DegenerateInputError, match="all points coincide"):
        measure_scale(points, build_tree(points))


def test_resolved_lengths_scale_with_the_cloud(rng: np.random.Generator) -> None:
    points = _grid(1.0, 80)
    points[:, 2] = rng.normal(scale=0.5, size=len(points))
    params = DenoiseParams()
    resolved = []
    for factor in (1.0, 1000.0):
        scaled = points * factor
        scale = measure_scale(scaled, build_tree(scaled))
        resolved.append(resolve_params(params, scale, len(scaled)))
    small, large = resolved
    assert large.large_scale.radius == pytest.approx(1000 * small.large_scale.radius)
    assert large.scale.noise == pytest.approx(1000 * small.scale.noise)
    assert large.small_scale.k == small.small_scale.k
    assert large.small_scale.passes == small.small_scale.passes


def test_given_values_are_kept() -> None:
    scale = Scale(spacing=1.0, noise=0.1)
    params = DenoiseParams.model_validate(
        {"large_scale": {"radius": 7.0}, "small_scale": {"k": 40}}
    )
    resolved = resolve_params(params, scale, 10_000)
    assert resolved.large_scale.radius == 7.0
    assert resolved.small_scale.k == 40


@pytest.mark.parametrize(
    ("large_scale", "expected"),
    [({}, True), ({"min_neighbors": 8}, False), ({"adaptive_radius": False}, False),
     ({"local_min_neighbors": False}, False)],
)  # fmt: skip
def test_the_count_threshold_follows_the_surface_only_where_it_is_derived(
    large_scale: dict[str, object], expected: bool
) -> None:
    # A min_neighbors given is exact; so is the paper's single sphere.
    params = DenoiseParams.model_validate({"large_scale": large_scale})
    resolved = resolve_params(params, Scale(spacing=1.0, noise=0.1, radius12=2.0), 10_000)
    assert resolved.large_scale.local_min_neighbors is expected


def test_low_noise_runs_one_pass_and_high_noise_two() -> None:
    quiet = resolve_params(DenoiseParams(), Scale(spacing=1.0, noise=0.1, radius12=2.0), 10_000)
    # Quadric fits on a shape with some detail (smooth ones run a pass more: next test).
    noisy = resolve_params(
        DenoiseParams(), Scale(spacing=1.0, noise=1.0, facing=0.1, radius12=2.0), 10_000
    )
    assert (quiet.small_scale.passes, noisy.small_scale.passes) == (1, 2)
    assert quiet.small_scale.k is not None
    assert noisy.small_scale.k is not None
    assert noisy.small_scale.k > quiet.small_scale.k


@pytest.mark.parametrize("radius", [1e-9, 1e9])
def test_lengths_that_do_not_fit_the_cloud_are_rejected(radius: float) -> None:
    params = DenoiseParams(large_scale=LargeScaleParams(radius=radius))
    with pytest.raises(ParameterError, match="outside") as info:
        check_lengths(params, Scale(spacing=0.01, noise=0.001), diagonal=10.0)
    assert info.value.field == "large_scale.radius"


@pytest.mark.parametrize("radius", [1e-200, 1e200])
def test_a_support_radius_that_does_not_fit_the_cloud_is_rejected(radius: float) -> None:
    # It was not checked: 1e-200 overflowed a square in the residual test (a RuntimeWarning).
    params = DenoiseParams.model_validate({"small_scale": {"support_radius": radius}})
    with pytest.raises(ParameterError, match="outside") as info:
        check_lengths(params, Scale(spacing=0.01, noise=0.001), diagonal=10.0)
    assert info.value.field == "small_scale.support_radius"


def test_lengths_that_fit_pass() -> None:
    params = DenoiseParams(large_scale=LargeScaleParams(radius=0.05))
    check_lengths(params, Scale(spacing=0.01, noise=0.001), diagonal=10.0)


@pytest.mark.parametrize(("factor", "word"), [(1e200, "overflow"), (1e-200, "underflow")])
def test_a_scale_beyond_float64_is_named_not_called_coincident(factor: float, word: str) -> None:
    points = _grid(0.25) * factor  # distinct points whose squared distances leave float64
    with pytest.raises(DegenerateInputError, match=f"spacing cannot be measured.*{word}"):
        measure_scale(points, build_tree(points))


def test_coincident_points_are_still_called_coincident() -> None:
    points = np.ones((50, 3))
    with pytest.raises(DegenerateInputError, match="all points coincide"):
        measure_scale(points, build_tree(points))


@pytest.mark.parametrize("gap_in_spacings", [3, 5, 10])
@pytest.mark.parametrize("sigma_in_spacings", [0.25, 0.5])
def test_a_facing_sheet_does_not_inflate_the_noise_level(
    rng: np.random.Generator, gap_in_spacings: int, sigma_in_spacings: float
) -> None:
    # A thin wall: the far side lies inside the larger measuring neighbourhoods. Before the
    # own-side fit, σ̂ came out 1.8–5× σ on walls three spacings thick.
    n = 20_000
    spacing = np.sqrt(8.0 / n)
    sigma = sigma_in_spacings * spacing
    points, _, _ = make_wall(n, gap=gap_in_spacings * spacing, noise=sigma, rng=rng)
    scale = measure_scale(points, build_tree(points))
    assert 0.8 <= scale.noise / sigma <= 1.25


def test_stray_points_do_not_count_as_a_facing_sheet(rng: np.random.Generator) -> None:
    # A stray point's 120-neighbourhood is a wide scatter that reads as two sheets: counted,
    # 30 % outliers raised a 2 %-noise sphere's share from 0.05-0.07 to 0.16-0.17 (seeds
    # 0-5) and kept bench.quality's 2 %-noise shapes with 30 % outliers out of quadric mode.
    seed = int(rng.integers(2**32))
    clean, strays = (
        make_scan("sphere", 5000, noise=0.02, outliers=o, rng=np.random.default_rng(seed)).points
        for o in (0.0, 0.3)
    )
    facing_clean, facing_strays = (measure_scale(p).facing for p in (clean, strays))
    assert facing_strays - facing_clean < 0.07, (facing_clean, facing_strays)


@pytest.mark.parametrize(("gap_in_spacings", "quadric"), [(3, False), (5, False), (10, True)])
def test_stage_two_fits_quadrics_over_many_neighbours_only_clear_of_a_facing_sheet(
    rng: np.random.Generator, gap_in_spacings: int, quadric: bool
) -> None:
    # Noise of half a grid spacing is enough for K_QUADRIC neighbours with order 2, unless
    # those neighbourhoods reach the far side of a thin wall (bench.quality wall-g3 at
    # k = 120: 0.77 -> 6.8 ‰ of the diagonal); walls 3 and 5 spacings thick keep a plane
    # fit's k, 10 spacings is clear.
    n = 20_000
    spacing = np.sqrt(8.0 / n)
    points, _, _ = make_wall(n, gap=gap_in_spacings * spacing, noise=0.5 * spacing, rng=rng)
    scale = measure_scale(points, build_tree(points))
    ss = resolve_params(DenoiseParams(), scale, n).small_scale
    assert (ss.k == K_QUADRIC) is quadric, scale.facing
    if quadric:
        assert (ss.k, ss.trilateral_order) == (K_QUADRIC, 2)
    else:
        assert ss.k == ss.residual_k
        assert ss.trilateral_order is None  # the quadric evidence decides
    assert ss.residual_k is not None
    assert K_MIN <= ss.residual_k < K_QUADRIC


def test_the_facing_share_is_measured_only_where_it_can_decide(rng: np.random.Generator) -> None:
    # Below σ̂ = s̄/2 stage 2 fits planes whatever the share, so its 121-neighbour queries are
    # skipped (null); a share nobody measured never opens quadric mode.
    seed = int(rng.integers(2**32))
    quiet, noisy = (
        make_scan("sphere", 5000, noise=n, rng=np.random.default_rng(seed)).points
        for n in (0.002, 0.02)
    )
    quiet_scale = measure_scale(quiet)
    assert quiet_scale.noise < 0.5 * quiet_scale.spacing
    assert quiet_scale.facing is None
    assert resolve_params(DenoiseParams(), quiet_scale, 5000).small_scale.k < K_QUADRIC
    noisy_scale = measure_scale(noisy)
    assert noisy_scale.noise >= 0.5 * noisy_scale.spacing
    assert noisy_scale.facing is not None
    unknown = Scale(spacing=1.0, noise=1.0, facing=None)
    measured = unknown.model_copy(update={"facing": 0.0})
    assert resolve_params(DenoiseParams(), unknown, 10_000).small_scale.k < K_QUADRIC
    assert resolve_params(DenoiseParams(), measured, 10_000).small_scale.k == K_QUADRIC


@pytest.mark.parametrize("noise", [0.5, 1.0, 1.4, 2.0])
def test_quadric_fits_on_a_smooth_shape_run_one_pass_more(noise: float) -> None:
    """Where no K_QUADRIC-neighbourhood holds a second sheet, stage 2 runs one pass more
    (defaults._SMOOTH_FACING); with some detail (facing 0.1) or plane fits (0.5), it does
    not, and a given number of passes is kept."""
    passes = {
        facing: resolve_params(
            DenoiseParams(), Scale(spacing=1.0, noise=noise, facing=facing, radius12=2.0), 10_000
        ).small_scale
        for facing in (0.0, 0.1, 0.5)
    }
    assert passes[0.0].trilateral_order == passes[0.1].trilateral_order == 2
    assert passes[0.5].trilateral_order is None  # plane fits; the order is decided later
    assert passes[0.0].passes == passes[0.1].passes + 1 == passes[0.5].passes + 1
    given = DenoiseParams.model_validate({"small_scale": {"passes": 2}})
    kept = resolve_params(given, Scale(spacing=1.0, noise=noise, facing=0.0, radius12=2.0), 10_000)
    assert kept.small_scale.passes == 2
