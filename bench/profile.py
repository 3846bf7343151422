"""Where a denoise spends its time: wall and CPU seconds per compiled kernel and k-NN call.

Usage::

    python -m bench.profile [--size 1000000] [--seed 0]

Input: the torus case of :mod:`bench.speed` (1 % noise, 10 % outliers). The kernels of
:mod:`core._kernels` and the neighbour queries of :mod:`core.neighbors` are wrapped, in every
core module that imported them, by a timer that records wall time and process CPU time (all
threads) exclusive of nested timed calls; "numpy and glue" is the rest of the run. A warm-up
on 5,000 points loads the kernels first. CPU / wall above 1 means the call used both cores.
"""

from __future__ import annotations

import argparse
import functools
import sys
import time
from collections import defaultdict
from collections.abc import Callable
from typing import Any

import numpy as np

from bench.common import header, table
from bench.speed import input_path
from scanclean.core import _kernels, neighbors
from scanclean.core.pipeline import denoise

#: Module attributes to time: the compiled kernels and the neighbour queries.
_NEIGHBOR_CALLS = ("build_tree", "knn", "self_knn")


class Profile:
    """Exclusive wall and CPU seconds per name (a call's time minus its timed callees)."""

    def __init__(self) -> None:
        self.wall: dict[str, float] = defaultdict(float)
        self.cpu: dict[str, float] = defaultdict(float)
        self.calls: dict[str, int] = defaultdict(int)
        self._stack: list[list[float]] = []  # per open call: [wall, cpu] of its timed callees

    def wrap(self, name: str, fn: Callable[..., Any]) -> Callable[..., Any]:
        @functools.wraps(fn)
        def timed(*args: Any, **kwargs: Any) -> Any:
            # Neighbour queries by size: which stage asks for how many is the question.
            label = f"{name} k={args[2]} of {len(args[1]):,}" if name == "knn" else name
            self._stack.append([0.0, 0.0])
            wall, cpu = time.perf_counter(), time.process_time()
            try:
                return fn(*args, **kwargs)
            finally:
                wall, cpu = time.perf_counter() - wall, time.process_time() - cpu
                inner = self._stack.pop()
                self.wall[label] += wall - inner[0]
                self.cpu[label] += cpu - inner[1]
                self.calls[label] += 1
                if self._stack:
                    self._stack[-1][0] += wall
                    self._stack[-1][1] += cpu

        return timed


def instrument(profile: Profile) -> None:
    """Replace every kernel and neighbour query, in every loaded core module, by its timer."""
    targets: dict[int, tuple[str, Any]] = {}
    for name in dir(_kernels):
        obj = getattr(_kernels, name)
        if hasattr(obj, "py_func"):  # a numba dispatcher
            targets[id(obj)] = (name, obj)
    for name in _NEIGHBOR_CALLS:
        obj = getattr(neighbors, name)
        targets[id(obj)] = (name, obj)
    wrapped = {key: profile.wrap(name, obj) for key, (name, obj) in targets.items()}
    for module_name, module in list(sys.modules.items()):
        if not module_name.startswith("scanclean.core") or module is None:
            continue
        for attr, value in list(vars(module).items()):
            if id(value) in wrapped and targets[id(value)][1] is value:
                setattr(module, attr, wrapped[id(value)])


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--size", type=int, default=1_000_000)
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args(argv)
    points = np.load(input_path(args.size, args.seed))
    denoise(points[:5000])  # load the kernels
    profile = Profile()
    instrument(profile)
    wall, cpu = time.perf_counter(), time.process_time()
    result = denoise(points)
    wall, cpu = time.perf_counter() - wall, time.process_time() - cpu
    print(header())
    print(f"denoise of the torus case, {args.size:,} points\n")
    rows: list[dict[str, Any]] = [
        {"call": name, "calls": profile.calls[name], "wall": profile.wall[name],
         "cpu": profile.cpu[name], "share": 100 * profile.cpu[name] / cpu}
        for name in sorted(profile.cpu, key=lambda n: -profile.cpu[n])
    ]  # fmt: skip
    glue = cpu - sum(profile.cpu.values())
    rows.append({"call": "numpy and glue", "wall": wall - sum(profile.wall.values()),
                 "cpu": glue, "share": 100 * glue / cpu})  # fmt: skip
    rows.append({"call": "total", "wall": wall, "cpu": cpu, "share": 100.0})
    columns = [("call", "call", ""), ("calls", "calls", "d"), ("wall", "wall s", ".2f"),
               ("cpu", "CPU s", ".2f"), ("share", "CPU %", ".1f")]  # fmt: skip
    print(table(rows, columns))
    ss = result.params.small_scale
    print(f"k {ss.k}, passes {ss.passes}; stage timings (ms): {result.timings_ms}")


if __name__ == "__main__":
    main()
