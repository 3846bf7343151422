"""Compiled inner loops (numba) of the denoiser.

Fuzzy c-means over every point's sphere, the joint-domain mean shift, the neighbourhood PCA,
the trilateral filter and the mode links all loop over small neighbourhoods, some of them for
dozens of iterations. In numpy each step materialises ``(n, k, …)`` temporaries (stage 1 took
~90 s per million points that way: 2.8 s for 30k points at 50 FCM iterations); these kernels
keep one neighbourhood in registers and run the points in parallel (``bench/speed.py``).

Each kernel transcribes the numpy-level description in :mod:`core.fuzzy`,
:mod:`core.mean_shift`, :mod:`core.features` and :mod:`core.trilateral`, which hold the
documentation. Kernels are compiled on first use and cached on disk (``cache=True``) where
numba finds a writable folder, else in a private one under the temp dir, else not at all
(:func:`_kernel_cache`).

The mean shift and the trilateral filter, the hottest two, vectorise their loop over the k
neighbours (four float64 lanes with AVX2): the loop has no branch (a neighbour that must not
count gets weight 0 by a select), the exp is :func:`_exp` (numba here has no SVML, so
``math.exp`` would stay a scalar libm call), and the sums over the neighbours may be
reassociated (:data:`_SIMD`), so they differ from sequential sums by rounding: the modes agree
with the scalar loops' to ~4·10⁻¹⁴ h_s (``bench/kernels.py``, ``tests/core/test_kernels.py``).
"""

from __future__ import annotations

import contextlib
import ctypes
import math
import os
import stat
import sys
import tempfile
import warnings
from pathlib import Path
from typing import Any

import numba
import numpy as np
from llvmlite import ir  # type: ignore[import-untyped]
from numba import njit, prange, types
from numba.extending import intrinsic


def _choose_threading_layer() -> None:
    """Make the compiled kernels safe for programs that fork after calling them.

    numba's default picks GNU OpenMP where it can, and a process that used GNU OpenMP and
    then forks (``multiprocessing.Pool``, ``ProcessPoolExecutor`` with Python 3.11's default
    ``fork`` start method) aborts the child or hangs. ``forksafe`` makes numba choose TBB (fork-
    and thread-safe) when it can load it, else its own ``workqueue`` (fork-safe; one parallel
    kernel at a time per process). On Linux the ``tbb`` wheel from PyPI puts ``libtbb.so.12``
    in ``<prefix>/lib``, where the loader does not look outside conda, so it is loaded here by
    path. ``NUMBA_THREADING_LAYER`` set by the user wins.
    """
    candidate = Path(sys.prefix) / "lib" / "libtbb.so.12"
    if sys.platform == "linux" and candidate.is_file():
        with contextlib.suppress(OSError):  # unloadable: numba falls back to workqueue
            ctypes.CDLL(str(candidate), mode=ctypes.RTLD_GLOBAL)
    if not os.environ.get("NUMBA_THREADING_LAYER"):
        numba.config.THREADING_LAYER = "forksafe"  # type: ignore[attr-defined]


_choose_threading_layer()


def _kernel_cache() -> bool:
    """Whether the kernels can be cached on disk; finds them a folder when numba has none.

    With ``cache=True`` numba looks for a writable cache folder as each kernel is defined (at
    import): ``NUMBA_CACHE_DIR`` if set, else the ``__pycache__`` next to this file, else the
    user-wide cache (``~/.cache/numba``), and raises ``RuntimeError`` ("no locator available")
    when none is writable: a user whose home is read-only running a root-owned install (the
    Docker image sets ``NUMBA_CACHE_DIR``; a plain ``pip install`` does not). Then, unless the
    user chose a ``NUMBA_CACHE_DIR``, the kernels are cached in :func:`_private_cache_dir`;
    failing that they are compiled anew in every process, with a ``RuntimeWarning``.
    """
    problem = _cache_problem()
    if problem is None:
        return True
    if not numba.config.CACHE_DIR:  # type: ignore[attr-defined]
        folder = _private_cache_dir()
        if folder is not None:
            # The config attribute, not the environment variable: numba re-reads its whole
            # config whenever a NUMBA_* variable has changed (reload_config(), run by every
            # compilation), which would also undo the THREADING_LAYER chosen above. The
            # kernels' cache folders are fixed as they are defined, so a later reload cannot
            # move them.
            numba.config.CACHE_DIR = str(folder)  # type: ignore[attr-defined]
            problem = _cache_problem()
            if problem is None:
                return True
            numba.config.CACHE_DIR = ""  # type: ignore[attr-defined]
    warnings.warn(
        f"{problem}; scanclean's kernels are compiled in every process (tens of seconds), "
        "not cached: set NUMBA_CACHE_DIR to a writable folder",
        RuntimeWarning,
        stacklevel=2,
    )
    return False


def _cache_problem() -> str | None:
    """Why numba cannot cache a function of this file, or ``None`` if it can.

    The search is numba's own (its locators, in its order, honouring ``NUMBA_CACHE_DIR`` and
    ``NUMBA_CACHE_LOCATOR_CLASSES``), run by defining a cached function that is never
    compiled: the kernels below are defined the same way, so they get the same answer.
    """
    try:
        njit(cache=True)(_cache_probe)
    except RuntimeError as exc:  # "cannot cache function ...: no locator available ..."
        return str(exc)
    return None


def _cache_probe() -> None:
    """Never compiled: :func:`_cache_problem` only defines it as a cached kernel."""


def _private_cache_dir() -> Path | None:
    """``<temp dir>/scanclean-numba-<uid>``, made if missing, or ``None`` if it cannot be made
    or is not a folder of this user's that no one else may write to.

    numba's cache holds pickles and machine code that every later process loads and runs, and
    anyone may create a folder of that name in a shared temp dir first: a folder that someone
    else owns or may write to (or a symlink) is not used. In a sticky temp dir no one else can
    then rename or replace it. POSIX only (the check needs owners; Windows' temp dir is the
    user's own anyway, and so is its user-wide cache).
    """
    if sys.platform == "win32":
        return None
    uid = os.getuid()
    try:
        folder = Path(tempfile.gettempdir()) / f"scanclean-numba-{uid}"
        folder.mkdir(mode=0o700, exist_ok=True)
        info = folder.lstat()
    except OSError:  # no usable temp dir, or no right to make the folder
        return None
    if not stat.S_ISDIR(info.st_mode) or info.st_uid != uid or info.st_mode & 0o022:
        return None
    return folder


#: ``cache=`` of every kernel below.
_CACHE = _kernel_cache()
#: Floor of dimensionless sums (fuzzy-membership weights) that must not be zero.
_TINY = 1e-300


@njit(parallel=True, cache=_CACHE)
def fcm_sets(nb, mask, init, m, gamma, max_iter, tol, floor):  # type: ignore[no-untyped-def]
    """Improved FCM on padded sets; returns (centres (b,C,3), memberships (b,K,C), iters (b,))."""
    b, k, _ = nb.shape
    c = init.shape[1]
    p = 2.0 / (m - 1.0)
    centres = init.copy()
    u_out = np.zeros((b, k, c))
    iters = np.zeros(b, np.int32)
    for s in prange(b):
        d = np.empty((k, c))
        u = np.zeros((k, c))
        cen = centres[s].copy()
        for it in range(max_iter):
            # Distances to the current centres.
            for i in range(k):
                if mask[s, i]:
                    for j in range(c):
                        dx = nb[s, i, 0] - cen[j, 0]
                        dy = nb[s, i, 1] - cen[j, 1]
                        dz = nb[s, i, 2] - cen[j, 2]
                        d[i, j] = math.sqrt(dx * dx + dy * dy + dz * dz) + floor
            if gamma > 0.0:
                if it == 0:
                    _memberships(d, mask[s], p, u)
                # Improved distances d·(d/ρ_j)^γ, ρ_j the fuzzy radius of cluster j.
                for j in range(c):
                    num = 0.0
                    den = 0.0
                    for i in range(k):
                        if mask[s, i]:
                            w = _pow(u[i, j], m)
                            num += w * d[i, j] * d[i, j]
                            den += w
                    # (The weight sums are dimensionless: floored by a tiny number, not by
                    # the distance floor, which is a length and from 1e7 units on exceeded
                    # them, pulling every centre towards the origin.)
                    rho = max(math.sqrt(num / max(den, _TINY)), floor)
                    for i in range(k):
                        if mask[s, i]:
                            d[i, j] = d[i, j] * _pow(d[i, j] / rho, gamma)
            _memberships(d, mask[s], p, u)
            # Centre update: membership-weighted means.
            moved = 0.0
            for j in range(c):
                sw = 0.0
                sx = 0.0
                sy = 0.0
                sz = 0.0
                for i in range(k):
                    if mask[s, i]:
                        w = _pow(u[i, j], m)
                        sw += w
                        sx += w * nb[s, i, 0]
                        sy += w * nb[s, i, 1]
                        sz += w * nb[s, i, 2]
                sw = max(sw, _TINY)
                nx, ny, nz = sx / sw, sy / sw, sz / sw
                mv = math.sqrt(
                    (nx - cen[j, 0]) ** 2 + (ny - cen[j, 1]) ** 2 + (nz - cen[j, 2]) ** 2
                )
                moved = max(moved, mv)
                cen[j, 0], cen[j, 1], cen[j, 2] = nx, ny, nz
            iters[s] = it + 1
            if moved <= tol:
                break
        centres[s] = cen
        u_out[s] = u
    return centres, u_out, iters


@njit(cache=_CACHE, inline="always")
def _pow(x, e):  # type: ignore[no-untyped-def]
    """x**e with the common exponents (m = 2 → p = 2, γ = 1) as plain products: pow() is
    the kernel's hot spot otherwise."""
    if e == 2.0:
        return x * x
    if e == 1.0:
        return x
    return x**e


@njit(cache=_CACHE)
def _memberships(d, mask, p, u):  # type: ignore[no-untyped-def]
    """u_ij = (d_min/d_ij)^p / Σ_l (d_min/d_il)^p on real slots (Eq. 1 minimiser)."""
    k, c = d.shape
    for i in range(k):
        if not mask[i]:
            for j in range(c):
                u[i, j] = 0.0
            continue
        dmin = d[i, 0]
        for j in range(1, c):
            dmin = min(dmin, d[i, j])
        total = 0.0
        for j in range(c):
            u[i, j] = _pow(dmin / d[i, j], p)
            total += u[i, j]
        for j in range(c):
            u[i, j] /= total


#: Fast-math flags of the kernels whose inner loop over the k neighbours is vectorised:
#: ``reassoc`` lets LLVM split each sum over the neighbours into SIMD lanes (the sums then
#: differ from the sequential ones by rounding), ``contract`` fuses multiply–adds. Not ``nnan``,
#: ``ninf`` or ``nsz`` (NaN and infinite inputs keep their IEEE meaning), nor ``arcp``, ``afn``.
_SIMD = {"reassoc", "contract"}


def _fma_typer(typingctx, a, b, c):  # type: ignore[no-untyped-def]
    """a·b + c rounded once (LLVM's ``llvm.fma.f64``: one FMA instruction on x86-64-v3).

    An intrinsic call, so fast-math reassociation in the calling kernel cannot reorder the
    steps of :func:`_exp` that depend on their order (Cody–Waite's exact reduction)."""
    if not all(isinstance(t, types.Float) for t in (a, b, c)):
        return None
    sig = types.float64(types.float64, types.float64, types.float64)

    def codegen(context, builder, signature, args):  # type: ignore[no-untyped-def]
        f64 = ir.DoubleType()
        fn = builder.module.declare_intrinsic("llvm.fma", [f64], ir.FunctionType(f64, [f64] * 3))
        return builder.call(fn, args)

    return sig, codegen


#: Called from compiled code only (numba types the call; mypy sees the typer's signature).
_fma: Any = intrinsic(_fma_typer)


def _pow2_typer(typingctx, m):  # type: ignore[no-untyped-def]
    """2^m for an integer-valued float64 m in [−1022, 1023], built in the exponent bits.

    m + (1023 + 1.5·2^52) is exact and holds the biased exponent m + 1023 in its low mantissa
    bits; shifted left by 52 they are the exponent field of 2^m (mantissa 0, sign 0). Float add
    and integer shift only, so the caller's loop still vectorises (AVX2 has no packed
    float64→int64 conversion)."""
    if not isinstance(m, types.Float):
        return None
    sig = types.float64(types.float64)

    def codegen(context, builder, signature, args):  # type: ignore[no-untyped-def]
        f64, i64 = ir.DoubleType(), ir.IntType(64)
        biased = builder.fadd(args[0], ir.Constant(f64, 1023.0 + 6755399441055744.0))
        bits = builder.shl(builder.bitcast(biased, i64), ir.Constant(i64, 52))
        return builder.bitcast(bits, f64)

    return sig, codegen


#: Called from compiled code only (numba types the call; mypy sees the typer's signature).
_pow2: Any = intrinsic(_pow2_typer)


_LOG2E = 1.4426950408889634  # 1 / ln 2
_LN2_HI = 6.93147180369123816490e-01  # ln 2 split as in fdlibm's e_exp.c: n·LN2_HI is exact
_LN2_LO = 1.90821492927058770002e-10
_EXP_LO = -708.3964185322641  # ln(2^−1022): below, exp(x) is subnormal
_EXP_HI = 709.782712893384  # ln(DBL_MAX): above, exp(x) overflows


@njit(cache=_CACHE, inline="always")
def _exp(x):  # type: ignore[no-untyped-def]
    """exp(x) for float64 x, in arithmetic that LLVM vectorises (``math.exp`` is a libm call).

    Cody–Waite range reduction (W. J. Cody and W. Waite, *Software Manual for the Elementary
    Functions*, 1980; as in fdlibm's ``e_exp.c``): n = round(x / ln 2), r = x − n·ln 2 by two
    FMAs with ln 2 split into a high part whose products with n are exact and a low part, so
    |r| ≤ ln 2 / 2 (a hair more where x / ln 2 rounds near a tie). exp(r) is its Taylor
    polynomial of degree 13 by Horner's rule with FMAs: the truncation error is below
    (ln 2 / 2)^14 / 14! ≈ 4·10⁻¹⁸ relative, far under the rounding of the evaluation. Then
    exp(x) = exp(r)·2^n. FMAs are intrinsic calls, so the caller's fast-math flags cannot
    reassociate the reduction.

    Accuracy: within 1 ulp of ``math.exp`` for x in [−708.39, 709.43]
    (``tests/core/test_kernels.py`` measures it). Results that would be subnormal
    (x < ln 2^−1022 ≈ −708.396, exp(x) < 2.2·10⁻³⁰⁸) are 0: weights that small add nothing to
    a sum of normal ones, and producing subnormals costs a microcode assist per lane (an exp
    of x in [−745, −709] took 2.2× as long). +inf above ln(DBL_MAX) ≈ 709.78; between 709.43 and
    that, where n is clamped at 1023, the error grows to 4·10⁻¹⁴ relative (the kernels only
    pass x ≤ 0). NaN gives NaN, −inf gives 0.
    """
    # Out-of-range lanes compute exp(0) and are replaced at the end, so that no lane makes a
    # subnormal number on the way; NaN fails every comparison and stays NaN.
    flush = x < _EXP_LO
    t = 0.0 if flush else x
    n = np.floor(_fma(t, _LOG2E, 0.5))
    n = 1023.0 if n > 1023.0 else n  # 2^n stays finite
    r = _fma(n, -_LN2_HI, t)
    r = _fma(n, -_LN2_LO, r)
    p = _fma(1.0 / 6227020800.0, r, 1.0 / 479001600.0)  # 1/13!, 1/12!
    p = _fma(p, r, 1.0 / 39916800.0)
    p = _fma(p, r, 1.0 / 3628800.0)
    p = _fma(p, r, 1.0 / 362880.0)
    p = _fma(p, r, 1.0 / 40320.0)
    p = _fma(p, r, 1.0 / 5040.0)
    p = _fma(p, r, 1.0 / 720.0)
    p = _fma(p, r, 1.0 / 120.0)
    p = _fma(p, r, 1.0 / 24.0)
    p = _fma(p, r, 1.0 / 6.0)
    p = _fma(p, r, 0.5)
    p = _fma(p, r, 1.0)
    p = _fma(p, r, 1.0)
    y = 0.0 if flush else p * _pow2(n)
    return math.inf if x > _EXP_HI else y


@njit(cache=_CACHE, inline="always")
def _shift_weights(  # type: ignore[no-untyped-def]
    nb, w, yx, yy, yz, nx, ny, nz, yk, h_s2, inv_n2, inv_k2, gaussian
):
    """Mean-shift weights of the k neighbours in ``nb`` (7, k) around the mode y (Eq. 6).

    w[0] (k,) gets the weights, w[1] the weights signed by the side of each neighbour's normal
    (normals have no sign: each is flipped onto the mode's side before it is averaged).
    Branch-free, so that LLVM vectorises it: a neighbour outside the h_s sphere gets weight 0
    (a select, not a skip) and adds nothing to the sums, as a skipped one would.
    """
    for s in range(nb.shape[1]):
        dx = nb[0, s] - yx
        dy = nb[1, s] - yy
        dz = nb[2, s] - yz
        inside = dx * dx + dy * dy + dz * dz <= h_s2
        dot = nb[3, s] * nx + nb[4, s] * ny + nb[5, s] * nz
        dk = nb[6, s] - yk
        r2 = max(2.0 - 2.0 * abs(dot), 0.0) * inv_n2 + dk * dk * inv_k2
        g = _exp(-0.5 * r2) if gaussian else max(1.0 - r2, 0.0)
        ws = g if inside else 0.0
        w[0, s] = ws
        w[1, s] = ws if dot >= 0.0 else -ws


@njit(parallel=True, cache=_CACHE, fastmath=_SIMD)
def mean_shift_modes(  # type: ignore[no-untyped-def]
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
        # reads L1-resident memory instead of seven scattered loads per neighbour. One row per
        # field (structure of arrays), so the loop below loads SIMD lanes of k contiguous
        # values.
        nb = np.empty((7, k))
        w = np.empty((2, k))
        for s in range(k):
            j = idx[i, s]
            nb[0, s], nb[1, s], nb[2, s] = points[j, 0], points[j, 1], points[j, 2]
            nb[3, s], nb[4, s], nb[5, s] = normals[j, 0], normals[j, 1], normals[j, 2]
            nb[6, s] = curvature[j]
        yx, yy, yz = points[i, 0], points[i, 1], points[i, 2]
        nx, ny, nz = normals[i, 0], normals[i, 1], normals[i, 2]
        yk = curvature[i]
        for _ in range(max_iter):
            # Weights first, then the weighted sums: two simple loops vectorise with fewer
            # live registers than one. The literal profile lets LLVM drop the other branch.
            if gaussian:
                _shift_weights(nb, w, yx, yy, yz, nx, ny, nz, yk, h_s2, inv_n2, inv_k2, True)
            else:
                _shift_weights(nb, w, yx, yy, yz, nx, ny, nz, yk, h_s2, inv_n2, inv_k2, False)
            sw = 0.0
            sx = sy = sz = 0.0
            tx = ty = tz = 0.0
            sk = 0.0
            for s in range(k):
                sw += w[0, s]
                sx += w[0, s] * nb[0, s]
                sy += w[0, s] * nb[1, s]
                sz += w[0, s] * nb[2, s]
                tx += w[1, s] * nb[3, s]
                ty += w[1, s] * nb[4, s]
                tz += w[1, s] * nb[5, s]
                sk += w[0, s] * nb[6, s]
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


@njit(cache=_CACHE, inline="always")
def _trilateral_weight(  # type: ignore[no-untyped-def]
    points, normals, curvature, segments, i, j, s1, s2, s3, inv_n2, inv_k2, gaussian
):
    """The weight G_ij g_ij of Eq. (8) of neighbour j for point i, with its offset h_ij and
    the displacement (dx, dy, dz) = q_j − v_i; branch-free (the same-segment factor is a
    select), so the loops that call it vectorise."""
    nx, ny, nz = normals[i, 0], normals[i, 1], normals[i, 2]
    dx = points[j, 0] - points[i, 0]
    dy = points[j, 1] - points[i, 1]
    dz = points[j, 2] - points[i, 2]
    h = dx * nx + dy * ny + dz * nz
    dk = curvature[j] - curvature[i]
    big_g = _exp(s1 * (dx * dx + dy * dy + dz * dz) + s2 * h * h + s3 * dk * dk)
    big_g *= 2.0 if segments[j] == segments[i] else 1.0  # same segment: twice the weight
    dot = normals[j, 0] * nx + normals[j, 1] * ny + normals[j, 2] * nz
    r2 = max(2.0 - 2.0 * abs(dot), 0.0) * inv_n2 + dk * dk * inv_k2
    g = _exp(-0.5 * r2) if gaussian else max(1.0 - r2, 0.0)
    return big_g * g, h, dx, dy, dz


@njit(parallel=True, cache=_CACHE, fastmath=_SIMD)
def trilateral_shift(  # type: ignore[no-untyped-def]
    points, normals, curvature, segments, idx, s1, s2, s3, h_n, h_k, gaussian
):
    """Signed move w_i along normals[i] of Eq. (8) for every point ((n,) float64).

    s1, s2, s3 are −1/(2σ²) of the spatial, offset and curvature Gaussians; the range kernel
    g between modes uses h_n, h_k as in the mean shift. The loop over the neighbours has no
    branch (the same-segment factor is a select), so that it vectorises.
    """
    n, k = idx.shape
    shift = np.zeros(n)
    inv_n2 = 1.0 / (h_n * h_n)
    inv_k2 = 1.0 / (h_k * h_k)
    for i in prange(n):
        num = 0.0
        den = 0.0
        for t in range(k):
            w, h, _, _, _ = _trilateral_weight(
                points, normals, curvature, segments, i, idx[i, t], s1, s2, s3, inv_n2, inv_k2,
                gaussian,
            )  # fmt: skip
            num += w * h
            den += w
        if den > 0.0:
            shift[i] = num / den
    return shift


@njit(parallel=True, cache=_CACHE)
def agreeing_edges(positions, normals, curvature, idx, h_s, h_n, h_k):  # type: ignore[no-untyped-def]
    """(n,k) bool: does mode i agree with mode idx[i,t] within h_s, h_n (δ units) and h_k?"""
    n, k = idx.shape
    close = np.zeros((n, k), np.bool_)
    h_s2 = h_s * h_s
    h_n2 = h_n * h_n
    for i in prange(n):
        for t in range(k):
            j = idx[i, t]
            dx = positions[j, 0] - positions[i, 0]
            dy = positions[j, 1] - positions[i, 1]
            dz = positions[j, 2] - positions[i, 2]
            if dx * dx + dy * dy + dz * dz > h_s2:
                continue
            dot = normals[j, 0] * normals[i, 0] + normals[j, 1] * normals[i, 1]
            dot += normals[j, 2] * normals[i, 2]
            if max(2.0 - 2.0 * abs(dot), 0.0) > h_n2:
                continue
            if abs(curvature[j] - curvature[i]) > h_k:
                continue
            close[i, t] = True
    return close


@njit(cache=_CACHE, inline="always")
def _rotate(a, v, p, q):  # type: ignore[no-untyped-def]
    """One Jacobi rotation zeroing a[p, q] of the symmetric 3×3 ``a``; accumulates into v."""
    apq = a[p, q]
    if apq == 0.0:
        return
    theta = (a[q, q] - a[p, p]) / (2.0 * apq)
    t = 1.0 / (abs(theta) + math.sqrt(theta * theta + 1.0))
    if theta < 0.0:
        t = -t
    c = 1.0 / math.sqrt(t * t + 1.0)
    s = t * c
    for k in range(3):
        akp, akq = a[k, p], a[k, q]
        a[k, p] = c * akp - s * akq
        a[k, q] = s * akp + c * akq
    for k in range(3):
        apk, aqk = a[p, k], a[q, k]
        a[p, k] = c * apk - s * aqk
        a[q, k] = s * apk + c * aqk
    for k in range(3):
        vkp, vkq = v[k, p], v[k, q]
        v[k, p] = c * vkp - s * vkq
        v[k, q] = s * vkp + c * vkq


@njit(cache=_CACHE, inline="always")
def _jacobi(a, v):  # type: ignore[no-untyped-def]
    """Diagonalise the symmetric 3×3 ``a`` in place by cyclic Jacobi sweeps, v ← v·J."""
    scale = a[0, 0] + a[1, 1] + a[2, 2]
    for _ in range(12):
        off = a[0, 1] ** 2 + a[0, 2] ** 2 + a[1, 2] ** 2
        if off <= 1e-32 * scale * scale:
            break
        _rotate(a, v, 0, 1)
        _rotate(a, v, 0, 2)
        _rotate(a, v, 1, 2)


@njit(cache=_CACHE, inline="always")
def _ascending(a):  # type: ignore[no-untyped-def]
    """Indices of the diagonal of ``a`` in ascending order (a three-element sorting network)."""
    order = np.array([0, 1, 2])
    if a[order[0], order[0]] > a[order[1], order[1]]:
        order[0], order[1] = order[1], order[0]
    if a[order[1], order[1]] > a[order[2], order[2]]:
        order[1], order[2] = order[2], order[1]
    if a[order[0], order[0]] > a[order[1], order[1]]:
        order[0], order[1] = order[1], order[0]
    return order


@njit(parallel=True, cache=_CACHE)
def pca_frames(points, idx, weights):  # type: ignore[no-untyped-def]
    """Weighted PCA of every neighbourhood: mean (b,3), eigenvalues (b,3) ascending and
    eigenvectors (b,3,3) as columns, by cyclic Jacobi on the 3×3 covariance (Eq. 2–3).

    Jacobi is exact to rounding for symmetric 3×3 matrices within a few sweeps and needs no
    LAPACK call per matrix. Slots of weight 0 are skipped before their index is read; a row
    with no weight gets mean 0, eigenvalues 0 and the identity. ``weights`` of shape (0, 0)
    means all ones (no (b, k) array of ones to allocate).
    """
    b, k = idx.shape
    weighted = weights.shape[0] > 0
    mean = np.zeros((b, 3))
    evals = np.zeros((b, 3))
    evecs = np.zeros((b, 3, 3))
    for s in prange(b):
        a = np.zeros((3, 3))
        v = np.eye(3)
        sw = 0.0
        mx = my = mz = 0.0
        for t in range(k):
            w = weights[s, t] if weighted else 1.0
            if w == 0.0:
                continue
            j = idx[s, t]
            sw += w
            mx += w * points[j, 0]
            my += w * points[j, 1]
            mz += w * points[j, 2]
        if sw > 0.0:
            mx /= sw
            my /= sw
            mz /= sw
            for t in range(k):
                w = (weights[s, t] if weighted else 1.0) / sw
                if w == 0.0:
                    continue
                j = idx[s, t]
                d0 = points[j, 0] - mx
                d1 = points[j, 1] - my
                d2 = points[j, 2] - mz
                a[0, 0] += w * d0 * d0
                a[0, 1] += w * d0 * d1
                a[0, 2] += w * d0 * d2
                a[1, 1] += w * d1 * d1
                a[1, 2] += w * d1 * d2
                a[2, 2] += w * d2 * d2
            a[1, 0], a[2, 0], a[2, 1] = a[0, 1], a[0, 2], a[1, 2]
            _jacobi(a, v)
        order = _ascending(a)
        for c in range(3):
            evals[s, c] = a[order[c], order[c]]
            for r in range(3):
                evecs[s, r, c] = v[r, order[c]]
        mean[s, 0], mean[s, 1], mean[s, 2] = mx, my, mz
    return mean, evals, evecs


@njit(parallel=True, cache=_CACHE)
def fcm_start(nb, mask, axes, clusters):  # type: ignore[no-untyped-def]
    """Initial centres (b,C,3): extremes along ``axes`` (C ≥ 2), then farthest points;
    C = 1 starts at the mean (see :func:`core.fuzzy.initial_centres`)."""
    b, k, _ = nb.shape
    out = np.zeros((b, clusters, 3))
    for s in prange(b):
        cnt = 0.0
        mx = my = mz = 0.0
        for i in range(k):
            if mask[s, i]:
                cnt += 1.0
                mx += nb[s, i, 0]
                my += nb[s, i, 1]
                mz += nb[s, i, 2]
        if cnt == 0.0:
            continue
        mx, my, mz = mx / cnt, my / cnt, mz / cnt
        if clusters == 1:
            out[s, 0, 0], out[s, 0, 1], out[s, 0, 2] = mx, my, mz
            continue
        lo, hi = -1, -1
        tlo, thi = np.inf, -np.inf
        for i in range(k):
            if mask[s, i]:
                t = (nb[s, i, 0] - mx) * axes[s, 0] + (nb[s, i, 1] - my) * axes[s, 1]
                t += (nb[s, i, 2] - mz) * axes[s, 2]
                if t < tlo:
                    tlo, lo = t, i
                if t > thi:
                    thi, hi = t, i
        out[s, 0] = nb[s, lo]
        out[s, 1] = nb[s, hi]
        for c in range(2, clusters):
            far, dfar = lo, -1.0
            for i in range(k):
                if not mask[s, i]:
                    continue
                near = np.inf
                for q in range(c):
                    d = (nb[s, i, 0] - out[s, q, 0]) ** 2 + (nb[s, i, 1] - out[s, q, 1]) ** 2
                    d += (nb[s, i, 2] - out[s, q, 2]) ** 2
                    near = min(near, d)
                if near > dfar:
                    dfar, far = near, i
            out[s, c] = nb[s, far]
    return out


@njit(parallel=True, cache=_CACHE)
def offset_std(points, normals, idx):  # type: ignore[no-untyped-def]
    """(n,) standard deviation over each row of idx of h_ij = normals[i]·(points[j] − points[i])."""
    n, k = idx.shape
    out = np.zeros(n)
    for i in prange(n):
        s1 = 0.0
        s2 = 0.0
        for t in range(k):
            j = idx[i, t]
            h = (points[j, 0] - points[i, 0]) * normals[i, 0]
            h += (points[j, 1] - points[i, 1]) * normals[i, 1]
            h += (points[j, 2] - points[i, 2]) * normals[i, 2]
            s1 += h
            s2 += h * h
        mean = s1 / k
        out[i] = math.sqrt(max(s2 / k - mean * mean, 0.0))
    return out


@njit(cache=_CACHE)
def _find(parent, i):  # type: ignore[no-untyped-def]
    """Root of i, halving the path on the way."""
    while parent[i] != i:
        parent[i] = parent[parent[i]]
        i = parent[i]
    return i


@njit(cache=_CACHE)
def link_components(close, idx):  # type: ignore[no-untyped-def]
    """Connected components (union–find) of the graph with an edge i–idx[i,t] where
    close[i,t]; returns (n,) int64 labels numbered by each component's smallest point."""
    n, k = idx.shape
    parent = np.arange(n)
    for i in range(n):
        for t in range(k):
            if close[i, t]:
                a = _find(parent, i)
                b = _find(parent, idx[i, t])
                if a != b:
                    # The smaller index becomes the root: labels then follow first points.
                    if a < b:
                        parent[b] = a
                    else:
                        parent[a] = b
    labels = np.empty(n, np.int64)
    for i in range(n):
        labels[i] = _find(parent, i)
    return labels


#: A face's PCA plane may lean at most this far from its members' normals (cosine of 25°):
#: beyond it, stray points among the members have tilted it (see :func:`_plane_offset`).
_PLANE_TILT_COS = 0.906


@njit(cache=_CACHE, inline="always")
def _member_scatter(surface, idx_row, member, count, a, v):  # type: ignore[no-untyped-def]
    """Mean (mx, my, mz) of surface[idx_row[t]] over the slots with member[t]; ``a`` (3, 3)
    becomes the eigenvalues of their scatter Σ d dᵀ about it (on the diagonal, see
    :func:`_ascending`) and ``v`` (3, 3) its eigenvectors (columns)."""
    mx = my = mz = 0.0
    for t in range(len(idx_row)):
        if member[t]:
            j = idx_row[t]
            mx += surface[j, 0]
            my += surface[j, 1]
            mz += surface[j, 2]
    mx, my, mz = mx / count, my / count, mz / count
    a[:, :] = 0.0
    for t in range(len(idx_row)):
        if member[t]:
            j = idx_row[t]
            d0, d1, d2 = surface[j, 0] - mx, surface[j, 1] - my, surface[j, 2] - mz
            a[0, 0] += d0 * d0
            a[0, 1] += d0 * d1
            a[0, 2] += d0 * d2
            a[1, 1] += d1 * d1
            a[1, 2] += d1 * d2
            a[2, 2] += d2 * d2
    a[1, 0], a[2, 0], a[2, 1] = a[0, 1], a[0, 2], a[1, 2]
    v[:, :] = np.eye(3)
    _jacobi(a, v)
    return mx, my, mz


@njit(cache=_CACHE, inline="always")
def _normal_scatter(normals, idx_row, member, a, v):  # type: ignore[no-untyped-def]
    """``a`` and ``v`` become the eigenvalues and eigenvectors of Σ n nᵀ over the normals of
    the slots with member[t] (as :func:`_member_scatter`)."""
    a[:, :] = 0.0
    for t in range(len(idx_row)):
        if member[t]:
            j = idx_row[t]
            for p in range(3):
                for q in range(p, 3):
                    a[p, q] += normals[j, p] * normals[j, q]
    a[1, 0], a[2, 0], a[2, 1] = a[0, 1], a[0, 2], a[1, 2]
    v[:, :] = np.eye(3)
    _jacobi(a, v)


#: Fewest members of a face whose quadric may stand in for its plane (six coefficients from
#: fewer follow the noise).
_CURVED_LEAST = 12
#: A face counts as curved where a quadric leaves at most this share of the squared offsets
#: about its PCA plane (the noise alone leaves (m − 6) / (m − 3) of them, 0.8 at m = 18).
_CURVED_RSS = 0.25
#: Largest top eigenvalue of a curved face's Σ n nᵀ, as a share of its members: their normals
#: turn by more than about 4° (rms) across it.
_CURVED_TURN = 0.995


@njit(cache=_CACHE)
def _plane_offset(query, surface, idx_row, member, count, normals, bend):  # type: ignore[no-untyped-def]
    """Offsets of ``query`` from the plane and the quadric of surface[idx_row[t]] over the
    slots with member[t]: (plane, curved), curved −1 where the face is not curved.

    The plane is the PCA plane, |n·(query − mean)|. Given ``normals`` (rows as ``surface``;
    shape (0, 3) for none) it must agree with the members' normals where those agree on a
    direction (the top eigenvalue of Σ n nᵀ above half the count): where it leans more than
    25° from that dominant direction e (its eigenvector, sign-free), a few members off the
    surface (stray points stage 2 left where they were) have tilted it, and the plane is
    taken through the median of the members' offsets along e instead, which those few
    neither tilt nor shift. Where the two agree the PCA plane stays: the median plane
    everywhere deleted more of clean surfaces (six raw bunny scans 0.75-1.35 % against
    0.53-0.97 % with PCA planes alone, 0.53-1.00 % with this check).

    The face is curved where it has ``_CURVED_LEAST`` members or more, their normals agree
    on a direction but turn across the face (the top eigenvalue below ``_CURVED_TURN`` of the
    count: on a flat face they agree to within a few degrees), they lie farther than ``bend``
    (rms, cloud units) from their PCA plane, and a quadric height field over that plane
    leaves at most ``_CURVED_RSS`` of their squared offsets from it
    (:func:`_quadric_offset`): a thin pole whose neighbourhood wraps a third of the way round
    it, which the plane cuts into.
    """
    a = np.empty((3, 3))
    v = np.empty((3, 3))
    mx, my, mz = _member_scatter(surface, idx_row, member, count, a, v)
    order = _ascending(a)
    c = order[0]
    n0, n1, n2 = v[0, c], v[1, c], v[2, c]
    plane_ss, spread = a[c, c], a[order[1], order[1]] + a[order[2], order[2]]
    off = (query[0] - mx) * n0 + (query[1] - my) * n1 + (query[2] - mz) * n2
    if normals.shape[0] == 0:
        return abs(off), -1.0
    _normal_scatter(normals, idx_row, member, a, v)
    c = _ascending(a)[2]
    e0, e1, e2 = v[0, c], v[1, c], v[2, c]
    # Normals that agree on no direction (top eigenvalue at most half the count: random or
    # zero; or not finite) cannot correct a plane; nor is one that agrees with them tilted.
    if not a[c, c] > 0.5 * count:
        return abs(off), -1.0
    curved = -1.0
    turning = count >= _CURVED_LEAST and a[c, c] < _CURVED_TURN * count
    if turning and plane_ss > bend * bend * count and spread > 0.0:
        normal = (n0, n1, n2)
        curved = _quadric_offset(
            query, surface, idx_row, member, count, (mx, my, mz), normal, spread, plane_ss
        )
    if abs(n0 * e0 + n1 * e1 + n2 * e2) >= _PLANE_TILT_COS:
        return abs(off), curved
    buf = np.empty(count)
    pos = np.empty(count, np.int64)
    m = 0
    for t in range(len(idx_row)):
        if member[t]:
            j = idx_row[t]
            buf[m] = surface[j, 0] * e0 + surface[j, 1] * e1 + surface[j, 2] * e2
            m += 1
    return abs(query[0] * e0 + query[1] * e1 + query[2] * e2 - _median(buf, pos, m)), curved


@njit(cache=_CACHE)
def _quadric_offset(  # type: ignore[no-untyped-def]
    query, surface, idx_row, member, count, mean, normal, spread, plane_ss
):
    """Offset of ``query`` from the least-squares quadric height field over the members'
    PCA plane (``normal`` through ``mean``, 3-tuples; ``spread`` and ``plane_ss`` their
    scatter along and across it), or −1 where the quadric leaves more than ``_CURVED_RSS``
    of ``plane_ss`` or the fit is degenerate. The query is a zero-weight row of the design,
    so it shares the members' principal frame (:func:`_principal_design`)."""
    mx, my, mz = mean
    n0, n1, n2 = normal
    frame = _tangent_frame(n0, n1, n2)
    inv_unit = 1.0 / math.sqrt(spread / count)
    design = np.empty((count + 1, 6))
    offset = np.empty(count + 1)
    weight = np.ones(count + 1)
    m = 0
    for t in range(len(idx_row)):
        if member[t]:
            j = idx_row[t]
            d0, d1, d2 = surface[j, 0] - mx, surface[j, 1] - my, surface[j, 2] - mz
            _design_row(design[m], d0, d1, d2, frame, inv_unit)
            offset[m] = d0 * n0 + d1 * n1 + d2 * n2
            m += 1
    d0, d1, d2 = query[0] - mx, query[1] - my, query[2] - mz
    _design_row(design[count], d0, d1, d2, frame, inv_unit)
    offset[count] = d0 * n0 + d1 * n1 + d2 * n2
    weight[count] = 0.0
    _principal_design(design, weight, count + 1)
    gram = np.zeros((6, 6))
    rhs = np.zeros(6)
    for t in range(count):
        for r in range(6):
            rhs[r] += design[t, r] * offset[t]
            for q in range(r, 6):
                gram[r, q] += design[t, r] * design[t, q]
    chol = np.zeros((6, 6))
    if not _cholesky6(gram, chol):
        return -1.0
    coef = np.empty(6)
    _cholesky_solve6(chol, rhs, coef)
    rss = 0.0
    for t in range(count + 1):
        fit = 0.0
        for r in range(6):
            fit += design[t, r] * coef[r]
        if t == count:
            return abs(offset[t] - fit) if rss <= _CURVED_RSS * plane_ss else -1.0
        rss += (offset[t] - fit) ** 2
    return -1.0


@njit(parallel=True, cache=_CACHE)
def face_residuals(  # type: ignore[no-untyped-def]
    original, surface, idx, usable, normals, tolerance, least, lonely, nearest, bend
):
    """Residual test offsets (see :func:`core.large_scale.surface_outliers`), (m,) float64.

    Neighbours (columns 1..) that are usable split by normal agreement with the row (δ ≤
    tolerance[i], an (m,) array) into two faces; each face with at least ``least`` members gives
    a plane (:func:`_plane_offset`) and the smaller offset counts. A row whose own face is too
    small gets ``lonely`` unless the other face fits with a smaller offset (so a NaN ``lonely``,
    a row without a residual, stays NaN). With ``normals`` of shape (0, 3) every usable
    neighbour is one face (least ≥ 3).

    With normals and ``nearest`` > 0 each face also gives the median distance of the row
    from the tangent planes of its ``nearest`` nearest members (:func:`_tangent_offset`), and
    the offset is the larger of the best plane's and the best tangent median: a point must lie
    near the surface by both measures.

    With normals, a face whose members lie farther than ``bend`` (rms, cloud units) from
    their plane and curve beyond their scatter (:func:`_plane_offset`) gives the row's
    offset from its quadric where that is smaller, for the plane and the tangent median
    both; so do the two faces together, where they make one such curved face, and the row's
    ``_CURVED_LEAST`` nearest usable neighbours, whatever their faces; ``bend`` = inf never
    does.
    """
    m, k = idx.shape
    out = np.empty(m)
    split = normals.shape[0] > 0
    tangents = split and nearest > 0
    for i in prange(m):
        tol2 = tolerance[i] * tolerance[i] if split else 0.0
        same = np.zeros(k, np.bool_)
        other = np.zeros(k, np.bool_)
        n_same = 0
        n_other = 0
        for t in range(1, k):
            j = idx[i, t]
            if not usable[j]:
                continue
            agree = True
            if split:
                dot = normals[i, 0] * normals[j, 0] + normals[i, 1] * normals[j, 1]
                dot += normals[i, 2] * normals[j, 2]
                agree = max(2.0 - 2.0 * abs(dot), 0.0) <= tol2
            if agree:
                same[t] = True
                n_same += 1
            else:
                other[t] = True
                n_other += 1
        # The row's own face replaces ``lonely``, the other may only lower it; min() keeps its
        # first argument when it is NaN, so a NaN ``lonely`` stays where the own face is small.
        plane = tangent = lonely
        for face in range(2):
            member, count = (same, n_same) if face == 0 else (other, n_other)
            if count < least:
                continue
            # A face that curves beyond the noise and its scatter may also be judged by its
            # quadric, where that puts the row nearer: its plane (and its members' tangent
            # planes) cut into a thin pole whose neighbourhood wraps a third of the way
            # round it, and the residual test deleted 70 % of such a pole. Only nearer: two
            # sheets of a thin wall a quadric bends across put their points farther off.
            off, curved = _plane_offset(original[i], surface, idx[i], member, count, normals, bend)
            if curved >= 0.0:
                off = min(off, curved)
            plane = off if face == 0 else min(plane, off)
            if tangents:
                off = _tangent_offset(original[i], surface, normals, idx[i], member, nearest)
                if curved >= 0.0:
                    off = min(off, curved)
                tangent = off if face == 0 else min(tangent, off)
        # The two faces together, by their quadric alone: on a pole 12 points round, the
        # mode normals split a neighbourhood that wraps a third of the way round into a
        # column and two strips, neither of which a plane or a quadric fits, and the test
        # deleted 3.4 % of the poles' middles (bench.quality poles-g5), points 0.84 σ off
        # the true surface at the median. Only nearer, as above; where a crease splits the
        # neighbourhood evenly its normals agree on no direction and no quadric is fitted.
        if split and math.isfinite(bend) and n_same > 0 and n_other > 0:
            both = same | other
            count = n_same + n_other
            _, curved = _plane_offset(original[i], surface, idx[i], both, count, normals, bend)
            if curved >= 0.0:
                plane = min(plane, curved)
                tangent = min(tangent, curved)
        # The nearest usable neighbours alone, whatever their faces, by their quadric: where a
        # thin pole meets the ground, or ends, the normals split a neighbourhood into a column
        # too small to count and the rest, which holds the ground or the other side, and the
        # test deleted a sixth of the poles' lowest 10 cm and a tenth of their top (poles-g5;
        # now a seventh and a twentieth), points 0.6-0.8 σ off the true surface at the
        # median. Twelve points reach a step or two round a pole, where a quadric height
        # field holds. Only nearer, as above.
        if split and math.isfinite(bend):
            near = np.zeros(k, np.bool_)
            n_near = 0
            for t in range(1, k):
                if n_near == _CURVED_LEAST:
                    break
                if same[t] or other[t]:
                    near[t] = True
                    n_near += 1
            if n_near == _CURVED_LEAST:
                _, curved = _plane_offset(original[i], surface, idx[i], near, n_near, normals, bend)
                if curved >= 0.0:
                    plane = min(plane, curved)
                    tangent = min(tangent, curved)
        out[i] = max(plane, tangent) if tangents else plane
    return out


@njit(cache=_CACHE)
def _tangent_offset(query, surface, normals, idx_row, member, nearest):  # type: ignore[no-untyped-def]
    """Median of |n_j · (query − surface_j)| over the first ``nearest`` slots with member[t]
    (the nearest members: ``idx_row`` is in distance order), float64."""
    buf = np.empty(nearest)
    pos = np.empty(nearest, np.int64)
    m = 0
    for t in range(len(idx_row)):
        if m == nearest:
            break
        if member[t]:
            j = idx_row[t]
            off = (query[0] - surface[j, 0]) * normals[j, 0]
            off += (query[1] - surface[j, 1]) * normals[j, 1]
            off += (query[2] - surface[j, 2]) * normals[j, 2]
            buf[m] = abs(off)
            m += 1
    return _median(buf, pos, m)


@njit(cache=_CACHE)
def _select(d, j, m, kth):  # type: ignore[no-untyped-def]
    """Quickselect in place over the first m entries (Hoare partition, median-of-three pivot):
    afterwards d[kth] is the (kth+1)-th smallest, d[:kth] ≤ d[kth] ≤ d[kth+1:m]; j follows d.

    numba's np.partition and np.argsort cost 4× and 15× as much on these short arrays."""
    lo, hi = 0, m - 1
    while hi > lo:
        mid = (lo + hi) // 2
        a, b, c = d[lo], d[mid], d[hi]
        pivot = max(min(a, b), min(max(a, b), c))
        i, e = lo, hi
        while i <= e:
            while d[i] < pivot:
                i += 1
            while d[e] > pivot:
                e -= 1
            if i <= e:
                d[i], d[e] = d[e], d[i]
                j[i], j[e] = j[e], j[i]
                i += 1
                e -= 1
        if kth <= e:
            hi = e
        elif kth >= i:
            lo = i
        else:
            return


@njit(cache=_CACHE, inline="always")
def _median(buf, pos, m):  # type: ignore[no-untyped-def]
    """numpy's median of buf[:m] (m ≥ 1), partially reordering it: the middle order statistic,
    or the mean of the two middle ones."""
    half = m // 2
    _select(buf, pos, m, half)
    hi = buf[half]
    if m % 2:
        return hi
    lo = buf[0]
    for t in range(1, half):
        lo = max(lo, buf[t])
    return (lo + hi) / 2.0


@njit(parallel=True, cache=_CACHE)
def row_median(values, idx, start, stop):  # type: ignore[no-untyped-def]
    """(n,) median of values[idx[i, start:stop]] for every row i, equal to numpy's median
    (the middle order statistic, or the mean of the two middle ones; NaN if any is NaN).

    numpy's ``median(values[idx], axis=1)`` gathers an (n, k) array and partitions each row
    through a generic path: 1.7 s for a million rows of 63 (this kernel: a few per cent)."""
    n = idx.shape[0]
    m = stop - start
    out = np.empty(n)
    for i in prange(n):
        buf = np.empty(m)
        pos = np.empty(m, np.int64)
        nan = False
        for t in range(m):
            v = values[idx[i, start + t]]
            nan = nan or v != v
            buf[t] = v
        if nan or m == 0:
            out[i] = np.nan
            continue
        out[i] = _median(buf, pos, m)
    return out


#: Rows per work item of the masked row kernels: each item allocates its buffers once.
_ROW_BLOCK = 1024


@njit(parallel=True, cache=_CACHE)
def masked_row_median(values, idx, usable):  # type: ignore[no-untyped-def]
    """(n,) median of values[j] over the usable neighbours j = idx[i, 1:] of every row i
    (column 0, the row itself, is skipped), equal to numpy's median of those values; NaN
    where no neighbour is usable."""
    n, k = idx.shape
    out = np.empty(n)
    for block in prange((n + _ROW_BLOCK - 1) // _ROW_BLOCK):
        buf = np.empty(k)
        pos = np.empty(k, np.int64)
        for i in range(block * _ROW_BLOCK, min(n, (block + 1) * _ROW_BLOCK)):
            m = 0
            for t in range(1, k):
                j = idx[i, t]
                if usable[j]:
                    buf[m] = values[j]
                    m += 1
            out[i] = _median(buf, pos, m) if m else np.nan
    return out


@njit(parallel=True, cache=_CACHE)
def masked_row_mean(values, idx, usable):  # type: ignore[no-untyped-def]
    """Mean of values[j] over the neighbours j = idx[i, 1:] of every row i that are usable and
    finite (column 0 skipped), and their count: (n,) float64 (0 where none) and (n,) int64."""
    n, k = idx.shape
    mean = np.zeros(n)
    count = np.zeros(n, np.int64)
    for i in prange(n):
        total = 0.0
        m = 0
        for t in range(1, k):
            j = idx[i, t]
            v = values[j]
            if usable[j] and np.isfinite(v):
                total += v
                m += 1
        count[i] = m
        if m:
            mean[i] = total / m
    return mean, count


@njit(cache=_CACHE, inline="always")
def _cholesky6(m, chol):  # type: ignore[no-untyped-def]
    """Upper Cholesky factor ``chol`` (Uᵀ U = m) of a 6×6 symmetric positive definite ``m``.

    Only the upper triangle of ``m`` is read. Returns False when a pivot falls below 1e-6 of
    the largest diagonal entry: too few or too degenerate samples to fit six coefficients.
    """
    floor = 0.0
    for r in range(6):
        floor = max(floor, m[r, r])
    floor *= 1e-6
    for r in range(6):
        for c in range(r, 6):
            s = m[r, c]
            for t in range(r):
                s -= chol[t, r] * chol[t, c]
            if c == r:
                if s <= floor:
                    return False
                chol[r, r] = math.sqrt(s)
            else:
                chol[r, c] = s / chol[r, r]
    return True


@njit(cache=_CACHE, inline="always")
def _cholesky_solve6(chol, rhs, out):  # type: ignore[no-untyped-def]
    """``out`` = m⁻¹ rhs, from the factor of :func:`_cholesky6`."""
    for r in range(6):  # Uᵀ y = rhs
        s = rhs[r]
        for t in range(r):
            s -= chol[t, r] * out[t]
        out[r] = s / chol[r, r]
    for r in range(5, -1, -1):  # U x = y
        s = out[r]
        for t in range(r + 1, 6):
            s -= chol[r, t] * out[t]
        out[r] = s / chol[r, r]


@njit(cache=_CACHE, inline="always")
def _quadric_evidence(design, offset, weight, k, mean, den, den2, buf):  # type: ignore[no-untyped-def]
    """(d, v) of one neighbourhood: d = c₀ − m between the intercept c₀ of the weighted
    least-squares quadric fit and the weighted mean m, and v = var(d) on a flat surface.

    ``design`` (k, 6) holds the rows (1, u, v) in any tangent frame (the rest is filled here,
    :func:`_principal_design`), ``offset`` (k,) the offsets h and
    ``weight`` (k,) the weights w; ``mean`` = Σ w h / Σ w, ``den`` = Σ w, ``den2`` = Σ w².
    ``buf`` is (3, 6, 6) scratch. m is the efficient estimate on a flat surface, so
    var(d) = var(c₀) − var(m) there (Hausman 1978); both use the quadric fit's weighted
    residual variance, with Kish's effective count den²/den2 for its degrees of freedom.
    A degenerate fit (too few or too collinear samples) gives (0, 0); otherwise ``buf[2, 1]``
    holds the fit's six coefficients on return (:func:`set_quadric_evidence` reads them).
    """
    _principal_design(design, weight, k)
    gram, chol = buf[0], buf[1]
    rhs, coef, unit, a = buf[2, 0], buf[2, 1], buf[2, 2], buf[2, 3]
    gram[:] = 0.0
    rhs[:] = 0.0
    for t in range(k):
        w, h = weight[t], offset[t]
        for r in range(6):
            wb = w * design[t, r]
            rhs[r] += wb * h
            for q in range(r, 6):
                gram[r, q] += wb * design[t, q]
    if not _cholesky6(gram, chol):
        return 0.0, 0.0
    _cholesky_solve6(chol, rhs, coef)
    # var(c₀) ∝ Σ w² (xᵀ a)² with a = gram⁻¹ e₀ (the sandwich form of weighted LS)
    unit[:] = 0.0
    unit[0] = 1.0
    _cholesky_solve6(chol, unit, a)
    spread = 0.0
    rss = 0.0
    for t in range(k):
        xa = 0.0
        fit = 0.0
        for r in range(6):
            xa += design[t, r] * a[r]
            fit += design[t, r] * coef[r]
        spread += weight[t] * weight[t] * xa * xa
        rss += weight[t] * (offset[t] - fit) ** 2
    effective = den * den / den2
    variance = rss / den * effective / max(effective - 6.0, 1.0)
    return coef[0] - mean, max(variance * (spread - den2 / (den * den)), 0.0)


@njit(cache=_CACHE, inline="always")
def _tangent_frame(nx, ny, nz):  # type: ignore[no-untyped-def]
    """An orthonormal (t1, t2) ⟂ n: t1 = n × (the axis least aligned with n), t2 = n × t1."""
    ax, ay = (1.0, 0.0) if abs(nx) < 0.9 else (0.0, 1.0)
    t1x, t1y, t1z = -nz * ay, nz * ax, nx * ay - ny * ax
    norm = math.sqrt(t1x * t1x + t1y * t1y + t1z * t1z)
    t1x, t1y, t1z = t1x / norm, t1y / norm, t1z / norm
    return t1x, t1y, t1z, ny * t1z - nz * t1y, nz * t1x - nx * t1z, nx * t1y - ny * t1x


@njit(cache=_CACHE, inline="always")
def _design_row(row, dx, dy, dz, frame, inv_unit):  # type: ignore[no-untyped-def]
    """Fill ``row[:3]`` with (1, u, v) of the displacement (dx, dy, dz) in the tangent
    ``frame`` of :func:`_tangent_frame`, in units of 1 / ``inv_unit`` (the quadratic
    columns are :func:`_quadric_evidence`'s)."""
    t1x, t1y, t1z, t2x, t2y, t2z = frame
    row[0] = 1.0
    row[1] = (dx * t1x + dy * t1y + dz * t1z) * inv_unit
    row[2] = (dx * t2x + dy * t2y + dz * t2z) * inv_unit


@njit(cache=_CACHE, inline="always")
def _principal_design(design, weight, k):  # type: ignore[no-untyped-def]
    """Turn the (u, v) columns of ``design`` to the principal axes of their weighted scatter
    (u along the major one) and fill the quadratic columns (u², uv, v²).

    The fit does not depend on the tangent frame, but the Cholesky pivots that decide
    whether it is degenerate do; in the principal frame they are the same for any rotation
    of the cloud (an axis turned by π flips signs only, which leaves the pivots as they are).
    """
    suu = 0.0
    suv = 0.0
    svv = 0.0
    for t in range(k):
        w, u, v = weight[t], design[t, 1], design[t, 2]
        suu += w * u * u
        suv += w * u * v
        svv += w * v * v
    angle = 0.5 * math.atan2(2.0 * suv, suu - svv)
    c, s = math.cos(angle), math.sin(angle)
    for t in range(k):
        u, v = design[t, 1], design[t, 2]
        u, v = c * u + s * v, c * v - s * u
        design[t, 1], design[t, 2] = u, v
        design[t, 3], design[t, 4], design[t, 5] = u * u, u * v, v * v


#: Rows per parallel task of the quadric kernels (their scratch is allocated once per task).
_QUADRIC_CHUNK = 256


@njit(parallel=True, cache=_CACHE)
def trilateral_quadric_terms(  # type: ignore[no-untyped-def]
    points, normals, curvature, segments, idx, s1, s2, s3, h_n, h_k, gaussian
):
    """The plane estimate m of every point's move along normals[i] (Eq. 8), and the quadric
    fit's evidence (d, v) with the same weights ((n, 3) float64: m, d, v); see
    :func:`core.trilateral.trilateral_filter` (order 2) and :func:`_quadric_evidence`.
    Arguments as :func:`trilateral_shift`; tangent coordinates are in units of σ1 (for
    conditioning). A point without weight gets (0, 0, 0).
    """
    n, k = idx.shape
    out = np.zeros((n, 3))
    inv_n2 = 1.0 / (h_n * h_n)
    inv_k2 = 1.0 / (h_k * h_k)
    inv_unit = math.sqrt(-2.0 * s1)  # 1 / σ1
    for c in prange((n + _QUADRIC_CHUNK - 1) // _QUADRIC_CHUNK):
        design = np.empty((k, 6))
        offset = np.empty(k)
        weight = np.empty(k)
        buf = np.zeros((3, 6, 6))
        for i in range(c * _QUADRIC_CHUNK, min(n, (c + 1) * _QUADRIC_CHUNK)):
            frame = _tangent_frame(normals[i, 0], normals[i, 1], normals[i, 2])
            num = 0.0
            den = 0.0
            den2 = 0.0
            for t in range(k):
                w, h, dx, dy, dz = _trilateral_weight(
                    points, normals, curvature, segments, i, idx[i, t], s1, s2, s3, inv_n2,
                    inv_k2, gaussian,
                )  # fmt: skip
                num += w * h  # the plane estimate: trilateral_shift's sums (to rounding)
                den += w
                den2 += w * w
                _design_row(design[t], dx, dy, dz, frame, inv_unit)
                offset[t], weight[t] = h, w
            if den <= 0.0:
                continue
            out[i, 0] = num / den
            out[i, 1], out[i, 2] = _quadric_evidence(
                design, offset, weight, k, out[i, 0], den, den2, buf
            )
    return out


@njit(parallel=True, cache=_CACHE)
def plane_quadric_evidence(points, normals, idx, kth, spread):  # type: ignore[no-untyped-def]
    """(d, v) of :func:`_quadric_evidence` for every row of ``idx`` ((q, 2) float64), with
    PCA normals and each point's own widths: spatial Gaussian σ1 = kth[i] / 2, offset
    Gaussian σ2 = 2 spread[i] (the defaults of the trilateral widths, taken locally, so that
    a tile computes exactly what the whole cloud would; no curvature, segment or range
    kernel). Rows with kth[i] = 0 or a degenerate fit get (0, 0).
    """
    q, k = idx.shape
    out = np.zeros((q, 2))
    for c in prange((q + _QUADRIC_CHUNK - 1) // _QUADRIC_CHUNK):
        design = np.empty((k, 6))
        offset = np.empty(k)
        weight = np.empty(k)
        buf = np.zeros((3, 6, 6))
        for i in range(c * _QUADRIC_CHUNK, min(q, (c + 1) * _QUADRIC_CHUNK)):
            if kth[i] <= 0.0:
                continue
            nx, ny, nz = normals[i, 0], normals[i, 1], normals[i, 2]
            frame = _tangent_frame(nx, ny, nz)
            inv_unit = 2.0 / kth[i]
            s1 = -0.5 * inv_unit * inv_unit
            s2 = -0.5 / max(2.0 * spread[i], 1e-3 * kth[i]) ** 2
            num = 0.0
            den = 0.0
            den2 = 0.0
            for t in range(k):
                j = idx[i, t]
                dx = points[j, 0] - points[i, 0]
                dy = points[j, 1] - points[i, 1]
                dz = points[j, 2] - points[i, 2]
                h = dx * nx + dy * ny + dz * nz
                w = _exp(s1 * (dx * dx + dy * dy + dz * dz) + s2 * h * h)
                num += w * h
                den += w
                den2 += w * w
                _design_row(design[t], dx, dy, dz, frame, inv_unit)
                offset[t], weight[t] = h, w
            out[i, 0], out[i, 1] = _quadric_evidence(
                design, offset, weight, k, num / den, den, den2, buf
            )
    return out


@njit(parallel=True, cache=_CACHE)
def set_quadric_evidence(nb, mask, normals, least):  # type: ignore[no-untyped-def]
    """(d, v, misfit) for every padded point set ((b, 3) float64), see
    :func:`core.fuzzy.curvature_offset`: (d, v) of :func:`_quadric_evidence` for an
    unweighted quadric height field along ``normals[s]`` over the set's real slots, centred
    on slot 0 (the point p), against the set's mean offset, and the median |h − fit| of the
    set's offsets h from that quadric; tangent coordinates in units of the set's farthest
    member (for conditioning). NaN where the set has fewer than ``least`` real slots, a zero
    normal or a degenerate fit.
    """
    b, k, _ = nb.shape
    out = np.full((b, 3), np.nan)
    for c in prange((b + _QUADRIC_CHUNK - 1) // _QUADRIC_CHUNK):
        design = np.empty((k, 6))
        offset = np.empty(k)
        weight = np.ones(k)
        buf = np.zeros((3, 6, 6))
        misfit = np.empty(k)
        pos = np.empty(k, np.int64)
        for s in range(c * _QUADRIC_CHUNK, min(b, (c + 1) * _QUADRIC_CHUNK)):
            nx, ny, nz = normals[s, 0], normals[s, 1], normals[s, 2]
            px, py, pz = nb[s, 0, 0], nb[s, 0, 1], nb[s, 0, 2]
            m = 0
            far = 0.0
            for t in range(k):
                if mask[s, t]:
                    dx, dy, dz = nb[s, t, 0] - px, nb[s, t, 1] - py, nb[s, t, 2] - pz
                    far = max(far, dx * dx + dy * dy + dz * dz)
                    m += 1
            if m < least or far <= 0.0 or (nx == 0.0 and ny == 0.0 and nz == 0.0):
                continue
            frame = _tangent_frame(nx, ny, nz)
            inv_unit = 1.0 / math.sqrt(far)
            total = 0.0
            m = 0
            for t in range(k):
                if mask[s, t]:
                    dx, dy, dz = nb[s, t, 0] - px, nb[s, t, 1] - py, nb[s, t, 2] - pz
                    h = dx * nx + dy * ny + dz * nz
                    _design_row(design[m], dx, dy, dz, frame, inv_unit)
                    offset[m] = h
                    total += h
                    m += 1
            count = float(m)
            d, v = _quadric_evidence(design, offset, weight, m, total / count, count, count, buf)
            if d == 0.0 and v == 0.0:  # degenerate
                continue
            out[s, 0], out[s, 1] = d, v
            coef = buf[2, 1]
            for t in range(m):
                fit = 0.0
                for r in range(6):
                    fit += design[t, r] * coef[r]
                misfit[t] = abs(offset[t] - fit)
            out[s, 2] = _median(misfit, pos, m)
    return out
