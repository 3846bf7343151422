"""Fork safety (issue 11.9): a program that called ``denoise`` may then fork worker processes.

With numba's default GNU OpenMP threading layer the forked children abort ("fork() called from
a process already using GNU OpenMP") and ``ProcessPoolExecutor`` raises ``BrokenProcessPool``
or hangs. Each check runs in a fresh interpreter with a timeout, so a regression fails the test
instead of hanging the suite.
"""

from __future__ import annotations

import os
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]

_PROGRAM = textwrap.dedent(
    """
    import concurrent.futures
    import multiprocessing
    import threading

    import numba
    import numpy as np

    from scanclean import denoise
    from scanclean.core.synthetic import make_scan


    def kept(seed):
        rng = np.random.default_rng(seed)
        scan = make_scan("sphere", 1500, noise=0.004, outliers=0.05, rng=rng)
        return denoise(scan.points).counts["kept"]


    if __name__ == "__main__":
        expected = [kept(seed) for seed in (1, 2)]  # the parent runs the parallel kernels first
        fork = multiprocessing.get_context("fork")
        with concurrent.futures.ProcessPoolExecutor(2, mp_context=fork) as pool:
            assert list(pool.map(kept, (1, 2), timeout=60)) == expected
        with fork.Pool(2) as pool:
            assert pool.map_async(kept, (1, 2)).get(timeout=60) == expected
        # Two threads at once: the layer must be thread-safe too (workqueue would abort).
        results = {}
        threads = [
            threading.Thread(target=lambda s=s: results.__setitem__(s, kept(s))) for s in (1, 2)
        ]
        for t in threads:
            t.start()
        for t in threads:
            t.join(60)
        assert [results[s] for s in (1, 2)] == expected
        print(numba.threading_layer())
    """
)


def test_denoise_then_fork_and_threads(tmp_path: Path) -> None:
    script = tmp_path / "forks.py"
    script.write_text(_PROGRAM)
    env = {k: v for k, v in os.environ.items() if k != "NUMBA_THREADING_LAYER"}
    env["PYTHONPATH"] = os.pathsep.join([str(REPO), env.get("PYTHONPATH", "")])
    try:
        run = subprocess.run(
            [sys.executable, str(script)], env=env, capture_output=True, text=True, timeout=240
        )
    except subprocess.TimeoutExpired as exc:
        pytest.fail(f"denoise followed by fork hung: {exc.stderr!r}")
    assert run.returncode == 0, run.stderr[-3000:]
    assert "OpenMP" not in run.stderr
    # TBB is a dependency on Linux x86-64: the layer that is both fork- and thread-safe.
    assert run.stdout.split() == ["tbb"], run.stdout
