"""Quality metrics of a method's output against a case's truth.

All lengths are reported in units of the case's bounding-box diagonal ×10³ ("‰ diag") by the
commands; the functions here return absolute values.

Definitions
-----------
mean, p95
    Mean and 95th percentile of the exact distance of every *output* point to the true surface
    (remaining outliers included).
chamfer
    ½ (mean NN distance output → reference + mean NN distance reference → output), with the
    reference the case's dense noise-free sample; the second term punishes holes.
precision, recall
    Over input points: *deleted* = not among the output's ``kept_index``. precision = fraction
    of deleted points that are true outliers; recall = fraction of true outliers deleted;
    recall_far = recall over the outliers farther than 3σ from the true surface (the ones that
    matter); surface_deleted = % of true surface points deleted. None where undefined (nothing
    deleted, no outliers, or a method that moves points without saying which it kept).
crease deleted, crease mean
    For surfaces with creases (cube, fandisk): of the surface's input points within 3σ of a
    crease edge, the % deleted and the mean distance to the true surface of the output points
    they became (the noisy input's row is the reference: a filter that rounds a crease comes
    out above it).
crease normal error
    For surfaces with creases (cube, fandisk): output points within 2σ of a crease edge (exact
    3-D distance to the crease segments). Their normals are estimated by PCA over the k = 12
    nearest output points (the same estimator for every method, so it scores the geometry, not a
    method's normal estimator) and compared, sign-free, with the true normal at the nearest
    surface point: mean angle in degrees. ``own_normal_error`` is the same with the method's own
    normals, where it returns any, over all output points within 3σ of the surface.
"""

from __future__ import annotations

from typing import Any

import numpy as np
from scipy.spatial import cKDTree

from bench.common import MethodOutput, nearest_distance
from bench.shapes import Case
from scanclean.core._types import Floats, Normals, Points

#: Neighbours of the PCA normal estimate used to score creases.
PCA_K = 12
#: Half-width of the crease band, in units of σ.
CREASE_BAND = 2.0
#: Outliers farther than this many σ from the surface must be removed.
FAR = 3.0


def pca_normals(points: Points, k: int = PCA_K) -> Normals:
    """Unoriented PCA normals over the ``k`` nearest neighbours (the point included).

    Parameters
    ----------
    points : (m, 3) float64 ndarray
    k : int

    Returns
    -------
    (m, 3) float64 ndarray
        Eigenvector of the smallest eigenvalue of each neighbourhood's covariance.
    """
    k = min(k, len(points))
    _, nbr = cKDTree(points).query(points, k=k)
    nbr = np.asarray(nbr).reshape(len(points), k)
    out = np.empty((len(points), 3))
    for lo in range(0, len(points), 100_000):
        local = points[nbr[lo : lo + 100_000]]
        local = local - local.mean(axis=1, keepdims=True)
        cov = np.einsum("nki,nkj->nij", local, local)
        _, vec = np.linalg.eigh(cov)
        out[lo : lo + 100_000] = vec[:, :, 0]
    return out


def angle_deg(a: Normals, b: Normals) -> Floats:
    """Sign-free angle between unit vectors, row by row, in degrees."""
    cos = np.abs(np.einsum("ij,ij->i", a, b)) / (
        np.linalg.norm(a, axis=1) * np.linalg.norm(b, axis=1)
    )
    d: Floats = np.degrees(np.arccos(np.clip(cos, 0.0, 1.0)))
    return d


def chamfer(output: Points, reference: Points) -> float:
    """Symmetric mean nearest-neighbour distance (½ the sum of both directions)."""
    if len(output) == 0:
        return float("inf")
    forth = nearest_distance(output, reference).mean()
    back = nearest_distance(reference, output).mean()
    return float(0.5 * (forth + back))


def _deleted(case: Case, out: MethodOutput) -> np.ndarray[Any, np.dtype[np.bool_]] | None:
    n = len(case.points)
    if out.kept_index is None:
        if len(out.points) == n:
            return np.zeros(n, dtype=bool)
        return None
    deleted = np.ones(n, dtype=bool)
    deleted[out.kept_index] = False
    return deleted


def _ratio(num: int, den: int) -> float | None:
    return num / den if den else None


def evaluate(case: Case, out: MethodOutput) -> dict[str, float | int | None]:
    """Every metric of the module docstring for one method on one case.

    Returns
    -------
    dict
        ``n_out, mean, p95, chamfer, precision, recall, recall_far, surface_deleted_pct,
        crease_normal_error, crease_points, own_normal_error`` (lengths absolute).
    """
    pts = np.asarray(out.points, dtype=np.float64)
    dist, true_normal = case.truth.nearest(pts)
    row: dict[str, float | int | None] = {
        "n_out": len(pts),
        "mean": float(dist.mean()) if len(pts) else None,
        "p95": float(np.percentile(dist, 95)) if len(pts) else None,
        "chamfer": chamfer(pts, case.reference),
    }

    # Outlier removal, over input points.
    deleted = _deleted(case, out)
    truth = case.is_outlier
    if deleted is None:
        row |= dict.fromkeys(("precision", "recall", "recall_far", "surface_deleted_pct"))
    else:
        in_dist, _ = case.truth.nearest(case.points[truth])
        far = np.zeros_like(truth)
        far[np.flatnonzero(truth)[in_dist > FAR * case.sigma]] = True
        n_del = int(deleted.sum())
        row["precision"] = _ratio(int((deleted & truth).sum()), n_del) if truth.any() else None
        row["recall"] = _ratio(int((deleted & truth).sum()), int(truth.sum()))
        row["recall_far"] = _ratio(int((deleted & far).sum()), int(far.sum()))
        surface_deleted = _ratio(int((deleted & ~truth).sum()), int((~truth).sum()))
        row["surface_deleted_pct"] = None if surface_deleted is None else 100 * surface_deleted

    # Near creases: the share of the input there deleted, the output's distance and normals
    # (PCA on the output).
    crease = case.truth.crease_distance(pts)
    row["crease_normal_error"] = row["crease_points"] = row["crease_mean"] = None
    row["crease_deleted_pct"] = None
    if crease is not None and deleted is not None:
        surface = ~case.is_outlier
        near = np.zeros(len(case.points), dtype=bool)
        to_crease = case.truth.crease_distance(case.points[surface])
        assert to_crease is not None  # the truth has creases (crease is not None)
        near[surface] = to_crease <= FAR * case.sigma
        if near.any():
            row["crease_deleted_pct"] = 100.0 * float(deleted[near].mean())
            source = np.arange(len(pts)) if out.kept_index is None else out.kept_index
            became = near[source]
            if became.any():
                row["crease_mean"] = float(dist[became].mean())
    if crease is not None and len(pts) >= PCA_K:
        band = crease <= CREASE_BAND * case.sigma
        row["crease_points"] = int(band.sum())
        if band.any():
            est = pca_normals(pts)[band]
            row["crease_normal_error"] = float(angle_deg(est, true_normal[band]).mean())
    row["own_normal_error"] = None
    if out.normals is not None and len(pts):
        near = dist <= FAR * case.sigma
        if near.any():
            own = np.asarray(out.normals, dtype=np.float64)[near]
            row["own_normal_error"] = float(angle_deg(own, true_normal[near]).mean())
    return row
