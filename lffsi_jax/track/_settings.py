"""Settings of particle location (detection, refinement, ghost culling) as one frozen pytree:
values that fix shapes or loop counts static, float values traced (a new value does not
recompile)."""

from __future__ import annotations

import equinox as eqx
import jax.numpy as jnp
import numpy as np
from jaxtyping import ArrayLike, Float, Int

from lffsi_jax.flow._mart_settings import check, f32

OWNER = "locate settings"
COVARIANCES = ("views", "noise", "sandwich", "cr3", "neighbours")
SEARCH_MM, SEARCH_SAMPLES = 3.0, 0
CLUSTER = 1
MERGED = 1.5  # the tracking driver's merged-particle cull: midway between one and two particles
SPLIT = False  # the tracking driver drops the fits the cull flags (True: splits them)
SIGMA_RANGE = (0.4, 2.5)  # fitted image σ stays within these multiples of sigma_px


class LocateSettings(eqx.Module):
    """Settings of :func:`~lffsi_jax.track.locate_particles`.

    threshold: detection threshold on the MART volume, a fraction of its maximum, in (0, 1).
    sigma_px: initial particle-image σ, view pixels (lenslets), > 0.
    support: a view supports a particle when the measured light at its projected pixel, minus
        the rendering of all other particles, is at least this fraction of the particle's fitted
        peak, in (0, 1].
    min_light: ... and at least this fraction of that view's maximum, in [0, 1) (noise floor);
        a particle whose fitted peak is below this fraction of the brightest view is invalid.
    min_separation_vox: two detected maxima lie more than this many voxels apart per axis
        (maximum filter of ``2 m + 1`` voxels), ≥ 1 (static).
    radius: half-size of the fitted patch per view around the projected particle, px (static).
    iterations: most Levenberg–Marquardt steps per particle and sweep (static).
    sweeps: fits of every particle against the views minus all other particles, ≥ 1 (traced:
        a new count does not recompile).
    min_views: ghost culling: a particle needs support in at least this many views (static;
        0: half the views, rounded up).
    pixel_area: the model integrates each particle image over the view pixel (True: views
        decoded from raw frames, where a view pixel is one lenslet's light) instead of sampling
        it at the pixel centre (False: point-sampled views such as ``flow.particle_views``);
        static.
    search_mm: half-range of the depth search along each particle's centre-view line of sight
        before the fit (``_search.py``), mm, > 0 (traced).
    search_samples: samples of that search, coarse and again fine (static; 0: no search, the
        fit starts at the given positions).
    cluster: most particles fitted jointly in one cluster of overlapping ones (``_joint.py``)
        in the sweeps after the depth search, their covariance the cluster's joint one
        (static; 1: every particle alone, colour-group sweeps only).
    cluster_px: two particles overlap (join a cluster) when their images lie within this many
        view px per axis in some view, ≥ 0 (traced; default ``2 × radius``: their patches
        overlap; 0: no clusters).
    covariance: the per-particle covariance (``_covariance.py``, ``_neighbours.py``), static:
        ``"views"`` (cluster-robust over the views, CR1, × the fit's reduced χ² where above 1),
        ``"sandwich"`` (CR1 alone: model mismatch independent between views), ``"cr3"`` (the
        leverage-corrected jackknife over views), ``"noise"`` (``(JᵀJ)⁻¹ s²``, pixel noise
        only) or ``"neighbours"`` (pixel noise plus the light of unmodelled particles, coherent
        across the views, its level from the fit's residual).
    max_intensity_ratio: merged-particle cull of the tracking driver (``shake_frame``): a fit
        whose intensity exceeds this × the median of its frame's kept particles is dropped
        (two overlapping particles fitted as one carry twice the light, at an in-between
        depth; 1.5: midway between one and two), ≥ 0 (traced; 0: off, the default here;
        ``tracking_settings`` and ``[tracking]`` default to ``MERGED`` = 1.5).
    split: a fit that cull flags becomes two particles when a joint fit of two halves passes
        an F-test against it and both halves look like one particle (``_split.py``); else it
        is dropped (static; False, the default here, in ``tracking_settings`` (``SPLIT``) and
        ``[tracking]``: always dropped).
    """

    threshold: Float[ArrayLike, ""]
    sigma_px: Float[ArrayLike, ""]
    support: Float[ArrayLike, ""]
    min_light: Float[ArrayLike, ""]
    sweeps: Int[ArrayLike, ""]
    search_mm: Float[ArrayLike, ""]
    cluster_px: Float[ArrayLike, ""]
    max_intensity_ratio: Float[ArrayLike, ""]
    min_separation_vox: int = eqx.field(static=True)
    radius: int = eqx.field(static=True)
    iterations: int = eqx.field(static=True)
    min_views: int = eqx.field(static=True)
    pixel_area: bool = eqx.field(static=True)
    covariance: str = eqx.field(static=True)
    search_samples: int = eqx.field(static=True)
    cluster: int = eqx.field(static=True)
    split: bool = eqx.field(static=True)

    def __init__(
        self,
        *,
        threshold=0.1,
        sigma_px=0.7,
        support=0.3,
        min_light=0.02,
        min_separation_vox: int = 2,
        radius: int = 3,
        iterations: int = 20,
        sweeps=8,
        min_views: int = 0,
        pixel_area: bool = False,
        covariance: str = "views",
        search_mm=SEARCH_MM,
        search_samples: int = SEARCH_SAMPLES,
        cluster: int = CLUSTER,
        cluster_px=None,
        max_intensity_ratio=0.0,
        split: bool = False,
    ):
        check("threshold", threshold, lambda v: 0 < v < 1, "in (0, 1)", OWNER)
        check("sigma_px", sigma_px, lambda v: v > 0, "> 0 lenslets", OWNER)
        check("support", support, lambda v: 0 < v <= 1, "in (0, 1]", OWNER)
        check("min_light", min_light, lambda v: 0 <= v < 1, "in [0, 1)", OWNER)
        check("search_mm", search_mm, lambda v: v > 0, "> 0 mm", OWNER)
        check("sweeps", sweeps, lambda v: v >= 1 and v == int(v), "an integer ≥ 1", OWNER)
        ints = (
            ("min_separation_vox", min_separation_vox, 1),
            ("radius", radius, 1),
            ("iterations", iterations, 1),
            ("min_views", min_views, 0),
            ("search_samples", search_samples, 0),
            ("cluster", cluster, 1),
        )
        for name, n, lo in ints:
            if int(n) != n or n < lo:
                raise ValueError(f"{OWNER}: {name} must be an integer ≥ {lo}, got {n}")
        self.threshold, self.sigma_px = f32(threshold), f32(sigma_px)
        self.support, self.min_light = f32(support), f32(min_light)
        self.min_separation_vox, self.radius = int(min_separation_vox), int(radius)
        self.sweeps = jnp.asarray(sweeps, jnp.int32).reshape(())
        self.iterations, self.min_views = int(iterations), int(min_views)
        self.search_mm, self.search_samples = f32(search_mm), int(search_samples)
        self.cluster = int(cluster)
        cluster_px = 2.0 * self.radius if cluster_px is None else cluster_px
        check("cluster_px", cluster_px, lambda v: v >= 0, "≥ 0 view px", OWNER)
        self.cluster_px = f32(cluster_px)
        check("max_intensity_ratio", max_intensity_ratio, lambda v: v >= 0, "≥ 0 (0: off)", OWNER)
        self.max_intensity_ratio = f32(max_intensity_ratio)
        if not isinstance(pixel_area, (bool, np.bool_)):
            raise ValueError(f"{OWNER}: pixel_area must be True or False, got {pixel_area!r}")
        self.pixel_area = bool(pixel_area)
        if not isinstance(split, (bool, np.bool_)):
            raise ValueError(f"{OWNER}: split must be True or False, got {split!r}")
        self.split = bool(split)
        if covariance not in COVARIANCES:
            raise ValueError(
                f"{OWNER}: covariance must be one of {COVARIANCES}, got {covariance!r}"
            )
        self.covariance = covariance

    def sigma_bounds(self) -> tuple:
        """Lower and upper bound of a fitted image σ, view px (``SIGMA_RANGE`` × ``sigma_px``)."""
        return SIGMA_RANGE[0] * self.sigma_px, SIGMA_RANGE[1] * self.sigma_px

    def views_needed(self, n_views: int) -> int:
        """``min_views``, or (0) the default: half the views, rounded up."""
        return self.min_views if self.min_views > 0 else -(-n_views // 2)
