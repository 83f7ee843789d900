"""The per-stage work of ``lffsi run``, each a call into the stage's package."""

from __future__ import annotations

import argparse
import contextlib
import io as _io
from pathlib import Path

import jax.numpy as jnp
import numpy as np


def calibrate(white: Path, dark: Path | None, target: Path, camera: Path, out: Path, *, order: int,
              uv_radius: float | None, quiet: bool, z_order: int | None = None) -> str:
    """Run ``lffsi calibrate`` (its public entry point, through its own argument parser so every
    option it has keeps its default); returns its printed summary."""
    from lffsi_jax.cli import calibrate as cal_cli

    parser = argparse.ArgumentParser(prog="lffsi")
    cal_cli.add_parser(parser.add_subparsers(dest="command"))
    argv = ["calibrate", "--white", str(white), "--target", str(target), "--camera", str(camera), "--out", str(out),
            "--order", str(order)]
    if dark is not None:
        argv += ["--dark", str(dark)]
    if uv_radius is not None:
        argv += ["--uv-radius", str(uv_radius)]
    if z_order is not None:
        argv += ["--z-order", str(z_order)]
    ns = parser.parse_args(argv)
    buf = _io.StringIO()
    with contextlib.redirect_stdout(buf):
        cal_cli.run(ns)
    if not quiet:
        print(buf.getvalue(), end="")
    return buf.getvalue()


def views_of(raw: np.ndarray, grid, uv: np.ndarray, *, dark=None, white=None, kernel: str = "bilinear"):
    """Perspective views (K, T, S) and their (s, t) lenslet coordinates (T, S, 2), sampled by
    ``kernel`` (``lightfield.perspective_views``)."""
    from lffsi_jax.lightfield import perspective_views

    d = None if dark is None else jnp.asarray(dark, jnp.float32)
    w = None if white is None else jnp.asarray(white, jnp.float32)
    v, st = perspective_views(jnp.asarray(raw, jnp.float32), grid, jnp.asarray(uv, jnp.float32), dark=d, white=w,
                              kernel=kernel)
    return np.asarray(v), np.asarray(st)


def reconstruct_surface(views: np.ndarray, st: np.ndarray, uv: np.ndarray, dlfc, cfg, key) -> dict:
    """One frame's point cloud by ``lffsi_jax.structure.reconstruct`` (disparity bundling, RANSAC,
    inverse-DLFC triangulation)."""
    from lffsi_jax.structure import BundleConfig, reconstruct

    bc = BundleConfig(windows=tuple(cfg.windows), overlaps=tuple(cfg.overlaps), snr_threshold=cfg.snr,
                      snr_exclusion=cfg.snr_exclusion, ransac_threshold=cfg.ransac_threshold,
                      min_inliers=min(cfg.min_inliers, len(uv) - 1), min_inlier_fraction=cfg.min_inlier_fraction,
                      min_texture=cfg.min_texture, outlier_threshold=cfg.outlier_threshold, icgn=cfg.icgn)
    pc = reconstruct(jnp.asarray(views), jnp.asarray(uv, jnp.float32), dlfc, key, bc)
    xyz = np.asarray(pc.xyz, np.float32)
    valid = np.asarray(pc.valid) & np.all(np.isfinite(xyz), 1)
    if cfg.z_range_mm is not None:  # e.g. particles left in the separated surface images: depths in the flow volume
        with np.errstate(invalid="ignore"):
            valid &= (xyz[:, 2] >= cfg.z_range_mm[0]) & (xyz[:, 2] <= cfg.z_range_mm[1])
    return {"xyz": xyz, "residual": np.asarray(pc.residual, np.float32),
            "confidence": np.asarray(pc.confidence, np.float32), "valid": valid}


def grid_heights(xyz: np.ndarray, valid: np.ndarray, xs: np.ndarray, ys: np.ndarray) -> np.ndarray:
    """Height map z(y, x) (mm) of a point cloud by linear interpolation (NaN outside its hull)."""
    from scipy.interpolate import griddata

    p = xyz[valid]
    if p.shape[0] < 3:
        return np.full((ys.size, xs.size), np.nan, np.float32)
    gx, gy = np.meshgrid(xs, ys)
    return griddata(p[:, :2], p[:, 2], (gx, gy), method="linear").astype(np.float32)


def curvature(h: np.ndarray, dx: float, dy: float) -> dict[str, np.ndarray]:
    """Curvatures of height maps z(…, y, x) (mm) by ``structure.height_curvature`` (central
    differences): ``mean`` H (1/mm), ``gauss`` K (1/mm²), ``k1`` ≥ ``k2`` and ``k_max`` (the
    principal curvature of larger magnitude, signed), float32; all NaN for grids under 3×3 nodes."""
    from lffsi_jax.structure import height_curvature

    h = np.asarray(h, np.float32)
    if h.ndim < 2 or min(h.shape[-2:]) < 3:
        nan = np.full(h.shape, np.nan, np.float32)
        return {k: nan.copy() for k in ("mean", "gauss", "k1", "k2", "k_max")}
    return {k: np.asarray(v, np.float32) for k, v in height_curvature(jnp.asarray(h), float(dx), float(dy)).items()}


def flow_geometry(dlfc, uv: np.ndarray, view_shape, bounds, voxel: float, tol: float = 0.05):
    """Volume grid and factored MART geometry of the calibrated camera."""
    from lffsi_jax.flow import CallableProjector, VolumeGrid, fit_geometry

    grid = VolumeGrid.from_bounds(tuple(bounds), voxel)
    geom = fit_geometry(CallableProjector(dlfc, pointwise=True), grid, jnp.asarray(uv, jnp.float32), tuple(view_shape),
                        tol=tol)
    return grid, geom


def mart_volume(geom, views: np.ndarray, *, iterations: int, relaxation: float, views_per_block: int,
                blur: float = 0.0) -> np.ndarray:
    """MART volume (nz, ny, nx) of particle views (K, T, S), negatives clipped; ``blur`` > 0:
    Gaussian σ (lenslets) applied to each view first (``flow.blur_views``)."""
    from lffsi_jax.flow import mart

    v = jnp.asarray(np.maximum(views, 0), jnp.float32)
    return np.asarray(mart(geom, v, iterations=iterations, relaxation=relaxation,
                           views_per_block=views_per_block, view_blur=float(blur)).volume)


def pair_flow(vol_a: np.ndarray, vol_b: np.ndarray, grid, windows, overlaps) -> dict:
    """3D PIV of two volumes: x, y, z (mm), velocity (nz, ny, nx, 3) mm/frame, snr, valid, vorticity."""
    from lffsi_jax.flow import volume_piv, vorticity

    f = volume_piv(jnp.asarray(vol_a), jnp.asarray(vol_b), grid, tuple(windows), tuple(overlaps))
    return {"x": np.asarray(f.x), "y": np.asarray(f.y), "z": np.asarray(f.z), "velocity": np.asarray(f.velocity),
            "snr": np.asarray(f.snr), "valid": np.asarray(f.valid),
            "vorticity": np.asarray(vorticity(f.velocity, f.spacing))}


def ideal_flow(pos_a: np.ndarray, pos_b: np.ndarray, grid, windows, overlaps) -> np.ndarray:
    """The paper's ideal solution: the 3D PIV of ``pair_flow`` on volumes of Gaussian particles
    at the true positions ``(n, 3)`` mm (no reconstruction); velocity ``(nz, ny, nx, 3)`` mm/frame."""
    from lffsi_jax.flow import particle_volume, volume_piv

    va, vb = (particle_volume(grid, jnp.asarray(p, jnp.float32)) for p in (pos_a, pos_b))
    return np.asarray(volume_piv(va, vb, grid, tuple(windows), tuple(overlaps)).velocity)
