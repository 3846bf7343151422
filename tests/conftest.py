"""Shared fixtures for the whole suite: a per-test random generator and Hypothesis profiles.

Randomness is explicit and reproducible: every test that needs it takes ``rng``, a
:class:`numpy.random.Generator` seeded from the test's own id, so a test draws the same
numbers whether it runs alone, with ``-k``, in parallel or in the whole suite (a single
generator shared by the session would hand each test different numbers depending on what ran
before it). Set ``SCANCLEAN_TEST_SEED`` to draw a different but equally reproducible set.

Hypothesis runs derandomized (the same examples on every run, no example database) under the
``scanclean`` profile; ``HYPOTHESIS_PROFILE=explore`` searches more widely and at random.
"""

from __future__ import annotations

import os
import sys
import zlib
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, settings

# The checkout goes first on sys.path, so ``scanclean`` (and its core/service symlinks) is
# this working tree's even when another copy is installed.
_ROOT = str(Path(__file__).resolve().parents[1])
if sys.path[:1] != [_ROOT]:
    sys.path.insert(0, _ROOT)

#: Base seed of the suite; ``SCANCLEAN_TEST_SEED=N`` re-draws every random input at once.
SUITE_SEED = int(os.environ.get("SCANCLEAN_TEST_SEED", "20140101"))

settings.register_profile(
    "scanclean",
    derandomize=True,
    database=None,
    deadline=None,
    max_examples=40,
    suppress_health_check=[HealthCheck.too_slow],
)
settings.register_profile("explore", deadline=None, max_examples=500)
settings.load_profile(os.environ.get("HYPOTHESIS_PROFILE", "scanclean"))


@pytest.fixture(scope="session")
def suite_seed() -> int:
    """The suite's base seed (see :data:`SUITE_SEED`)."""
    return SUITE_SEED


@pytest.fixture
def rng(request: pytest.FixtureRequest, suite_seed: int) -> np.random.Generator:
    """A generator seeded from the suite seed and the test's node id (stable across runs)."""
    return np.random.default_rng([suite_seed, zlib.crc32(request.node.nodeid.encode())])
