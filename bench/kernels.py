"""Micro-benchmark of the two hottest kernels, old against new, in the same process.

Usage::

    python -m bench.kernels [--sizes 200000 1000000] [--repeats 3] [--seed 0]

Input: the torus case of :mod:`bench.speed` (1 % noise, 10 % outliers). One denoise per size
runs stage 1 and the first pass of stage 2 up to the trilateral filter and records the exact
arguments of :func:`core._kernels.mean_shift_modes` and :func:`core._kernels.trilateral_shift`
(with the reference kernels below doing the work, so the recorded input does not depend on the
kernels under test); they are cached under ``bench/results/cache/``. Then the reference and the
current kernel run alternately ``--repeats`` times each (the best wall and CPU seconds are
reported) and their outputs are compared: positions and trilateral moves in units of h_s,
normals in δ-free absolute units, curvature in units of h_κ, and the segment labels that
:func:`core.mean_shift.cluster_modes` gives for either set of modes.

The reference kernels are :mod:`core._kernels`' ``mean_shift_modes`` and ``trilateral_shift``
as of commit 2fd4600 (scalar loops with ``math.exp`` and early ``continue``), copied verbatim.
"""

from __future__ import annotations

import argparse
import math
import time
from collections.abc import Callable, Sequence
from typing import Any

import numpy as np
from numba import njit, prange

from bench.common import header, table, write_json
from bench.speed import CACHE, input_path
from scanclean.core import _kernels, pipeline
from scanclean.core import mean_shift as mean_shift_module
from scanclean.core import trilateral as trilateral_module
from scanclean.core.mean_shift import Modes, cluster_modes
from scanclean.core.params import DenoiseParams, SmallScaleParams


@njit(parallel=True, cache=True)
def ref_mean_shift_modes(  # type: ignore[no-untyped-def]
    points, normals, curvature, idx, h_s, h_n, h_k, gaussian, max_iter, step
):
    """Joint-domain mean shift from every point; returns (positions, normals, curvature).

    ``step`` is the convergence tolerance relative to the bandwidths (dimensionless).
    """
    n, k = idx.shape
    pos = points.copy()
    nrm = normals.copy()
    cur = curvature.copy()
    h_s2 = h_s * h_s
    inv_n2 = 1.0 / (h_n * h_n)
    inv_k2 = 1.0 / (h_k * h_k)
    for i in prange(n):
        # The neighbours' data, gathered once into one contiguous block: every iteration then
        # reads L1-resident memory instead of seven scattered loads per neighbour.
        nb = np.empty((k, 7))
        for s in range(k):
            j = idx[i, s]
            nb[s, 0], nb[s, 1], nb[s, 2] = points[j, 0], points[j, 1], points[j, 2]
            nb[s, 3], nb[s, 4], nb[s, 5] = normals[j, 0], normals[j, 1], normals[j, 2]
            nb[s, 6] = curvature[j]
        yx, yy, yz = points[i, 0], points[i, 1], points[i, 2]
        nx, ny, nz = normals[i, 0], normals[i, 1], normals[i, 2]
        yk = curvature[i]
        for _ in range(max_iter):
            sw = 0.0
            sx = sy = sz = 0.0
            tx = ty = tz = 0.0
            sk = 0.0
            for s in range(k):
                px, py, pz = nb[s, 0], nb[s, 1], nb[s, 2]
                dx = px - yx
                dy = py - yy
                dz = pz - yz
                if dx * dx + dy * dy + dz * dz > h_s2:
                    continue
                mx, my, mz = nb[s, 3], nb[s, 4], nb[s, 5]
                dot = mx * nx + my * ny + mz * nz
                dn2 = max(2.0 - 2.0 * abs(dot), 0.0) * inv_n2
                dk = nb[s, 6] - yk
                r2 = dn2 + dk * dk * inv_k2
                w = math.exp(-0.5 * r2) if gaussian else max(1.0 - r2, 0.0)
                if w == 0.0:
                    continue
                sgn = w if dot >= 0.0 else -w
                sw += w
                sx += w * px
                sy += w * py
                sz += w * pz
                tx += sgn * mx
                ty += sgn * my
                tz += sgn * mz
                sk += w * nb[s, 6]
            if sw == 0.0:
                break
            ox, oy, oz = sx / sw, sy / sw, sz / sw
            norm = math.sqrt(tx * tx + ty * ty + tz * tz)
            turned = 0.0
            if norm > 0.0:
                mx, my, mz = tx / norm, ty / norm, tz / norm
                turned = max(2.0 - 2.0 * abs(mx * nx + my * ny + mz * nz), 0.0) * inv_n2
                nx, ny, nz = mx, my, mz
            ok = sk / sw
            # Converged when the mode settles in every part of the joint domain, each
            # measured in its own bandwidth.
            moved = ((ox - yx) ** 2 + (oy - yy) ** 2 + (oz - yz) ** 2) / h_s2
            moved = max(moved, turned, (ok - yk) ** 2 * inv_k2)
            yx, yy, yz, yk = ox, oy, oz, ok
            if moved <= step * step:
                break
        pos[i, 0], pos[i, 1], pos[i, 2] = yx, yy, yz
        # Keep the filtered normal on the side of the point's own normal.
        if nx * normals[i, 0] + ny * normals[i, 1] + nz * normals[i, 2] < 0.0:
            nx, ny, nz = -nx, -ny, -nz
        nrm[i, 0], nrm[i, 1], nrm[i, 2] = nx, ny, nz
        cur[i] = yk
    return pos, nrm, cur


@njit(parallel=True, cache=True)
def ref_trilateral_shift(  # type: ignore[no-untyped-def]
    points, normals, curvature, segments, idx, s1, s2, s3, h_n, h_k, gaussian
):
    """Signed move w_i along normals[i] of Eq. (8) for every point ((n,) float64).

    s1, s2, s3 are −1/(2σ²) of the spatial, offset and curvature Gaussians; the range kernel
    g between modes uses h_n, h_k as in the mean shift.
    """
    n, k = idx.shape
    shift = np.zeros(n)
    inv_n2 = 1.0 / (h_n * h_n)
    inv_k2 = 1.0 / (h_k * h_k)
    for i in prange(n):
        nx, ny, nz = normals[i, 0], normals[i, 1], normals[i, 2]
        num = 0.0
        den = 0.0
        for t in range(k):
            j = idx[i, t]
            dx = points[j, 0] - points[i, 0]
            dy = points[j, 1] - points[i, 1]
            dz = points[j, 2] - points[i, 2]
            h = dx * nx + dy * ny + dz * nz
            dk = curvature[j] - curvature[i]
            big_g = math.exp(s1 * (dx * dx + dy * dy + dz * dz) + s2 * h * h + s3 * dk * dk)
            if segments[j] == segments[i]:
                big_g *= 2.0
            dot = normals[j, 0] * nx + normals[j, 1] * ny + normals[j, 2] * nz
            r2 = max(2.0 - 2.0 * abs(dot), 0.0) * inv_n2 + dk * dk * inv_k2
            g = math.exp(-0.5 * r2) if gaussian else max(1.0 - r2, 0.0)
            num += big_g * g * h
            den += big_g * g
        if den > 0.0:
            shift[i] = num / den
    return shift


# ---- recording and timing ----

#: Argument names of the two kernels, in order (the recorded calls are stored under these).
_MS_ARGS = ("points", "normals", "curvature", "idx", "h_s", "h_n", "h_k", "gaussian", "max_iter",
            "step")  # fmt: skip
_TRI_ARGS = ("points", "normals", "curvature", "segments", "idx", "s1", "s2", "s3", "h_n", "h_k",
             "gaussian")  # fmt: skip
_CLUSTER_ARGS = ("spatial_bandwidth", "normal_bandwidth", "curvature_bandwidth", "min_size",
                 "typical_curvature")  # fmt: skip


class _RecordedError(Exception):
    """Raised by the recording trilateral kernel: the rest of the denoise is not needed."""


def record(size: int, seed: int = 0) -> dict[str, dict[str, Any]]:
    """The first stage-2 pass's kernel arguments on the torus case (cached on disk).

    Returns ``{"ms": ..., "tri": ..., "cluster": ...}``, each a dict of argument name to value:
    the arguments of ``mean_shift_modes`` and ``trilateral_shift`` and the keyword arguments
    of ``cluster_modes``.
    """
    path = CACHE / f"kernels-torus-{size}-s{seed}.npz"
    if not path.exists():
        calls: dict[str, dict[str, Any]] = {}

        def ms(*args: Any) -> Any:
            calls["ms"] = dict(zip(_MS_ARGS, args, strict=True))
            return ref_mean_shift_modes(*args)

        def cluster(modes: Modes, idx: Any, **kwargs: Any) -> Any:
            calls["cluster"] = kwargs
            return cluster_modes(modes, idx, **kwargs)

        def tri(*args: Any) -> Any:
            calls["tri"] = dict(zip(_TRI_ARGS, args, strict=True))
            raise _RecordedError

        # setattr, not assignment: the kernels are numba dispatchers and mypy types them so.
        patches: dict[tuple[Any, str], Callable[..., Any]] = {
            (mean_shift_module, "mean_shift_modes"): ms,
            (pipeline, "cluster_modes"): cluster,
            (trilateral_module, "trilateral_shift"): tri,
        }
        saved = {target: getattr(*target) for target in patches}
        for (module, name), stand_in in patches.items():
            setattr(module, name, stand_in)
        # Order 1: the default picks order 2 on some clouds, which calls the quadric kernel.
        order_one = DenoiseParams(small_scale=SmallScaleParams(trilateral_order=1))
        try:
            pipeline.denoise(np.load(input_path(size, seed)), order_one)
        except _RecordedError:
            pass
        finally:
            for (module, name), original in saved.items():
                setattr(module, name, original)
        flat = {f"{call}.{name}": np.asarray(value if value is not None else np.nan)
                for call, args in calls.items() for name, value in args.items()}  # fmt: skip
        CACHE.mkdir(parents=True, exist_ok=True)
        np.savez(path, **flat)  # type: ignore[arg-type]
    out: dict[str, dict[str, Any]] = {"ms": {}, "tri": {}, "cluster": {}}
    with np.load(path) as data:
        for key in data.files:
            call, name = key.split(".")
            value = data[key]
            out[call][name] = value if value.ndim else value.item()
    if isinstance(out["cluster"]["typical_curvature"], float) and math.isnan(
        out["cluster"]["typical_curvature"]
    ):
        out["cluster"]["typical_curvature"] = None
    return out


def _timed(fn: Callable[..., Any], args: Sequence[Any]) -> tuple[Any, float, float]:
    """fn(*args), its wall and process CPU seconds (all threads)."""
    wall, cpu = time.perf_counter(), time.process_time()
    out = fn(*args)
    return out, time.perf_counter() - wall, time.process_time() - cpu


def _race(
    ref: Callable[..., Any], new: Callable[..., Any], args: Sequence[Any], repeats: int
) -> tuple[Any, Any, dict[str, float]]:
    """Run ref and new alternately ``repeats`` times each; outputs and best times."""
    best = {"old_wall": math.inf, "old_cpu": math.inf, "new_wall": math.inf, "new_cpu": math.inf}
    out_ref = out_new = None
    for _ in range(repeats):
        for label, fn in (("old", ref), ("new", new)):
            out, wall, cpu = _timed(fn, args)
            best[f"{label}_wall"] = min(best[f"{label}_wall"], wall)
            best[f"{label}_cpu"] = min(best[f"{label}_cpu"], cpu)
            if label == "old":
                out_ref = out
            else:
                out_new = out
    return out_ref, out_new, best


def _warm_up(args: Sequence[Any], idx_at: int, *kernels: Callable[..., Any]) -> None:
    """Compile (or load from numba's cache) each kernel by a call on the first 2,000 rows."""
    few = list(args)
    few[idx_at] = args[idx_at][:2000]
    for kernel in kernels:
        kernel(*few)


def compare(size: int, seed: int, repeats: int, kernels: Sequence[str]) -> list[dict[str, Any]]:
    """Rows of the table for one size: each kernel, each range kernel profile."""
    calls = record(size, seed)
    ms, tri, cluster = calls["ms"], calls["tri"], calls["cluster"]
    h_s, h_k = float(ms["h_s"]), float(ms["h_k"])
    rows: list[dict[str, Any]] = []
    for profile in kernels:
        gaussian = profile == "gaussian"
        args = [ms[name] for name in _MS_ARGS]
        args[_MS_ARGS.index("gaussian")] = gaussian
        _warm_up(args, _MS_ARGS.index("idx"), ref_mean_shift_modes, _kernels.mean_shift_modes)
        old, new, times = _race(ref_mean_shift_modes, _kernels.mean_shift_modes, args, repeats)
        pos = np.abs(new[0] - old[0]).max(axis=1) / h_s
        labels_old = cluster_modes(Modes(*old), ms["idx"], **cluster)
        labels_new = cluster_modes(Modes(*new), ms["idx"], **cluster)
        rows.append({
            "kernel": "mean_shift_modes", "profile": profile, "n": len(ms["idx"]),
            "k": ms["idx"].shape[1], **times,
            "diff": float(pos.max()), "beyond": int((pos > 1e-12).sum()),
            "normals": float(np.abs(new[1] - old[1]).max()),
            "curvature": float(np.abs(new[2] - old[2]).max() / h_k),
            "labels": int((labels_old != labels_new).sum()),
        })  # fmt: skip
        targs = [tri[name] for name in _TRI_ARGS]
        targs[_TRI_ARGS.index("gaussian")] = gaussian
        _warm_up(targs, _TRI_ARGS.index("idx"), ref_trilateral_shift, _kernels.trilateral_shift)
        old_t, new_t, times = _race(ref_trilateral_shift, _kernels.trilateral_shift, targs, repeats)
        moved = np.abs(new_t - old_t) / h_s
        rows.append({
            "kernel": "trilateral_shift", "profile": profile, "n": len(tri["idx"]),
            "k": tri["idx"].shape[1], **times,
            "diff": float(moved.max()), "beyond": int((moved > 1e-12).sum()),
        })  # fmt: skip
    return rows


def main(argv: Sequence[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--sizes", nargs="+", type=int, default=[200_000, 1_000_000])
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--kernels", nargs="+", default=["gaussian", "epanechnikov"],
                        choices=["gaussian", "epanechnikov"])  # fmt: skip
    args = parser.parse_args(argv)
    rows = [row for size in args.sizes for row in compare(size, args.seed, args.repeats,
                                                          args.kernels)]  # fmt: skip
    for row in rows:
        row["speedup"] = row["old_cpu"] / row["new_cpu"]
    print(header())
    print(f"torus case, first stage-2 pass; best of {args.repeats}, old and new alternately\n")
    columns = [("kernel", "kernel", ""), ("profile", "g", ""), ("n", "points", ",d"),
               ("k", "k", "d"), ("old_wall", "old wall s", ".3f"),
               ("new_wall", "new wall s", ".3f"),
               ("old_cpu", "old CPU s", ".3f"), ("new_cpu", "new CPU s", ".3f"),
               ("speedup", "CPU ×", ".2f"), ("diff", "max |Δ| / h_s", ".1e"),
               ("beyond", "> 1e-12 h_s", "d"), ("normals", "max |Δn|", ".1e"),
               ("curvature", "max |Δκ| / h_κ", ".1e"), ("labels", "labels ≠", "d")]  # fmt: skip
    print(table(rows, columns))
    write_json("kernels", {"rows": rows})


if __name__ == "__main__":
    main()
