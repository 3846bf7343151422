"""Parameters of the denoiser: one pydantic model tree for the library, CLI and service.

Every length is optional. Left unset (``None``) it is derived from the cloud itself — from the
median nearest-neighbour spacing ``s̄`` and, for the neighbourhood sizes, from the estimated
noise level — so a scan in millimetres and the same scan in metres get the same result, scaled.
:func:`core.defaults.resolve_params` fills every ``None`` with an absolute value; the resolved
tree is what the library reports back (:attr:`core.pipeline.Result.params`).

The paper's literal settings (k = 12 neighbours, ``size`` = 6, hard mapping, one pass) are
:meth:`DenoiseParams.paper`.
"""

from __future__ import annotations

import json
import math
from typing import Annotated, Literal, Self

from pydantic import BaseModel, ConfigDict, Field, JsonValue, field_validator, model_validator
from pydantic_core import InitErrorDetails, PydanticCustomError, ValidationError

#: Largest ``user_data`` accepted, in bytes of compact JSON.
USER_DATA_MAX_BYTES = 4096

#: A PLY property name: one token of printable ASCII.
PlyName = Annotated[str, Field(pattern=r"^[!-~]+$", max_length=64)]


#: Fewest neighbours (the point included) of k, k_max and residual_k: the residual test
#: judges a point against a plane through at least three others, and with k = 3 it found no
#: surface anywhere and deleted every point.
MIN_K = 4
#: Fewest neighbours (the point included) a given k or residual_k may leave the residual
#: test. Clean 5,000-point clouds (0.5 % noise) lost 28-30 % of their points to it at k = 4
#: (a sphere, a cube; a torus with 10 % outliers 78 %), 0.2-9.2 % at 5-6, 0.2-1.0 % at 8,
#: and 0.2-0.8 % at the automatic k; without the test such a k is the user's choice.
RESIDUAL_MIN_K = 8


class _Model(BaseModel):
    # strict: a JSON `true` or "1.5" is not a number (lax mode read them as 1.0 and 1.5)
    model_config = ConfigDict(extra="forbid", frozen=True, allow_inf_nan=False, strict=True)


class LargeScaleParams(_Model):
    """Stage 1: radius-count outlier deletion + improved fuzzy c-means (paper Sec. 3.1)."""

    enabled: bool = Field(True, description="Run stage 1 (large-scale noise).")
    radius: float | None = Field(
        None,
        gt=0,
        description="Absolute radius r of the neighbour sphere, in the cloud's units. "
        "Unset: max(radius_factor · s̄, noise_radius_factor · σ̂, ρ12) with s̄ the median "
        "nearest-neighbour spacing, σ̂ the estimated noise level and ρ12 the median distance "
        "to the 12th nearest neighbour.",
    )
    radius_factor: float = Field(
        2.5,
        ge=1e-3,
        le=50,
        description="r as a multiple of the median spacing s̄ (when radius unset).",
    )
    adaptive_radius: bool = Field(
        True,
        description="Where a point's neighbourhood is flat, widen its sphere to at least "
        "radius_factor local spacings (the median nearest-neighbour distance of its 8 nearest "
        "neighbours) and to r · local spacing / s̄, so sparsely sampled parts of a scan (far "
        "from a stereo or ToF sensor, a sparser object beside a dense one) are not taken for "
        "outliers (see also local_min_neighbors). false: one radius r for every point, as in "
        "the paper.",
    )
    noise_radius_factor: float = Field(
        3.0,
        ge=0,
        le=20,
        description="Lower bound of r as a multiple of the estimated noise level σ̂, so the "
        "sphere spans the noisy band (0 disables; when radius unset).",
    )
    min_neighbors: int | None = Field(
        None,
        ge=1,
        le=10_000,
        description="The paper's `size`: a point with fewer neighbours (other than itself) "
        "inside the sphere is deleted as an outlier. Unset: max(2, ⌊min_neighbors_fraction · "
        "median ball count⌋), lowered on sparse flat parts (local_min_neighbors).",
    )
    min_neighbors_fraction: float = Field(
        0.25,
        gt=0,
        le=1,
        description="min_neighbors as a fraction of the median neighbour count (when unset).",
    )
    local_min_neighbors: bool = Field(
        True,
        description="Where min_neighbors is unset and adaptive_radius on, a point on a flat "
        "neighbourhood needs only ⌊min_neighbors_fraction · the median count of the flat "
        "points round it⌋ (at least 2) where that is fewer: a sparse part of a scan is judged "
        "against its own surface, not against a median count that a denser part raised. A "
        "min_neighbors given is exact (resolved: false). false: one threshold for all.",
    )
    residual_threshold: float | None = Field(
        3.0,
        ge=0.5,
        le=100,
        description="After denoising, also delete points whose offset from the plane through "
        "their neighbours' denoised positions exceeds this multiple of the robust spread σ̂ of "
        "those offsets around the point (1-4 times their cloud-wide spread; catches outliers "
        "near the surface that the count test misses). "
        "null disables; needs the large-scale stage enabled.",
    )
    clusters: int = Field(2, ge=1, le=4, description="Number C of fuzzy clusters per sphere.")
    fuzziness: float = Field(
        2.0, gt=1, le=5, description="Fuzzifier m of Eq. (1); the paper uses 2."
    )
    gamma: float = Field(
        1.0,
        ge=0,
        le=3,
        description="Exponent of the improved-FCM distance d·(d/ρ)^γ (Liu et al. 2005); "
        "0 gives standard FCM.",
    )
    mapping: Literal["soft", "hard"] = Field(
        "soft",
        description="How a point becomes its cluster centre: 'soft' = centres weighted by "
        "the point's memberships u^m; 'hard' = centre of its highest-membership cluster "
        "(the paper's literal reading).",
    )
    move: Literal["normal", "free"] = Field(
        "normal",
        description="'normal': a point moves only along its sphere's PCA normal, by the normal "
        "part of the way to its cluster centre (noise lies across the surface; a tangential "
        "move only resamples it, and shifts even a perfect plane), corrected by a quadric fit "
        "where the surface curves within the sphere beyond the noise (a centre lies inside a "
        "curved patch, which shrank thin poles), and less or not at all where that quadric "
        "leaves offsets of several noise widths (a junction far sharper than the noise, such "
        "as a thin pole's foot: the centres lie between the surfaces); 'free': the point "
        "becomes the centre itself (the paper's literal reading).",
    )
    max_iterations: int = Field(30, ge=1, le=500, description="FCM iteration cap.")
    tolerance: float = Field(
        1e-2,
        ge=1e-6,
        le=0.1,
        description="FCM stops when no centre moves more than tolerance · r (1e-3 takes "
        "2.6 times the iterations for final positions within 0.02 σ̂ at the median).",
    )


class SmallScaleParams(_Model):
    """Stage 2: normals/curvature, joint-domain mean shift, clustering, trilateral filter."""

    enabled: bool = Field(True, description="Run stage 2 (small-scale noise).")
    k: int | None = Field(
        None,
        ge=MIN_K,
        le=256,
        description="Nearest neighbours (including the point) for PCA normals and "
        "curvature (Eq. 2-4), the mean shift and the filter. The paper uses 12. Unset: a "
        "plane fit's, which grows with the estimated noise level between 24 and k_max (a "
        "12-point plane fit barely smooths noise of one spacing or more; see "
        "bench/quality.py); but 120 (at most k_max) with trilateral_order 2 where that "
        "order is unset or 2, the noise is at least half the spacing and fewer than a "
        "quarter of the 120-neighbourhoods hold a second sheet (scale.facing): a quadric "
        "fitted over that many neighbours averages the noise without cutting the curvature "
        "(bench.quality: up to 36 % lower mean error on the synthetic shapes, none worse).",
    )
    k_max: int = Field(
        128,
        ge=MIN_K,
        le=256,
        description="Upper bound of the automatic k (64 until 2026-12: at 2 % noise the "
        "automatic k wants 79-93, and granting it lowered the mean error on bench.quality's "
        "2 %-noise shapes by 6-31 %; see also bench.sampled).",
    )
    spatial_bandwidth: float | None = Field(
        None,
        gt=0,
        description="Spatial window h_s of the mean shift (absolute). Unset: "
        "spatial_bandwidth_factor · (distance to the k-th neighbour, median).",
    )
    spatial_bandwidth_factor: float = Field(
        1.0, ge=1e-3, le=10, description="h_s as a multiple of the median k-neighbour radius."
    )
    normal_bandwidth: float = Field(
        0.5,
        ge=1e-3,
        le=2,
        description="Range bandwidth h_n for normals, in units of the sign-free normal "
        "distance sqrt(2 - 2|a·b|) (0 = parallel, sqrt 2 = perpendicular).",
    )
    curvature_bandwidth: float | None = Field(
        None,
        ge=1e-6,
        le=1,
        description="Range bandwidth h_κ for surface variation. Unset: max(2·std κ, 0.02).",
    )
    typical_curvature: float | None = Field(
        None,
        ge=0,
        le=1,
        description="Surface variation of a typical mode: the segmentation treats modes more "
        "curved than this by 0.35 h_κ as lying on a crease. Unset: the median κ of the "
        "first pass.",
    )
    kernel: Literal["gaussian", "epanechnikov"] = Field(
        "gaussian", description="Shape of the mean-shift range kernel (Eq. 6)."
    )
    max_iterations: int = Field(
        10,
        ge=1,
        le=200,
        description="Mean-shift iteration cap (20 gives the same result on "
        "the benchmark shapes, at up to twice the time).",
    )
    tolerance: float = Field(
        1e-2,
        ge=1e-6,
        le=0.5,
        description="Mean shift stops when a mode moves less than tolerance "
        "bandwidths in position, normal and curvature alike (1e-3 costs a quarter more "
        "for mode normals within 0.1° on average).",
    )
    sigma_spatial: float | None = Field(
        None, gt=0, description="σ1 of the trilateral filter (Eq. 8), absolute. Unset: h_s / 2."
    )
    sigma_offset: float | None = Field(
        None,
        gt=0,
        description="σ2: offset-along-normal kernel width, absolute. Unset: twice the "
        "median over points of the std of the offsets.",
    )
    sigma_curvature: float | None = Field(
        None, ge=1e-6, le=1, description="σ3: curvature-difference kernel. Unset: max(std κ, 0.01)."
    )
    trilateral_order: int | None = Field(
        None,
        ge=1,
        le=2,
        description="How the trilateral filter moves a point along its normal: 1, by the "
        "weighted mean of its neighbours' offsets (Eq. 8); 2, by that mean corrected towards "
        "a quadric fitted with the same weights, as far as the fit shows curvature above the "
        "noise (core.trilateral). Unset: 2 where the automatic k fits quadrics (see k); else 2 "
        "when the cloud is sparse for its curvature (the median evidence z² for a quadric "
        "over a plane in the PCA neighbourhoods of stage 1's output is at least 1), else 1. "
        "Order 2 keeps sparse clouds of curved shapes from shrinking (bench.sampled, raw "
        "range scans in bench.quality) but over a plane fit's k adds noise on dense or flat "
        "ones, which the rule leaves at 1.",
    )
    residual_k: int | None = Field(
        None,
        ge=MIN_K,
        le=256,
        description="Residual test (large_scale.residual_threshold): how many of the k nearest "
        "neighbours define the plane each point is judged against (itself included). Unset: "
        "the k of a plane fit (24 growing with the noise, see k), at most k. The output "
        "normals use the same neighbourhoods.",
    )
    support_radius: float | None = Field(
        None,
        gt=0,
        description="Residual test (large_scale.residual_threshold): only points whose "
        "residual_k-th neighbour after stage 1 lies within this distance (absolute), or whose "
        "neighbourhood is flat, define the surface the test measures offsets from; a point "
        "with too few such neighbours has no surface near it and is deleted. A clump of stray "
        "points is sparser than the surface and not flat, so it cannot vouch for itself. "
        "Unset: 1.5 · (distance to the residual_k-th neighbour, median), which keeps the edge "
        "of a sheet (about 1.4 times as far) and sparse flat parts of a scan.",
    )
    min_segment_size: int = Field(
        5, ge=1, le=10_000, description="Segments smaller than this merge into a neighbour."
    )
    passes: int | None = Field(
        None,
        ge=1,
        le=5,
        description="Repetitions of stage 2 on its own output (Step 5); the paper runs one. "
        "Unset: 1, 2 from a noise level of half the spacing, 3 from 1.4 spacings (each pass "
        "removes much of the noise left on such clouds, while on a fine real scan a second "
        "pass only wears away detail; see bench/quality.py); one more where the filter fits "
        "quadrics over 120 neighbours and fewer than 3 % of them hold a second sheet "
        "(scale.facing): on shapes that smooth it removes noise the quadric passes leave, "
        "while on detailed ones it wears detail away (bench/sampled.py).",
    )


class OutputParams(_Model):
    """What the written PLY contains."""

    removed: Literal["drop", "keep"] = Field(
        "drop",
        description="'drop' deletes outliers and invalid points; 'keep' returns every input "
        "point (removed ones unmoved) with `label` marking them.",
    )
    normals: bool = Field(
        True,
        description="Write the normals, consistently oriented (neighbours agree, each "
        "connected part outwards: towards the scanner on a single-view scan): into the "
        "input's own normal "
        "properties when it has them (nx…, normal_x…, NX…), else as `normal_names`.",
    )
    viewpoint: tuple[float, float, float] | None = Field(
        None,
        strict=False,  # a JSON array or a Python list of three numbers
        description="Orient the output normals towards this point (the sensor's position, "
        "in the cloud's units), as a single-view scan needs: the rule without it (each "
        "connected part outwards) can get a scene backwards. Unset: the sensor position the "
        "scan records (a PCD's VIEWPOINT, when outside the cloud's bounding box), else "
        "outwards.",
    )
    segments: bool = Field(True, description="Add the segment id of each kept point.")
    label_name: PlyName = Field(
        "scalar_label",
        description="Vertex property for the label (0 kept, 1 outlier, 2 invalid). The "
        "`scalar_` prefix makes CloudCompare import it as a scalar field.",
    )
    reason_name: PlyName = Field(
        "scalar_reason",
        description="Vertex property for the removal reason (0 none, 1 count test, "
        "2 residual test, 3 invalid).",
    )
    segment_name: PlyName = Field(
        "scalar_segment", description="Vertex property for the segment id."
    )
    source_index_name: PlyName = Field(
        "scalar_source_index",
        description="Vertex property for each output point's index in the input.",
    )
    normal_names: tuple[PlyName, PlyName, PlyName] | None = Field(
        None,
        strict=False,  # a JSON array or a Python list of three names
        description="Vertex properties for the normals. Unset: the input's own normal "
        "properties if it has them (updated, since the points moved), else nx, ny, nz.",
    )
    on_clash: Literal["rename", "error"] = Field(
        "rename",
        description="When an added property's name is already an input property: 'rename' "
        "writes it as <name>_1 (_2 …; the names written are reported), 'error' refuses the "
        "job. Input properties are never overwritten.",
    )
    encoding: Literal["same", "ascii", "binary_little_endian", "binary_big_endian"] = Field(
        "same", description="PLY encoding of the output; 'same' = the input's."
    )
    format: Literal["same", "ply", "las", "laz", "pcd", "xyz"] = Field(
        "same",
        description="File format of the output; 'same' = the input's (an E57 input, read "
        "only, gives PLY).",
    )
    las_noise_class: int = Field(
        7,
        ge=0,
        le=255,
        description="LAS/LAZ output: ASPRS classification of the removed points kept "
        "(removed='keep'); 7 low noise, 18 high noise (point formats 6+). Kept points keep "
        "their own.",
    )

    @model_validator(mode="after")
    def _distinct_names(self) -> Self:
        """The properties added are named apart: checked here, with the parameters, so a
        job naming two alike is refused when submitted (it was accepted and failed in its
        worker). Whether the default normal names meet a name depends on the scan, and is
        checked when the output is built."""
        names = [self.label_name, self.reason_name, self.source_index_name]
        names += [self.segment_name] if self.segments else []
        names += list(self.normal_names) if self.normals and self.normal_names else []
        twice = sorted({name for name in names if names.count(name) > 1})
        if twice:
            raise ValueError(f"the added properties need distinct names; {twice} named twice")
        if self.viewpoint is not None and not all(math.isfinite(v) for v in self.viewpoint):
            raise ValueError(f"viewpoint must be three finite numbers, got {self.viewpoint}")
        return self


class DenoiseParams(_Model):
    """All parameters of :func:`core.denoise`. Every field is optional."""

    large_scale: LargeScaleParams = Field(default_factory=LargeScaleParams)
    small_scale: SmallScaleParams = Field(default_factory=SmallScaleParams)
    output: OutputParams = Field(default_factory=OutputParams)
    noise_regimes: bool = Field(
        True,
        description="Where a part of the scan is far noisier than the rest (its median noise "
        "level at least five times the rest's, over at least 2 % of the points and 2,000 "
        "of them), denoise each part of like noise as a cloud of its own, with parameters "
        "derived from its own noise level; the result's counts give the number of parts "
        "(noise_regimes) and its parameters are those of the largest part. Unset lengths "
        "follow each part; lengths given apply to every part. A tiled run keeps the whole "
        "cloud's parameters everywhere.",
    )
    user_data: dict[str, JsonValue] | None = Field(
        None,
        description="A small JSON object of the caller's (e.g. a station id), echoed unchanged "
        f"in the resolved parameters and in the output's comments; at most {USER_DATA_MAX_BYTES} "
        "bytes as compact JSON.",
        examples=[{"station": "line-3", "operator": 17}],
    )

    @model_validator(mode="after")
    def _enough_for_the_residual_test(self) -> Self:
        """A k or residual_k given below ``RESIDUAL_MIN_K`` while the residual test runs is
        refused, naming the field (it would delete a large share of any cloud). Resolved
        parameters are not checked: the automatic k of a cloud of a few points is smaller."""
        if isinstance(self, ResolvedParams):
            return self
        if not self.large_scale.enabled or self.large_scale.residual_threshold is None:
            return self
        for name in ("k", "residual_k"):
            value = getattr(self.small_scale, name)
            if value is not None and value < RESIDUAL_MIN_K:
                message = (
                    f"small_scale.{name} = {value} leaves the residual test "
                    "(large_scale.residual_threshold) too few neighbours: it needs at least "
                    f"{RESIDUAL_MIN_K} (at 4 it deleted 28-78 % of clean test clouds); give "
                    f"{RESIDUAL_MIN_K} or more, or turn the test off (residual_threshold: null)"
                )
                error = PydanticCustomError("value_error", message)
                line = InitErrorDetails(type=error, loc=("small_scale", name), input=value)
                raise ValidationError.from_exception_data(type(self).__name__, [line])
        return self

    @field_validator("user_data")
    @classmethod
    def _bounded(cls, value: dict[str, JsonValue] | None) -> dict[str, JsonValue] | None:
        if value is not None:
            size = len(json.dumps(value, separators=(",", ":")).encode("utf-8"))
            if size > USER_DATA_MAX_BYTES:
                raise ValueError(
                    f"user_data is {size} bytes as compact JSON; at most {USER_DATA_MAX_BYTES}"
                )
        return value

    @classmethod
    def paper(cls) -> DenoiseParams:
        """The settings of Ni, Gu & Wang (2014) taken literally.

        k = 12 neighbours, ``size`` = 6, hard mapping to the cluster centre itself,
        standard-width windows, no noise-adaptive growth, no residual test and Eq. (8)'s
        first-order filter.
        """
        return cls(
            large_scale=LargeScaleParams(
                min_neighbors=6,
                mapping="hard",
                move="free",
                adaptive_radius=False,
                noise_radius_factor=0,
                residual_threshold=None,
            ),
            small_scale=SmallScaleParams(k=12, passes=1, trilateral_order=1),
            noise_regimes=False,
        )


class Scale(_Model):
    """Scale measures of one cloud, from which the defaults are derived."""

    spacing: float = Field(description="Median nearest-neighbour distance s̄ (cloud units).")
    noise: float = Field(description="Estimated noise level σ̂ along the normal (cloud units).")
    facing: float | None = Field(
        0.0,
        description="Share of the sampled 120-neighbourhoods that hold a second sheet (the far "
        "side of a thin wall, or a surface curved more than the noise across them); stray "
        "points' own neighbourhoods are left out. null where not measured (noise below half "
        "the spacing, where stage 2 fits planes whatever it is); null given with more noise "
        "keeps plane fits too.",
    )
    radius12: float | None = Field(
        None,
        description="Median distance to the 12th nearest other point (cloud units): with the "
        "spacing, how the cloud is sampled (2 s̄ on a square raster, about 4 s̄ where the points "
        "lie at random). null where not measured.",
    )


class ResolvedParams(DenoiseParams):
    """:class:`DenoiseParams` with every length and count filled in (absolute values)."""

    scale: Scale
