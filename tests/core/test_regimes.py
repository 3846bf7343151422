"""core.regimes: a scan whose noise varies severalfold is denoised in parts of like noise.

The case that motivated it is a plane whose right half is ten or twenty times as noisy as its
left: with the whole cloud's parameters the noisy half lost 3.4 % / 19.5 % of its points and
kept 70 % / 72 % of its noise (RMS height 0.0070 / 0.0143 for an input σ of 0.01 / 0.02).
Clouds of one noise level, with or without stray points, must not be split.
"""

from __future__ import annotations

import numpy as np
import numpy.typing as npt
import pytest

from scanclean.core.params import DenoiseParams
from scanclean.core.pipeline import Label, denoise
from scanclean.core.regimes import noise_regimes
from scanclean.core.synthetic import SurfaceName, make_pole, make_scan, make_wall


def _two_noise_plane(
    rng: np.random.Generator, noisy: float, n: int = 40_000
) -> tuple[npt.NDArray[np.float64], npt.NDArray[np.bool_]]:
    """A 2 × 2 plane of ``n`` points (spacing about 0.01), σ = 0.001 on its left half and
    ``noisy`` on its right; also which points are on the right."""
    xy = rng.uniform(0.0, 2.0, (n, 2))
    right = xy[:, 0] >= 1.0
    z = rng.normal(size=n) * np.where(right, noisy, 0.001)
    return np.column_stack([xy, z]), right


@pytest.mark.parametrize("noisy", [0.01, 0.02])
def test_the_noisy_half_of_a_plane_is_its_own_regime(
    rng: np.random.Generator, noisy: float
) -> None:
    points, right = _two_noise_plane(rng, noisy)
    regime = noise_regimes(points)
    assert regime is not None
    assert np.mean(regime[right] == 1) >= 0.95  # measured 0.976-0.994
    assert np.mean(regime[~right] == 0) >= 0.98  # measured 0.994-0.999


@pytest.mark.parametrize("noisy", [0.01, 0.02])
def test_the_noisy_half_of_a_plane_is_denoised_and_kept(
    rng: np.random.Generator, noisy: float
) -> None:
    """Seeds 0-1: the noisy half lost 0.86-0.88 % / 1.56-1.71 % of its points (3.4-3.7 % /
    19.5-20.1 % in one regime), RMS height 0.0014 / 0.0031-0.0032 (0.0067-0.0070 /
    0.0142-0.0143); the quiet half lost 0.25-0.26 % (0.01-0.02 %): its border with the other
    regime is a border of the scan to it."""
    points, right = _two_noise_plane(rng, noisy)
    r = denoise(points)
    assert r.counts["noise_regimes"] == 2
    lost = r.labels != Label.KEPT
    assert lost[right].mean() <= 0.03
    assert lost[~right].mean() <= 0.005
    kept_right = right[r.source_index]
    rms = float(np.sqrt(np.mean(r.points[kept_right, 2] ** 2)))
    assert rms <= 0.25 * noisy, f"RMS height {rms:.4f} left of σ = {noisy}"
    # One plane, one orientation: the regimes' normals agree (at σ = 0.02, 0-10 normals by
    # the border disagreed with the rest over seeds 0, 6 and 7; in one regime, 273-419).
    up = r.normals[:, 2] > 0
    assert min(up.mean(), 1.0 - up.mean()) <= 0.001


def test_one_regime_denoises_the_plane_as_before(rng: np.random.Generator) -> None:
    points, right = _two_noise_plane(rng, 0.02)
    r = denoise(points, DenoiseParams(noise_regimes=False))
    assert "noise_regimes" not in r.counts
    assert np.mean(r.labels[right] != Label.KEPT) >= 0.1  # what the regimes are for


@pytest.mark.parametrize(
    ("surface", "noise", "outliers"),
    [
        ("plane", 0.005, 0.0),
        ("sphere", 0.02, 0.3),
        ("cube", 0.005, 0.3),
        ("torus", 0.01, 0.1),
    ],
)
def test_a_cloud_of_one_noise_level_is_not_split(
    rng: np.random.Generator, surface: SurfaceName, noise: float, outliers: float
) -> None:
    """Stray points are noisy by any plane fit, and a crease's or a curved surface's offsets
    grow with the neighbourhood: neither makes a regime (bench.quality's 51 cases and
    bench.sampled's 72 measured one regime each)."""
    scan = make_scan(surface, 20_000, noise=noise, outliers=outliers, rng=rng)
    assert noise_regimes(scan.points) is None


def test_the_two_sheets_of_a_thin_wall_are_no_noise(rng: np.random.Generator) -> None:
    """Across both sheets of a wall a few spacings thick a plane fit spreads as much as a
    noise band would, but its offsets are bimodal."""
    spacing = np.sqrt(8 / 20_000)
    for gap in (1.5, 3.0, 5.0):
        points, _, _ = make_wall(20_000, gap=gap * spacing, noise=0.1 * spacing, rng=rng)
        assert noise_regimes(points) is None, f"a wall {gap} spacings thick"


@pytest.mark.parametrize("ground_spacing", [0.05, 0.025])
def test_a_thin_pole_is_no_noise(rng: np.random.Generator, ground_spacing: float) -> None:
    """A neighbourhood round a thin pole is flat enough and wide enough for a plane fit,
    whose offsets then spread like a noise band eight times the ground's (16 mm at the
    median, for 2 mm noise): the pole and 911 ground points round its foot were a regime of
    their own. But a quadric explains those offsets (one side of the pole) or their
    magnitudes (the whole pole round its axis), which it cannot do for noise."""
    points, _ = make_pole(ground_spacing=ground_spacing, rng=rng)
    assert noise_regimes(points) is None


def test_the_paper_settings_run_in_one_regime() -> None:
    assert DenoiseParams.paper().noise_regimes is False
