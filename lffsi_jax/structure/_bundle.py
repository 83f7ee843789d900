"""Disparity bundling (paper §4.1.1): per-window disparities → RANSAC-filtered bundles
(s, t, u, v) → inverse-DLFC triangulation → point cloud.

``reconstruct`` is the whole chain for one frame's perspective views; ``bundle_points`` the
part after the correlation (RANSAC and triangulation), vmapped over windows.
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import ArrayLike, Bool, Float, PRNGKeyArray

from lffsi_jax._types import FloatLike
from lffsi_jax.calib import DLFC, triangulate
from lffsi_jax.correlate import window_grid
from lffsi_jax.structure._disparity import Disparities, measure_disparities
from lffsi_jax.structure._icgn import icgn_refine
from lffsi_jax.structure._outliers import plane_outlier_test
from lffsi_jax.structure._pointcloud import PointCloud
from lffsi_jax.structure._ransac import ransac_slope


def _f32(x):
    return jnp.asarray(x, jnp.float32)


def _traced(default: FloatLike):
    """A float setting held as a float32 array leaf: changing it does not recompile."""
    return eqx.field(default=default, converter=_f32)


def _switch(default: bool):
    """A bool setting held as a bool array leaf: on and off share one compilation."""
    return eqx.field(default=default, converter=lambda x: jnp.asarray(x, bool))


class BundleConfig(eqx.Module):
    """Settings of the surface reconstruction (the object is the config). Ints, strings and
    tuples (shapes, loop counts, choices) are static; the float thresholds (and ``unbias``) are
    float32 (bool) array leaves, so ``reconstruct`` with another threshold reuses its
    compilation.

    windows, overlaps: correlation passes, view px, each an int (square) or (rows, cols)
        (paper: (64, 32, 32), (32, 16, 16) on 942×628 views; half that on native 471×313
        views; ``surface_settings``: w rows × 2w columns on half-pitch hexagonal views).
    snr_threshold: minimum peak ratio of a disparity (paper: 4).
    snr_exclusion: half-width of the main-peak box for the peak ratio, px (≈ speckle radius).
    ransac_threshold: inlier distance from the line through the origin, microlens units (0.2).
    n_hypotheses: RANSAC hypotheses per window. min_inliers: fewest inlier views.
    min_inlier_fraction: the bundle's final check, RANSAC inliers / views that passed the SNR
        filter (0 … 1).
    icgn: refine every disparity by IC-GN (``_icgn``) before the RANSAC.
    icgn_iterations: IC-GN iteration cap.
    icgn_shape: IC-GN subset shape function, ``"affine"`` or ``"translation"``.
    resample_s: view samples per lenslet along s.
    aspect: lattice row spacing / pitch (1 rectangular, √3/2 hexagonal): t is counted in rows,
        so Δt·aspect is the disparity in microlens units, proportional to v like Δs to u.
    batch_size: views per chunk (memory).
    focal_resolution: see ``calib.triangulate`` (σ_z term near the focal plane), lenslets.
    unbias: divide the window-overlap factor out of the peak fits (``measure_disparities``);
        traced, so both settings share one program.
    min_texture: the smallest window texture (``Disparities.texture``: smallest structure-tensor
        eigenvalue of the reference window relative to the frame's mean, ~1 typical); windows
        below are dropped (0 disables).
    outlier_threshold, outlier_eps: outlier test of each point's depth against the plane through
        its neighbours in the surrounding 5×5 windows (``plane_outlier_test``), after the other
        checks; ``outlier_eps``: the depth noise level, mm; threshold <= 0 disables.
    locate: where a window's bundle is located, ``"centroid"`` (its information centroid) or
        ``"centre"`` (``measure_disparities``); with ``icgn`` always the centre, where the
        IC-GN subset measures.
    sweep: start the first pass from a sweep of the disparity slope over all views
        (``measure_disparities(uv=)``), for disparities beyond a quarter of the first window
        (off by default; RESULTS.md, "Far plates on hexagonal cameras").
    final_predictor: how the final pass moves each view, ``"field"`` (the predictor field
        interpolated between the windows) or ``"affine"`` (each window by its own affine
        predictor; ``measure_disparities(predictor=)``); None: ``"affine"`` on every lattice
        (RESULTS.md, "Hexagonal surfaces, fifth pass"; on rectangular views since "Rect 0°
        plates": the field carried the wrong predictors of textureless windows into their
        textured neighbours).
    view_box: ((r0, r1), (c0, c1)) the view pixels whose sampling footprint lies on the sensor
        in every view (``surface_settings``: ``_coverage.view_box``); outside it the views are
        held constant and the final pass treats it as outside (``measure_disparities(box=)``);
        None: the whole view.
    """

    windows: tuple = (32, 16, 16)
    overlaps: tuple = (16, 8, 8)
    snr_threshold: Float[ArrayLike, ""] = _traced(4.0)
    snr_exclusion: int = 4
    ransac_threshold: Float[ArrayLike, ""] = _traced(0.2)
    n_hypotheses: int = 32
    min_inliers: int = 8
    min_inlier_fraction: Float[ArrayLike, ""] = _traced(0.5)
    icgn: bool = False
    icgn_iterations: int = 20
    icgn_shape: str = "affine"
    resample_s: int = 1
    aspect: Float[ArrayLike, ""] = _traced(1.0)
    batch_size: int | None = None
    focal_resolution: Float[ArrayLike, ""] = _traced(0.5)
    unbias: Bool[ArrayLike, ""] = _switch(True)
    min_texture: Float[ArrayLike, ""] = _traced(0.1)
    outlier_threshold: Float[ArrayLike, ""] = _traced(2.0)
    outlier_eps: Float[ArrayLike, ""] = _traced(0.02)
    locate: str = "centroid"
    sweep: bool = False
    final_predictor: str | None = None
    view_box: tuple | None = None


def bundle_points(
    dis: Disparities,
    uv: Float[ArrayLike, "K 2"],
    dlfc: DLFC,
    key: PRNGKeyArray,
    config: BundleConfig | None = None,
) -> PointCloud:
    """RANSAC line d = m·(u, v) per window, then triangulate the inlier bundle plus the
    reference position (u = v = 0) with the inverse DLFC.

    ``uv``: the K non-reference perspectives, px (the aperture displacement is proportional
    to (u, v), so the inlier distances in microlens units do not depend on its scale).
    """
    config = BundleConfig() if config is None else config
    n, k = dis.valid.shape
    if uv.shape != (k, 2):
        raise ValueError(f"uv must be ({k}, 2) to match the disparities, got {uv.shape}")
    b = jnp.asarray(uv, jnp.float32)
    good = dis.valid & (dis.snr >= config.snr_threshold) & jnp.all(jnp.isfinite(dis.disparity), -1)
    scale = jnp.asarray([1.0, config.aspect], jnp.float32)
    fit = jax.vmap(
        lambda d, v, kk: ransac_slope(
            d * scale[None, :],
            b,
            v,
            kk,
            threshold=config.ransac_threshold,
            n_hypotheses=config.n_hypotheses,
            min_inliers=config.min_inliers,
        )
    )(dis.disparity, good, jax.random.split(key, n))
    st_views = dis.st[:, None, :] + jnp.where(fit.inliers[..., None], dis.disparity, 0.0)
    st_all = jnp.concatenate([dis.st[:, None, :], st_views], axis=1)
    valid_all = jnp.concatenate([jnp.ones((n, 1), bool), fit.inliers], axis=1)
    uv_all = jnp.concatenate([jnp.zeros((1, 2), jnp.float32), b], axis=0)
    tri = triangulate(dlfc, st_all, uv_all, valid_all, focal_resolution=config.focal_resolution)
    ok = (
        fit.ok
        & (fit.fraction >= config.min_inlier_fraction)
        & tri.converged
        & jnp.all(jnp.isfinite(tri.xyz), -1)
        & jnp.isfinite(tri.rms)
        & (dis.texture >= config.min_texture)
    )
    outlier, _ = plane_outlier_test(
        tri.xyz, ok, tuple(dis.counts), eps=config.outlier_eps, threshold=config.outlier_threshold
    )
    ok = ok & ~(outlier & (config.outlier_threshold > 0))
    med_snr = jnp.nanmedian(jnp.where(fit.inliers, dis.snr, jnp.nan), axis=1)
    w_snr = jnp.clip(1.0 - config.snr_threshold / jnp.where(med_snr > 0, med_snr, 1.0), 0.0, 1.0)
    w_snr = jnp.where(jnp.isnan(med_snr), 0.0, w_snr)  # inf: no second peak at all, weight 1
    conf = jnp.where(ok, fit.fraction * w_snr, 0.0)
    xyz = jnp.where(ok[:, None], tri.xyz.astype(jnp.float32), jnp.nan)
    return PointCloud(
        xyz,
        tri.rms.astype(jnp.float32),
        conf,
        tri.sigma.astype(jnp.float32),
        ok,
        dis.st,
        fit.slope,
        fit.fraction,
        tuple(dis.counts),
    )


def final_predictor(config: BundleConfig) -> str:
    """The final pass's predictor mode of ``config`` (``BundleConfig.final_predictor``; None:
    ``"affine"``)."""
    return "affine" if config.final_predictor is None else config.final_predictor


def split_reference(views, uv):
    """Index of the centre view (u = v = 0) and the others; raises if it is missing."""
    uv = np.asarray(uv, np.float64)
    if uv.ndim != 2 or uv.shape[1] != 2 or views.shape[0] != uv.shape[0]:
        raise ValueError(
            f"uv must be (k, 2) with one row per view ({views.shape[0]}), got {uv.shape}"
        )
    centre = np.where(np.all(np.abs(uv) < 1e-6, axis=1))[0]
    if centre.size != 1:
        raise ValueError(
            "the perspectives must include the centre view u = v = 0 exactly once (the reference)"
        )
    others = np.array([i for i in range(uv.shape[0]) if i != centre[0]])
    return int(centre[0]), others


@eqx.filter_jit
def _reconstruct(views, ref_idx, others, uv_others, dlfc, key, config: BundleConfig):
    ref = views[ref_idx]
    stack = views[others]
    dis = measure_disparities(
        ref,
        stack,
        windows=config.windows,
        overlaps=config.overlaps,
        resample_s=config.resample_s,
        snr_exclusion=config.snr_exclusion,
        batch_size=config.batch_size,
        unbias=config.unbias,
        locate="centre" if config.icgn else config.locate,
        uv=uv_others if config.sweep else None,
        aspect=config.aspect,
        predictor=final_predictor(config),
        box=config.view_box,
    )
    if config.icgn:
        grid = window_grid(ref.shape, config.windows[-1], config.overlaps[-1])
        px = jnp.stack([dis.disparity[..., 1], dis.disparity[..., 0] * config.resample_s], -1)
        res = icgn_refine(
            ref,
            stack,
            px,
            grid,
            max_iter=config.icgn_iterations,
            shape=config.icgn_shape,
            batch_size=config.batch_size,
        )
        d = jnp.stack([res.disp[..., 1] / config.resample_s, res.disp[..., 0]], -1)
        dis = dis._replace(disparity=d, valid=dis.valid & res.converged)
    return bundle_points(dis, uv_others, dlfc, key, config)


def reconstruct(
    views: Float[ArrayLike, "k T S"],
    uv: Float[ArrayLike, "k 2"],
    dlfc: DLFC,
    key: PRNGKeyArray,
    config: BundleConfig | None = None,
) -> PointCloud:
    """Point cloud of one frame from its perspective views (``lightfield.perspective_views``).

    Args:
        views: (k, T, S) perspective views P_{u,v}[t, s]; one of them the centre view.
        uv: (k, 2) their perspectives, px (choose views inside the aperture: vignetted edge
            views correlate poorly).
        dlfc: the DLFC calibration (``calib.fit_dlfc`` / the calibration file).
        key: PRNG key for the RANSAC hypotheses.
        config: :class:`BundleConfig` (default settings when None).
    """
    config = BundleConfig() if config is None else config
    views = jnp.asarray(views)
    if views.ndim != 3:
        raise ValueError(f"views must be (k, T, S), got shape {views.shape}")
    ref_idx, others = split_reference(views, uv)
    big = [max(np.broadcast_to(w, (2,))[k] for w in config.windows) for k in range(2)]
    if views.shape[1] < big[0] or views.shape[2] < big[1]:
        raise ValueError(
            f"views of {views.shape[2]}×{views.shape[1]} are smaller than the largest window "
            f"{big[1]}×{big[0]} px; use smaller windows (BundleConfig.windows) or larger views"
        )
    uv_o = jnp.asarray(np.asarray(uv, np.float32)[others])
    return _reconstruct(views, ref_idx, jnp.asarray(others), uv_o, dlfc, key, config)
