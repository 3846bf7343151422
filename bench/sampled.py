"""The mesh-sampled denoising benchmark (the PU-Net / score-denoise protocol).

Usage::

    python -m bench.sampled [--quick] [--meshes NAME ...] [--sizes 10000 50000]
                            [--noises 1 2 3] [--methods NAME ...] [--seed 0]

Protocol (Luo & Hu 2021, *Score-Based Point Cloud Denoising*, after Yu et al. 2018):

1. Poisson-disk sample ``n`` points of a test mesh (Open3D's sample elimination, Yuksel 2015),
   normalise them into the unit sphere (centre = bounding-box centre, radius = largest
   distance from it) and add isotropic Gaussian noise σ = 1, 2 or 3 % of that radius.
2. **CD** (Chamfer distance) = mean squared nearest-neighbour distance output → clean sample
   plus clean sample → output, both clouds normalised by the clean sample's bounding sphere.
3. **P2M** (point-to-mesh) = mean over output points of the squared distance to the nearest
   triangle plus mean over triangles of the squared distance to the nearest output point,
   after normalising by the mesh's bounding sphere (pytorch3d's ``point_mesh_face_distance``).

Both are reported ×10⁴, as in the literature. Meshes: ``../shared/data/meshes/*.obj``, fandisk and
``bun_zipper``. **drop %** is the share of input points a method deleted. Methods are those of
:mod:`bench.peers` that fit data without outliers (CGAL bilateral without its outlier step).
One table per (size, noise) with meshes as rows' groups, then a summary of means per method
and, when peers ran, the cases where scanclean is above that shape's best classical row;
JSON in ``bench/results/sampled[-quick].json``.
"""

from __future__ import annotations

import argparse
import itertools
import sys
import traceback
from collections.abc import Sequence
from dataclasses import dataclass
from functools import lru_cache, partial
from typing import Any

import numpy as np
from scipy.spatial import cKDTree

from bench.common import SHARED, header, machine, table, write_json
from bench.peers import METHODS, Method, cgal_bilateral, cgal_jet
from bench.shapes import Mesh, bunny_mesh, closest_on_triangles, fandisk_mesh, read_obj
from scanclean.core._types import Floats, Points

MESH_DIR = SHARED.parent / "meshes"
MESHES = (
    "alligator",
    "beetle",
    "cheburashka",
    "cow",
    "homer",
    "rocker-arm",
    "spot",
    "suzanne",
    "teapot",
    "woody",
    "fandisk",
    "bunny",
)
QUICK_MESHES = ("woody", "teapot", "cheburashka", "fandisk", "bunny", "spot")
SAMPLED_METHODS: dict[str, Method] = {
    "noisy": METHODS["noisy"],
    "scanclean": METHODS["scanclean"],
    "scanclean-paper": METHODS["scanclean-paper"],
    "scanclean-quadric": METHODS["scanclean-quadric"],
    "scanclean-order1": METHODS["scanclean-order1"],
    "cgal-jet-k24": partial(cgal_jet, k=24),
    "cgal-jet-k24x2": partial(cgal_jet, k=24, iterations=2),
    "cgal-jet-k24x3": partial(cgal_jet, k=24, iterations=3),
    "cgal-bilateral-k12": partial(cgal_bilateral, k=12, remove_outliers=False),
    "cgal-bilateral-k120": partial(cgal_bilateral, k=120, remove_outliers=False),
    "o3d-stat": METHODS["o3d-stat"],
}
#: Triangles per chunk of the triangle → points query.
_CHUNK = 8_192


@lru_cache(maxsize=16)
def load_mesh(name: str) -> Mesh:
    """A benchmark mesh by name, degenerate (zero-area) triangles dropped."""
    if name == "fandisk":
        mesh = fandisk_mesh()
    elif name == "bunny":
        mesh = bunny_mesh()
    else:
        mesh = read_obj(MESH_DIR / f"{name}.obj")
    return Mesh(mesh.vertices, mesh.faces[mesh.areas > 0])


def bounding_sphere(points: Points) -> tuple[Floats, float]:
    """Centre (the bounding-box centre) and radius (largest distance from it) of ``points``."""
    centre: Floats = 0.5 * (points.min(axis=0) + points.max(axis=0))
    return centre, float(np.linalg.norm(points - centre, axis=1).max())


def poisson_disk(mesh: Mesh, n: int, seed: int) -> Points:
    """``n`` Poisson-disk samples of ``mesh`` (Open3D: uniform by area ×5, then elimination)."""
    import open3d as o3d

    o3d.utility.random.seed(seed)
    tm = o3d.geometry.TriangleMesh(
        o3d.utility.Vector3dVector(mesh.vertices), o3d.utility.Vector3iVector(mesh.faces)
    )
    cloud = tm.sample_points_poisson_disk(number_of_points=n, init_factor=5)
    return np.asarray(cloud.points, dtype=np.float64).copy()


def triangles_to_points(mesh: Mesh, points: Points) -> Floats:
    """Exact distance from every triangle of ``mesh`` to the nearest of ``points``, ``(f,)``.

    A first bound ``d`` comes from the 8 points nearest the triangle's centroid; any point
    within ``d`` of the triangle lies within ``d + r`` of its centroid (``r`` the
    centroid-to-corner radius), so one ball query per triangle finds the minimum.
    """
    tree = cKDTree(points)
    tri = mesh.vertices[mesh.faces]
    centroid = tri.mean(axis=1)
    radius = np.linalg.norm(tri - centroid[:, None], axis=2).max(axis=1)
    out = np.empty(len(tri))
    k = min(8, len(points))
    for lo in range(0, len(tri), _CHUNK):
        sl = slice(lo, lo + _CHUNK)
        t = tri[sl]
        _, near = tree.query(centroid[sl], k=k)
        near = np.asarray(near).reshape(len(t), k)
        bound = _pair(points[near], t[:, None]).min(axis=1)
        hits = tree.query_ball_point(centroid[sl], bound * (1 + 1e-9) + radius[sl])
        lens = np.fromiter(map(len, hits), dtype=np.int64, count=len(t))
        cand = np.fromiter(itertools.chain.from_iterable(hits), np.int64, int(lens.sum()))
        owner = np.repeat(np.arange(len(t)), lens)
        d = _pair(points[cand], t[owner])
        best = np.full(len(t), np.inf)
        np.minimum.at(best, owner, d)
        out[sl] = np.minimum(best, bound)
    return out


def _pair(p: Points, t: Floats) -> Floats:
    """Distance of points ``p (…, 3)`` to triangles ``t (…, 3, 3)`` (broadcasting)."""
    t = np.broadcast_to(t, (*p.shape[:-1], 3, 3))
    closest = closest_on_triangles(p, t[..., 0, :], t[..., 1, :], t[..., 2, :])
    d: Floats = np.linalg.norm(closest - p, axis=-1)
    return d


@dataclass(frozen=True)
class SampledCase:
    """One noisy Poisson-disk sample of a mesh, in the unit sphere of its clean sample."""

    name: str
    mesh: Mesh  # in the same normalised frame as the points
    clean: Points
    noisy: Points
    sigma: float


def make_case(mesh_name: str, n: int, noise_pct: float, seed: int) -> SampledCase:
    """The case ``<mesh>-<n>-<noise>%``: sample, normalise, add noise (``noise_pct`` % of 1)."""
    mesh = load_mesh(mesh_name)
    clean = poisson_disk(mesh, n, seed)
    centre, radius = bounding_sphere(clean)
    clean = (clean - centre) / radius
    frame = Mesh((mesh.vertices - centre) / radius, mesh.faces)
    sigma = noise_pct / 100.0
    rng = np.random.default_rng([seed, n, round(100 * noise_pct)])
    noisy = clean + sigma * rng.standard_normal(clean.shape)
    return SampledCase(f"{mesh_name}-{n // 1000}k-{noise_pct:g}%", frame, clean, noisy, sigma)


def chamfer_squared(output: Points, clean: Points) -> float:
    """CD: mean squared NN distance output → clean plus clean → output (clean's unit sphere)."""
    centre, radius = bounding_sphere(clean)
    a, b = (output - centre) / radius, (clean - centre) / radius
    forth = np.asarray(cKDTree(b).query(a, k=1)[0])
    back = np.asarray(cKDTree(a).query(b, k=1)[0])
    return float(np.mean(forth**2) + np.mean(back**2))


def point_to_mesh(output: Points, mesh: Mesh) -> float:
    """P2M: mean squared distance points → triangles plus triangles → points (mesh's sphere)."""
    centre, radius = bounding_sphere(mesh.vertices)
    unit = Mesh((mesh.vertices - centre) / radius, mesh.faces)
    pts = (output - centre) / radius
    forth, _ = unit.distance(pts)
    back = triangles_to_points(unit, pts)
    return float(np.mean(forth**2) + np.mean(back**2))


def run_case(case: SampledCase, methods: Sequence[str]) -> list[dict[str, Any]]:
    """Every method on one case; one row each (a failing peer is recorded, not raised)."""
    rows: list[dict[str, Any]] = []
    for name in methods:
        row: dict[str, Any] = {"case": case.name, "method": name}
        try:
            out = SAMPLED_METHODS[name](case.noisy)
            row["cd"] = 1e4 * chamfer_squared(out.points, case.clean)
            row["p2m"] = 1e4 * point_to_mesh(out.points, case.mesh)
            row["drop_pct"] = 100.0 * (1.0 - len(out.points) / len(case.noisy))
            row["time_s"] = out.timings_ms["total"] / 1e3
        except Exception as exc:  # a peer failing must not stop the benchmark
            traceback.print_exc(file=sys.stderr)
            row["error"] = f"{type(exc).__name__}: {exc}"
        rows.append(row)
    return rows


COLUMNS = [
    ("case", "case", ""),
    ("method", "method", ""),
    ("cd", "CD ×1e4", ".3f"),
    ("p2m", "P2M ×1e4", ".3f"),
    ("drop_pct", "drop %", ".2f"),
    ("time_s", "time s", ".2f"),
]
SUMMARY_COLUMNS = [
    ("group", "size / noise", ""),
    ("method", "method", ""),
    ("cd", "mean CD ×1e4", ".3f"),
    ("p2m", "mean P2M ×1e4", ".3f"),
    ("drop_pct", "mean drop %", ".2f"),
    ("worse", "worse than noisy", ""),
]


def summarise(rows: Sequence[dict[str, Any]], methods: Sequence[str]) -> list[dict[str, Any]]:
    """Mean CD / P2M per (size, noise, method), and the cases where a method beat no one."""
    out: list[dict[str, Any]] = []
    groups = sorted({"-".join(r["case"].split("-")[-2:]) for r in rows})
    for group in groups:
        mine = [r for r in rows if r["case"].endswith(group) and "cd" in r]
        noisy = {r["case"]: r for r in mine if r["method"] == "noisy"}
        for method in methods:
            sel = [r for r in mine if r["method"] == method]
            if not sel:
                continue
            worse = [
                r["case"].rsplit("-", 2)[0]
                for r in sel
                if r["case"] in noisy
                and (r["cd"] > noisy[r["case"]]["cd"] or r["p2m"] > noisy[r["case"]]["p2m"])
            ]
            out.append(
                {
                    "group": group,
                    "method": method,
                    "cd": float(np.mean([r["cd"] for r in sel])),
                    "p2m": float(np.mean([r["p2m"] for r in sel])),
                    "drop_pct": float(np.mean([r["drop_pct"] for r in sel])),
                    "worse": ", ".join(worse) if method != "noisy" else "",
                }
            )
    return out


PER_SHAPE_COLUMNS = [
    ("case", "case", ""),
    ("cd", "scanclean CD", ".3f"),
    ("best_cd", "best classical CD", ".3f"),
    ("best_cd_method", "its row", ""),
    ("p2m", "scanclean P2M", ".3f"),
    ("best_p2m", "best classical P2M", ".3f"),
    ("best_p2m_method", "its row", ""),
]


def is_classical(method: str) -> bool:
    """Whether ``method`` is a peer: every method but ``noisy`` and the ``scanclean*`` ones."""
    return method != "noisy" and not method.startswith("scanclean")


def per_shape(rows: Sequence[dict[str, Any]]) -> list[dict[str, Any]]:
    """The cases where scanclean's defaults are above that shape's best classical row
    (:func:`is_classical`) on CD or P2M (§2 of the quality issue asks for none; the group
    means can hide them)."""
    out: list[dict[str, Any]] = []
    for case in dict.fromkeys(r["case"] for r in rows):
        mine = {r["method"]: r for r in rows if r["case"] == case and "cd" in r}
        peers = {m: r for m, r in mine.items() if is_classical(m)}
        if "scanclean" not in mine or not peers:
            continue
        ours = mine["scanclean"]
        best_cd = min(peers, key=lambda m: peers[m]["cd"])
        best_p2m = min(peers, key=lambda m: peers[m]["p2m"])
        if ours["cd"] > peers[best_cd]["cd"] or ours["p2m"] > peers[best_p2m]["p2m"]:
            out.append(
                {
                    "case": case,
                    "cd": ours["cd"],
                    "best_cd": peers[best_cd]["cd"],
                    "best_cd_method": best_cd,
                    "p2m": ours["p2m"],
                    "best_p2m": peers[best_p2m]["p2m"],
                    "best_p2m_method": best_p2m,
                }
            )
    return out


def main(argv: Sequence[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="6 meshes, 10K points, 1 and 2 %%")
    parser.add_argument("--meshes", nargs="+", choices=MESHES)
    parser.add_argument("--sizes", nargs="+", type=int)
    parser.add_argument("--noises", nargs="+", type=float, help="σ in %% of the sphere radius")
    parser.add_argument(
        "--methods", nargs="+", default=list(SAMPLED_METHODS), choices=list(SAMPLED_METHODS)
    )
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args(argv)
    meshes = args.meshes or (QUICK_MESHES if args.quick else MESHES)
    sizes = args.sizes or ([10_000] if args.quick else [10_000, 50_000])
    noises = args.noises or ([1.0, 2.0] if args.quick else [1.0, 2.0, 3.0])
    methods = list(args.methods)
    if "noisy" not in methods:
        methods.insert(0, "noisy")

    print(header())
    out_name = "sampled-quick" if args.quick else "sampled"
    payload: dict[str, Any] = {"machine": machine(), "args": vars(args), "rows": []}
    rows: list[dict[str, Any]] = []
    for n, noise in itertools.product(sizes, noises):
        block: list[dict[str, Any]] = []
        for mesh in meshes:
            block += run_case(make_case(mesh, n, noise, args.seed), methods)
        print(f"\n### {n:,} points, σ = {noise:g} % of the bounding-sphere radius\n")
        print(table(block, COLUMNS), flush=True)
        rows += block
        payload["rows"] = rows
        write_json(out_name, payload)
    summary = summarise(rows, methods)
    behind = per_shape(rows)
    payload["summary"] = summary
    payload["behind_best_classical"] = behind
    write_json(out_name, payload)
    print("\n### Summary: mean over meshes\n")
    print(table(summary, SUMMARY_COLUMNS))
    peers = [m for m in methods if is_classical(m)]
    if "scanclean" in methods and peers:
        cases = {r["case"] for r in rows if r["method"] == "scanclean" and "cd" in r}
        print("\n### Cases where scanclean is above the shape's best classical row\n")
        print(table(behind, PER_SHAPE_COLUMNS) if behind else "none")
        print(f"\n{len(behind)} of {len(cases)} cases above it ({', '.join(peers)})")
    print(f"\nJSON: bench/results/{out_name}.json")


if __name__ == "__main__":
    main()
