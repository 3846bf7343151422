"""Benchmark cases: noisy clouds with a known true surface.

* Analytic surfaces from :mod:`core.synthetic` (``sphere``, ``torus``, ``cube``, ``plane``).
* ``fandisk``: the CAD part ``../shared/data/scans/reference/fandisk.obj`` sampled uniformly by
  area, with the same noise and outlier model as :func:`core.synthetic.make_scan`.
* ``bunny-<scan>``: a raw Stanford range scan, aligned into the frame of ``bun_zipper.ply`` with
  ``bun.conf`` (``p_world = Rᵀ·p_scan + t``, quaternion real part last), optionally with 10 %
  injected outliers uniform in its bounding box. Truth: the zipper mesh.

Distances to meshes are exact point-to-triangle distances (:class:`MeshDistance`). Run
``python -m bench.shapes --self-check`` to check them against brute force and against the
analytic cube.
"""

from __future__ import annotations

import argparse
import itertools
import re
from dataclasses import dataclass
from functools import cached_property, lru_cache
from pathlib import Path
from typing import Protocol

import numpy as np
from scipy.spatial import cKDTree

from bench.common import SHARED, median_spacing, nearest_distance
from scanclean.core._types import Floats, Indices, Mask, Normals, Points
from scanclean.core.plyio import ListProperty, read_ply
from scanclean.core.synthetic import (
    POLE_HEIGHT,
    POLE_RADIUS,
    TORUS_MAJOR,
    make_pole,
    make_scan,
    make_wall,
    pole_grid,
    surface_distance,
)

FANDISK = SHARED / "reference" / "fandisk.obj"
BUNNY_RAW = SHARED / "stanford_bunny" / "raw"
BUNNY_REFERENCE = SHARED / "stanford_bunny" / "reconstruction" / "bun_zipper.ply"
BUNNY_SCANS = ("bun000", "bun045", "bun090", "chin", "ear_back", "top2")

#: Dihedral angle above which a mesh edge counts as a crease.
CREASE_ANGLE_DEG = 30.0
#: Query points per chunk in mesh distance queries (bounds memory).
_CHUNK = 16_384


# --- exact point-to-triangle distance ----------------------------------------------------------


def _dot(u: Points, v: Points) -> Floats:
    d: Floats = np.einsum("...i,...i->...", u, v)
    return d


def _closest_on_segments(p: Points, a: Points, b: Points) -> Points:
    ab = b - a
    length2 = _dot(ab, ab)
    t = np.clip(_dot(p - a, ab) / np.where(length2 > 0, length2, 1.0), 0.0, 1.0)
    out: Points = a + t[..., None] * ab
    return out


def closest_on_triangles(p: Points, a: Points, b: Points, c: Points) -> Points:
    """Closest point of triangle ``(a, b, c)`` to ``p``, row by row.

    Voronoi-region method (Ericson, *Real-Time Collision Detection*, 5.1.5), vectorised; a
    degenerate (zero-area) triangle falls back to its closest edge.

    Parameters
    ----------
    p, a, b, c : (m, 3) float64 ndarray
        Query points and triangle corners.

    Returns
    -------
    (m, 3) float64 ndarray
        The closest point on each triangle.
    """
    p = np.broadcast_to(p, a.shape)
    ab, ac, ap = b - a, c - a, p - a
    bp, cp = p - b, p - c
    d1, d2 = _dot(ab, ap), _dot(ac, ap)
    d3, d4 = _dot(ab, bp), _dot(ac, bp)
    d5, d6 = _dot(ab, cp), _dot(ac, cp)
    vc = d1 * d4 - d3 * d2
    vb = d5 * d2 - d1 * d6
    va = d3 * d6 - d5 * d4
    with np.errstate(divide="ignore", invalid="ignore"):
        t_ab = d1 / (d1 - d3)
        t_ac = d2 / (d2 - d6)
        t_bc = (d4 - d3) / ((d4 - d3) + (d5 - d6))
        denom = va + vb + vc
        v, w = vb / denom, vc / denom
    # Region tests in Ericson's order: the first that holds wins.
    conditions = [
        (d1 <= 0) & (d2 <= 0),
        (d3 >= 0) & (d4 <= d3),
        (vc <= 0) & (d1 >= 0) & (d3 <= 0),
        (d6 >= 0) & (d5 <= d6),
        (vb <= 0) & (d2 >= 0) & (d6 <= 0),
        (va <= 0) & (d4 - d3 >= 0) & (d5 - d6 >= 0),
    ]
    choices = [
        a,
        b,
        a + t_ab[..., None] * ab,
        c,
        a + t_ac[..., None] * ac,
        b + t_bc[..., None] * (c - b),
    ]
    cond = [np.broadcast_to(k[..., None], a.shape) for k in conditions]
    face = a + v[..., None] * ab + w[..., None] * ac
    out: Points = np.select(cond, choices, default=face)
    # Degenerate triangles: the closest of the three edges.
    cross = np.cross(ab, ac)
    flat = _dot(cross, cross) <= 1e-24 * _dot(ab, ab) * _dot(ac, ac)
    if np.any(flat):
        pf, af, bf, cf = p[flat], a[flat], b[flat], c[flat]
        edges = np.stack(
            [
                _closest_on_segments(pf, af, bf),
                _closest_on_segments(pf, bf, cf),
                _closest_on_segments(pf, cf, af),
            ]
        )
        best = np.argmin(np.linalg.norm(edges - pf, axis=2), axis=0)
        out[flat] = edges[best, np.arange(len(pf))]
    return out


class MeshDistance:
    """Exact unsigned distance from points to a triangle mesh.

    Candidates come from kd-trees over triangle centroids, one per size class (bounding radius
    within a factor 2): a first guess ``d`` (exact distance to the triangles of the 16 nearest
    centroids) bounds the answer, and every triangle ``t`` with ``dist(q, t) ≤ d`` has its
    centroid within ``d + r_t`` of ``q`` (``r_t`` its centroid-to-corner radius), so one ball
    query per class finds them all. Exact, with no false negatives.

    Parameters
    ----------
    vertices : (v, 3) float64 ndarray
    faces : (f, 3) int64 ndarray
    """

    def __init__(self, vertices: Points, faces: Indices) -> None:
        self.tri = np.asarray(vertices, dtype=np.float64)[np.asarray(faces)]
        self.centroid = self.tri.mean(axis=1)
        radius = np.linalg.norm(self.tri - self.centroid[:, None, :], axis=2).max(axis=1)
        self._tree = cKDTree(self.centroid)
        scale = np.median(radius[radius > 0]) if np.any(radius > 0) else 1.0
        size_class = np.floor(np.log2(np.maximum(radius, 1e-300) / scale)).clip(-8, 30)
        self._classes: list[tuple[Indices, cKDTree, float]] = []
        for k in np.unique(size_class):
            members = np.flatnonzero(size_class == k)
            rmax = float(radius[members].max())
            self._classes.append((members, cKDTree(self.centroid[members]), rmax))

    def _pair_distance(self, q: Points, tri: Indices) -> Floats:
        t = self.tri[tri]
        closest = closest_on_triangles(q, t[..., 0, :], t[..., 1, :], t[..., 2, :])
        d: Floats = np.linalg.norm(closest - q, axis=-1)
        return d

    def __call__(self, query: Points) -> tuple[Floats, Indices]:
        """Distance of each query point and the index of its nearest triangle.

        Parameters
        ----------
        query : (q, 3) float64 ndarray

        Returns
        -------
        distance : (q,) float64 ndarray
        face : (q,) int64 ndarray
        """
        q = np.asarray(query, dtype=np.float64)
        dist = np.empty(len(q))
        face = np.empty(len(q), dtype=np.int64)
        for lo in range(0, len(q), _CHUNK):
            sl = slice(lo, lo + _CHUNK)
            dist[sl], face[sl] = self._chunk(q[sl])
        return dist, face

    def _chunk(self, q: Points) -> tuple[Floats, Indices]:
        # 1. Upper bound from the triangles of the nearest centroids.
        k = min(16, len(self.tri))
        _, near = self._tree.query(q, k=k)
        near = np.asarray(near, dtype=np.int64).reshape(len(q), k)
        d_near = self._pair_distance(q[:, None, :], near)
        best = np.argmin(d_near, axis=1)
        rows = np.arange(len(q))
        bound, face = d_near[rows, best], near[rows, best]
        # 2. Every triangle that could beat the bound, per size class; keep the closest.
        pair_q: list[Indices] = []
        pair_t: list[Indices] = []
        for members, tree, rmax in self._classes:
            hits = tree.query_ball_point(q, bound * (1 + 1e-9) + rmax, return_sorted=False)
            lens = np.fromiter(map(len, hits), dtype=np.int64, count=len(q))
            flat = np.fromiter(itertools.chain.from_iterable(hits), np.int64, int(lens.sum()))
            pair_q.append(np.repeat(rows, lens))
            pair_t.append(members[flat])
        pq, pt = np.concatenate(pair_q), np.concatenate(pair_t)
        for lo in range(0, len(pq), 1 << 20):
            sq, st = pq[lo : lo + (1 << 20)], pt[lo : lo + (1 << 20)]
            d = self._pair_distance(q[sq], st)
            # Minimum per query: sort by (query, distance), first of each query wins.
            order = np.lexsort((d, sq))
            first = np.ones(len(order), dtype=bool)
            first[1:] = sq[order][1:] != sq[order][:-1]
            win = order[first]
            better = d[win] < bound[sq[win]]
            bound[sq[win][better]] = d[win][better]
            face[sq[win][better]] = st[win][better]
        return bound, face


# --- meshes ------------------------------------------------------------------------------------


@dataclass(frozen=True)
class Mesh:
    """A triangle mesh: ``vertices (v, 3)`` float64, ``faces (f, 3)`` int64."""

    vertices: Points
    faces: Indices

    @cached_property
    def face_normals(self) -> Normals:
        t = self.vertices[self.faces]
        n = np.cross(t[:, 1] - t[:, 0], t[:, 2] - t[:, 0])
        length = np.linalg.norm(n, axis=1, keepdims=True)
        unit: Normals = n / np.where(length > 0, length, 1.0)
        return unit

    @cached_property
    def areas(self) -> Floats:
        t = self.vertices[self.faces]
        a: Floats = 0.5 * np.linalg.norm(np.cross(t[:, 1] - t[:, 0], t[:, 2] - t[:, 0]), axis=1)
        return a

    @cached_property
    def distance(self) -> MeshDistance:
        return MeshDistance(self.vertices, self.faces)

    @property
    def diagonal(self) -> float:
        return float(np.linalg.norm(self.vertices.max(axis=0) - self.vertices.min(axis=0)))

    def sample(self, n: int, rng: np.random.Generator) -> tuple[Points, Normals]:
        """``n`` points uniform by area, and the normal of the face each lies on."""
        cdf = np.cumsum(self.areas)
        tri = np.searchsorted(cdf, rng.uniform(0.0, cdf[-1], size=n), side="right")
        tri = np.minimum(tri, len(self.faces) - 1)
        u, v = rng.uniform(size=(2, n))
        flip = u + v > 1
        u, v = np.where(flip, 1 - u, u), np.where(flip, 1 - v, v)
        t = self.vertices[self.faces[tri]]
        points = t[:, 0] + u[:, None] * (t[:, 1] - t[:, 0]) + v[:, None] * (t[:, 2] - t[:, 0])
        return points, self.face_normals[tri]

    def crease_segments(self, angle_deg: float = CREASE_ANGLE_DEG) -> Points:
        """Edges whose two faces meet at more than ``angle_deg``, plus boundary and non-manifold
        edges, as ``(e, 2, 3)`` segment end points."""
        edges = np.sort(self.faces[:, [0, 1, 1, 2, 2, 0]].reshape(-1, 2), axis=1)
        owner = np.repeat(np.arange(len(self.faces)), 3)
        unique, inverse, counts = np.unique(edges, axis=0, return_inverse=True, return_counts=True)
        inverse = inverse.ravel()
        order = np.argsort(inverse, kind="stable")
        start = np.concatenate([[0], np.cumsum(counts)[:-1]])
        crease = counts != 2
        two = np.flatnonzero(counts == 2)
        f0, f1 = owner[order[start[two]]], owner[order[start[two] + 1]]
        cosang = np.einsum("ij,ij->i", self.face_normals[f0], self.face_normals[f1])
        crease[two] = cosang < np.cos(np.radians(angle_deg))
        seg: Points = self.vertices[unique[crease]]
        return seg


def read_obj(path: Path) -> Mesh:
    """Vertices and triangles of a Wavefront OBJ (``v`` and ``f`` lines; ``a/b/c`` indices).

    Polygons with more than three corners are split into fans around their first corner.
    """
    text = path.read_text()
    v = re.findall(r"^v\s+(\S+)\s+(\S+)\s+(\S+)", text, flags=re.MULTILINE)
    faces: list[tuple[int, int, int]] = []
    for line in re.findall(r"^f\s+(.*)$", text, flags=re.MULTILINE):
        corners = [int(c.split("/")[0]) - 1 for c in line.split()]
        faces += [(corners[0], b, c) for b, c in itertools.pairwise(corners[1:])]
    return Mesh(np.array(v, dtype=np.float64), np.array(faces, dtype=np.int64).reshape(-1, 3))


def read_ply_mesh(path: Path) -> Mesh:
    """Vertices and triangles (``face.vertex_indices``) of a PLY mesh, via :mod:`core.plyio`."""
    cloud = read_ply(path)
    prop = cloud.element("face").property("vertex_indices")
    if not isinstance(prop, ListProperty) or np.any(prop.counts != 3):
        raise ValueError(f"{path}: faces must be triangles in face.vertex_indices")
    faces = np.asarray(prop.values, dtype=np.int64).reshape(-1, 3)
    return Mesh(cloud.points(), faces)


# --- truth: distance, normals, creases ----------------------------------------------------------


class Truth(Protocol):
    """The true surface of a case."""

    def nearest(self, query: Points) -> tuple[Floats, Normals]:
        """Distance to the surface and the (sign-free) normal at the nearest surface point."""
        ...

    def crease_distance(self, query: Points) -> Floats | None:
        """Distance to the nearest crease (sharp edge), or None if the surface has none."""
        ...


@dataclass(frozen=True)
class AnalyticTruth:
    """Truth of a :mod:`core.synthetic` surface."""

    surface: str

    def nearest(self, query: Points) -> tuple[Floats, Normals]:
        q = np.asarray(query, dtype=np.float64)
        dist = surface_distance(self.surface, q)  # type: ignore[arg-type]
        if self.surface == "sphere":
            normal = q
        elif self.surface == "torus":
            ring = q.copy()
            ring[:, 2] = 0
            ring *= TORUS_MAJOR / np.maximum(np.linalg.norm(ring, axis=1, keepdims=True), 1e-300)
            normal = q - ring
        elif self.surface == "cube":
            # Nearest face: inside, the largest |coordinate|; outside, the largest excess.
            normal = np.zeros_like(q)
            axis = np.argmax(np.abs(q), axis=1)
            normal[np.arange(len(q)), axis] = 1.0
        else:  # plane
            normal = np.tile([0.0, 0.0, 1.0], (len(q), 1))
        length = np.linalg.norm(normal, axis=1, keepdims=True)
        unit: Normals = normal / np.where(length > 0, length, 1.0)
        return dist, unit

    def crease_distance(self, query: Points) -> Floats | None:
        if self.surface != "cube":
            return None
        # The 12 edges of [-1, 1]³: two coordinates at ±1, the third free in [-1, 1].
        a = np.abs(np.asarray(query, dtype=np.float64))
        e = a - 1.0
        free = np.maximum(e, 0.0) ** 2
        d2 = np.stack(
            [
                free[:, i] + e[:, j] ** 2 + e[:, k] ** 2
                for i, j, k in ((0, 1, 2), (1, 0, 2), (2, 0, 1))
            ]
        )
        d: Floats = np.sqrt(d2.min(axis=0))
        return d


@dataclass(frozen=True)
class WallTruth:
    """Truth of :func:`core.synthetic.make_wall`: two unit squares ``gap`` apart along z."""

    gap: float

    def nearest(self, query: Points) -> tuple[Floats, Normals]:
        q = np.asarray(query, dtype=np.float64)
        far = q - np.array([0.0, 0.0, self.gap])
        dist = np.minimum(surface_distance("plane", q), surface_distance("plane", far))
        return dist, np.tile([0.0, 0.0, 1.0], (len(q), 1))

    def crease_distance(self, query: Points) -> Floats | None:
        return None


@dataclass(frozen=True)
class MeshTruth:
    """Truth of a triangle mesh; creases are its edges sharper than ``crease_angle`` degrees."""

    mesh: Mesh
    crease_angle: float | None = CREASE_ANGLE_DEG

    def nearest(self, query: Points) -> tuple[Floats, Normals]:
        dist, face = self.mesh.distance(query)
        return dist, self.mesh.face_normals[face]

    @cached_property
    def _creases(self) -> Points:
        assert self.crease_angle is not None
        return self.mesh.crease_segments(self.crease_angle)

    def crease_distance(self, query: Points) -> Floats | None:
        if self.crease_angle is None:
            return None
        seg = self._creases
        q = np.asarray(query, dtype=np.float64)
        out = np.empty(len(q))
        step = max(1, 4_000_000 // max(1, len(seg)))
        for lo in range(0, len(q), step):
            qc = q[lo : lo + step, None, :]
            closest = _closest_on_segments(qc, seg[None, :, 0], seg[None, :, 1])
            out[lo : lo + step] = np.linalg.norm(closest - qc, axis=2).min(axis=1)
        return out


# --- cases -------------------------------------------------------------------------------------


@dataclass(frozen=True)
class Case:
    """One benchmark input with its truth.

    Attributes
    ----------
    name : str
        ``<shape>-n<noise %>-o<outlier %>`` or ``bunny-<scan>[-o10]``.
    points : (n, 3) float64 ndarray
        The noisy input.
    is_outlier : (n,) bool ndarray
        Injected outliers (a raw scan's own stray points count as surface points).
    sigma : float
        Absolute noise σ: exact for synthetic cases; for real scans 1.4826 × the median
        distance of the raw points to the reference (the σ of a normal whose |·| has that median).
    diagonal : float
        Bounding-box diagonal of the true surface.
    truth : Truth
    reference : (r, 3) float64 ndarray
        A dense noise-free sample of the surface the scan covers, for the Chamfer distance.
    view : (3,) float64 ndarray or None
        Unit direction towards the scanner, for a range scan (its own +z, in the case's
        frame); None for synthetic cases, which have no scanner.
    """

    name: str
    points: Points
    is_outlier: Mask
    sigma: float
    diagonal: float
    truth: Truth
    reference: Points
    view: Normals | None = None


def _inject(
    clean: Points,
    normals: Normals,
    *,
    noise: float,
    outliers: float,
    diagonal: float,
    rng: np.random.Generator,
) -> tuple[Points, Mask]:
    """Isotropic noise and uniform outliers with :func:`core.synthetic.make_scan`'s model."""
    n = len(clean)
    noisy = clean + noise * diagonal * rng.standard_normal((n, 3))
    low, high = clean.min(axis=0), clean.max(axis=0)
    extent = high - low
    margin = 0.1 * np.maximum(extent, extent.max())
    n_out = round(outliers * n)
    stray = rng.uniform(low - margin, high + margin, size=(n_out, 3))
    order = rng.permutation(n + n_out)
    mask = np.concatenate([np.zeros(n, bool), np.ones(n_out, bool)])[order]
    return np.concatenate([noisy, stray])[order], mask


@lru_cache(maxsize=1)
def fandisk_mesh() -> Mesh:
    """The fandisk CAD mesh (2,877 vertices, 5,750 triangles)."""
    return read_obj(FANDISK)


@lru_cache(maxsize=1)
def bunny_mesh() -> Mesh:
    """``bun_zipper.ply``, the reference surface of the raw bunny scans."""
    return read_ply_mesh(BUNNY_REFERENCE)


def _quaternion_matrix(qx: float, qy: float, qz: float, qw: float) -> Floats:
    x, y, z, w = np.array([qx, qy, qz, qw]) / np.linalg.norm([qx, qy, qz, qw])
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
            [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
            [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
        ]
    )


def bunny_pose(scan: str) -> tuple[Floats, Floats]:
    """Rotation ``R`` (3, 3) and translation ``t`` (3,) of a raw bunny scan (``bun.conf``):
    a row ``p`` of the scan's own frame is ``p @ R + t`` in the frame of ``bun_zipper.ply``."""
    for line in (BUNNY_RAW / "bun.conf").read_text().splitlines():
        parts = line.split()
        if parts[:2] == ["bmesh", f"{scan}.ply"]:
            tx, ty, tz, qx, qy, qz, qw = map(float, parts[2:9])
            break
    else:
        raise ValueError(f"{scan}.ply is not in bun.conf")
    return _quaternion_matrix(qx, qy, qz, qw), np.array([tx, ty, tz])


@lru_cache(maxsize=8)
def bunny_scan(scan: str) -> Points:
    """A raw bunny scan mapped into the frame of ``bun_zipper.ply`` (``bun.conf``)."""
    R, t = bunny_pose(scan)
    points = read_ply(BUNNY_RAW / f"{scan}.ply").points()
    # p_world = Rᵀ·p + t for column vectors, i.e. P·R + t for rows.
    aligned: Points = points @ R + t
    return aligned


def synthetic_case(
    shape: str, n_points: int, *, noise: float, outliers: float, seed: int = 0
) -> Case:
    """An analytic surface or ``fandisk`` with isotropic noise and uniform outliers.

    Parameters
    ----------
    shape : {'sphere', 'torus', 'cube', 'plane', 'fandisk'}
    n_points : int
        Surface samples; ``round(outliers · n_points)`` outliers come on top.
    noise, outliers : float
        σ as a fraction of the bounding-box diagonal; outliers as a fraction of ``n_points``.
    seed : int
        Seed of the case's generator (the dense reference sample uses ``seed + 1``).
    """
    rng = np.random.default_rng(seed)
    name = f"{shape}-n{100 * noise:g}-o{100 * outliers:g}"
    n_ref = max(4 * n_points, 100_000)
    if shape == "fandisk":
        mesh = fandisk_mesh()
        clean, normals = mesh.sample(n_points, rng)
        points, mask = _inject(
            clean, normals, noise=noise, outliers=outliers, diagonal=mesh.diagonal, rng=rng
        )
        reference, _ = mesh.sample(n_ref, np.random.default_rng(seed + 1))
        truth: Truth = MeshTruth(mesh)
        return Case(name, points, mask, noise * mesh.diagonal, mesh.diagonal, truth, reference)
    scan = make_scan(shape, n_points, noise=noise, outliers=outliers, rng=rng)  # type: ignore[arg-type]
    reference = make_scan(shape, n_ref, noise=0.0, rng=np.random.default_rng(seed + 1)).clean  # type: ignore[arg-type]
    return Case(
        name,
        scan.points,
        scan.is_outlier,
        scan.noise_sigma,
        scan.diagonal,
        AnalyticTruth(shape),
        reference,
    )


def wall_case(gap_spacings: float, n_points: int, *, seed: int = 0) -> Case:
    """A thin wall ``gap_spacings`` grid spacings thick (``s = sqrt(8 / n)``), σ = s / 2.

    Case ``wall-g<gap>``: two noisy unit squares (:func:`core.synthetic.make_wall`), no
    outliers; the bench's length unit is the bounding-box diagonal as for the other shapes.
    """
    rng = np.random.default_rng(seed)
    spacing = float(np.sqrt(8.0 / n_points))
    gap = gap_spacings * spacing
    points, _, _ = make_wall(n_points, gap=gap, noise=0.5 * spacing, rng=rng)
    reference, _, _ = make_wall(
        max(4 * n_points, 100_000), gap=gap, noise=0.0, rng=np.random.default_rng(seed + 1)
    )
    diagonal = float(np.sqrt(8.0 + gap**2))
    mask = np.zeros(len(points), dtype=bool)
    return Case(
        f"wall-g{gap_spacings:g}", points, mask, 0.5 * spacing, diagonal, WallTruth(gap), reference
    )


#: The noise of :func:`pole_case` (m), as core.synthetic.make_pole's default.
POLE_NOISE = 0.002


@dataclass(frozen=True)
class PoleTruth:
    """Truth of :func:`pole_case`: the ground ``z = 0`` and open cylinders of radius
    ``POLE_RADIUS`` from z = 0 to ``POLE_HEIGHT`` round the vertical axes through ``axes``."""

    axes: tuple[tuple[float, float], ...]

    def nearest(self, query: Points) -> tuple[Floats, Normals]:
        q = np.asarray(query, dtype=np.float64)
        dist = np.abs(q[:, 2])
        normal = np.tile([0.0, 0.0, 1.0], (len(q), 1))
        for x, y in self.axes:
            dx, dy = q[:, 0] - x, q[:, 1] - y
            r = np.hypot(dx, dy)
            beyond = np.maximum(q[:, 2] - POLE_HEIGHT, 0.0) + np.maximum(-q[:, 2], 0.0)
            wall = np.hypot(r - POLE_RADIUS, beyond)
            nearer = wall < dist
            dist = np.where(nearer, wall, dist)
            radial = np.column_stack([dx, dy, np.zeros(len(q))]) / np.maximum(r, 1e-12)[:, None]
            normal = np.where(nearer[:, None], radial, normal)
        return dist, normal

    def crease_distance(self, query: Points) -> Floats | None:
        return None


def pole_case(ground_cm: float, *, seed: int = 0) -> Case:
    """Nine thin poles on the ground (core.regimes, the residual test's curved faces, stage 1's
    curvature correction).

    Case ``poles-g<cm>``: :func:`core.synthetic.make_pole` with nine poles (radius 5 cm, 2 m,
    sampled at random every 2.5 cm: 12-13 points round each, 1,005 per pole) on a 3 × 3 grid
    a quarter of the ground's width apart, on ground sampled every ``ground_cm`` cm (14,400
    points, less those inside a pole: 31 at 5 cm, 120 at 2.5 cm), 2 mm noise, no outliers.
    The poles hold 39 % of the points, so their radius and their points lost show in the mean
    distance and in the surface deleted. Lengths in metres.
    """
    spacing = ground_cm / 100
    axes = pole_grid(spacing)
    points, _ = make_pole(
        ground_spacing=spacing, rng=np.random.default_rng(seed), noise=POLE_NOISE, axes=axes
    )
    # Four noise-free draws of the scene: a reference four times as dense.
    reference = np.vstack(
        [
            make_pole(
                ground_spacing=spacing,
                rng=np.random.default_rng(seed + 1 + i),
                noise=0.0,
                axes=axes,
            )[0]
            for i in range(4)
        ]
    )
    side = 120 * spacing
    diagonal = float(np.sqrt(2 * side**2 + POLE_HEIGHT**2))
    mask = np.zeros(len(points), dtype=bool)
    return Case(
        f"poles-g{ground_cm:g}", points, mask, POLE_NOISE, diagonal, PoleTruth(axes), reference
    )


def two_noise_case(ratio: float, n_points: int, *, seed: int = 0) -> Case:
    """A plane whose right half is ``ratio`` times as noisy as its left (core.regimes).

    Case ``twonoise-r<ratio>``: the square ``z = 0``, ``|x|, |y| ≤ 1`` (:mod:`core.synthetic`'s
    plane), ``n_points`` uniform samples (spacing ``s = sqrt(4 / n)``), isotropic noise of
    σ = s / 10 where x < 0 and ``ratio`` · s / 10 where x ≥ 0, no outliers. The case's σ is the
    noisy half's.
    """
    rng = np.random.default_rng(seed)
    spacing = float(np.sqrt(4.0 / n_points))
    clean = np.column_stack([rng.uniform(-1.0, 1.0, (n_points, 2)), np.zeros(n_points)])
    quiet = 0.1 * spacing
    sigma = np.where(clean[:, 0] >= 0.0, ratio * quiet, quiet)
    points = clean + sigma[:, None] * rng.standard_normal((n_points, 3))
    n_ref = max(4 * n_points, 100_000)
    square = np.random.default_rng(seed + 1).uniform(-1.0, 1.0, (n_ref, 2))
    reference = np.column_stack([square, np.zeros(n_ref)])
    mask = np.zeros(n_points, dtype=bool)
    return Case(
        f"twonoise-r{ratio:g}",
        points,
        mask,
        ratio * quiet,
        float(np.sqrt(8.0)),
        AnalyticTruth("plane"),
        reference,
    )


def bunny_case(scan: str, *, outliers: float = 0.0, seed: int = 0) -> Case:
    """A raw bunny scan against ``bun_zipper.ply``, optionally with injected outliers.

    Injected outliers: ``round(outliers · n)`` points uniform in the scan's bounding box.
    The Chamfer reference is a dense area-uniform sample of the zipper mesh restricted to the
    part the scan sees (within 4 median spacings of a raw point).
    """
    rng = np.random.default_rng(seed)
    raw = bunny_scan(scan)
    mesh = bunny_mesh()
    truth = MeshTruth(mesh, crease_angle=None)
    dist, _ = truth.nearest(raw)
    sigma = 1.4826 * float(np.median(dist))
    low, high = raw.min(axis=0), raw.max(axis=0)
    stray = rng.uniform(low, high, size=(round(outliers * len(raw)), 3))
    order = rng.permutation(len(raw) + len(stray))
    points = np.concatenate([raw, stray])[order]
    mask = np.concatenate([np.zeros(len(raw), bool), np.ones(len(stray), bool)])[order]
    dense, _ = mesh.sample(max(8 * len(raw), 200_000), np.random.default_rng(seed + 1))
    seen = nearest_distance(dense, raw) <= 4 * median_spacing(raw)
    name = f"bunny-{scan}" + (f"-o{100 * outliers:g}" if outliers else "")
    # The scanner looks along the scan's own z: +z of its frame points towards it (on every
    # raw scan, PCA normals flipped to +z agree with the mesh's outward normals, mean dot 0.99).
    view = bunny_pose(scan)[0][2]
    return Case(name, points, mask, sigma, mesh.diagonal, truth, dense[seen], view)


# --- self-check --------------------------------------------------------------------------------


def _cube_mesh() -> Mesh:
    corners = np.array(list(itertools.product([-1.0, 1.0], repeat=3)))
    quads = [(0, 1, 3, 2), (4, 6, 7, 5), (0, 4, 5, 1), (2, 3, 7, 6), (0, 2, 6, 4), (1, 5, 7, 3)]
    faces = [(a, b, c) for a, b, c, d in quads] + [(a, c, d) for a, b, c, d in quads]
    return Mesh(corners, np.array(faces, dtype=np.int64))


def self_check(seed: int = 0) -> None:
    """Check :class:`MeshDistance` against brute force and the analytic cube; raise if off."""
    rng = np.random.default_rng(seed)
    # 1. A triangulated cube against the analytic distance of core.synthetic.
    q = rng.uniform(-2.5, 2.5, size=(20_000, 3))
    d_mesh, _ = _cube_mesh().distance(q)
    err = np.abs(d_mesh - surface_distance("cube", q)).max()
    print(f"cube mesh vs analytic:       max |Δ| = {err:.2e}")
    if err > 1e-12:
        raise AssertionError(f"cube mesh distance off by {err}")
    # 2. Random triangles of mixed sizes (some degenerate) and fandisk: accelerated vs all pairs.
    meshes: dict[str, Mesh] = {"fandisk": fandisk_mesh()}
    v = rng.normal(size=(300, 3)) * rng.choice([0.05, 0.3, 1.0], size=(300, 1))
    f = rng.integers(0, 300, size=(200, 3))
    f[:5, 2] = f[:5, 1]  # degenerate: repeated corner
    meshes["random"] = Mesh(v, f)
    for name, mesh in meshes.items():
        lo, hi = mesh.vertices.min(axis=0), mesh.vertices.max(axis=0)
        q = rng.uniform(lo - 0.5 * (hi - lo), hi + 0.5 * (hi - lo), size=(500, 3))
        d_fast, face = mesh.distance(q)
        brute = mesh.distance._pair_distance(
            np.repeat(q[:, None, :], len(mesh.faces), axis=1),
            np.broadcast_to(np.arange(len(mesh.faces)), (len(q), len(mesh.faces))),
        )
        err = np.abs(d_fast - brute.min(axis=1)).max()
        err_face = np.abs(brute[np.arange(len(q)), face] - d_fast).max()
        print(f"{name:>8} fast vs brute force: max |Δ| = {err:.2e} (face {err_face:.2e})")
        if err > 1e-12 or err_face > 1e-12:
            raise AssertionError(f"{name}: fast distance off by {err}")
    # 3. The closest-point routine against a dense barycentric sample of each triangle.
    tri = rng.normal(size=(50, 3, 3))
    p = rng.normal(size=(50, 3)) * 2
    exact = np.linalg.norm(closest_on_triangles(p, tri[:, 0], tri[:, 1], tri[:, 2]) - p, axis=1)
    u, w = np.meshgrid(np.linspace(0, 1, 301), np.linspace(0, 1, 301))
    keep = u + w <= 1
    u, w = u[keep], w[keep]
    dense = (
        tri[:, None, 0]
        + u[None, :, None] * (tri[:, None, 1] - tri[:, None, 0])
        + w[None, :, None] * (tri[:, None, 2] - tri[:, None, 0])
    )
    sampled = np.linalg.norm(dense - p[:, None], axis=2).min(axis=1)
    gap = sampled - exact
    print(f"closest point vs dense sample: {gap.min():.2e} ≤ Δ ≤ {gap.max():.2e}")
    if gap.min() < -1e-12 or gap.max() > 0.05:
        raise AssertionError("closest_on_triangles disagrees with a dense sample")
    print("self-check passed")


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--self-check", action="store_true", help="check the mesh distance")
    args = parser.parse_args(argv)
    if args.self_check:
        self_check()
    else:
        parser.print_help()


if __name__ == "__main__":
    main()
