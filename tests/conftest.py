"""Shared fixtures for the whole suite: a per-test random generator and Hypothesis profiles.

Randomness is explicit and reproducible: every test that needs it takes ``rng``, a
:class:`numpy.random.Generator` seeded from the test's own id, so a test draws the same
numbers whether it runs alone, with ``-k``, in parallel or in the whole suite (a single
generator shared by the session would hand each test different numbers depending on what ran
before it). Set ``SCANCLEAN_TEST_SEED`` to draw a different but equally reproducible set.

Hypothesis runs derandomized (the same examples on every run, no example database) under the
``scanclean`` profile; ``HYPOTHESIS_PROFILE=explore`` searches more widely and at random.

Two guards for a checkout without ``../shared/`` (the real scans) and for tests that fail
half-way: a test that stops on a missing file under ``../shared/`` is reported as skipped,
naming the file, when that folder is absent; and at the end of the session every
``scanclean serve`` process the tests started and did not stop is killed.
"""

from __future__ import annotations

import os
import signal
import sys
import zlib
from collections.abc import Generator
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, settings

# The checkout goes first on sys.path, so ``scanclean`` (and its core/service symlinks) is
# this working tree's even when another copy is installed.
_ROOT = str(Path(__file__).resolve().parents[1])
#: The real scans, beside the checkout (read-only).
SHARED = Path(_ROOT).parent / "shared"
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
    print_blob=True,  # a failure prints @reproduce_failure(...) to replay it alone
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


@pytest.hookimpl(wrapper=True)
def pytest_runtest_call(item: pytest.Item) -> Generator[None, None, None]:
    """A missing ``../shared/`` file, when ``../shared/`` itself is missing, is a skip."""
    try:
        return (yield)
    except FileNotFoundError as exc:
        missing = Path(str(exc.filename or ""))
        if not SHARED.is_dir() and missing.is_relative_to(SHARED):
            pytest.skip(f"needs the shared scans (../shared/ is missing): {missing}")
        raise


def pytest_sessionfinish(session: pytest.Session) -> None:
    """Kill any ``scanclean serve`` child of this process that a test left running."""
    for pid in _leftover_servers():
        try:
            os.kill(pid, signal.SIGKILL)
            os.waitpid(pid, 0)
        except (ProcessLookupError, ChildProcessError):
            pass


def _leftover_servers() -> list[int]:
    """Children of this process running ``scanclean serve`` (Linux ``/proc``; else none)."""
    found = []
    for stat in Path("/proc").glob("[0-9]*/stat"):
        try:
            parent = int(stat.read_text().rsplit(") ", 1)[1].split()[1])
            argv = (stat.parent / "cmdline").read_bytes().split(b"\0")
        except (OSError, IndexError, ValueError):
            continue  # gone meanwhile, or not ours to read
        if parent == os.getpid() and b"scanclean" in b" ".join(argv) and b"serve" in argv:
            found.append(int(stat.parent.name))
    return found
