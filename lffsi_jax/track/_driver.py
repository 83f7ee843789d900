"""The tracking stage's driver: particle frames → particles fitted in 3D → tracks → bins.

Per frame, in the manner of Shake-The-Box (``_shake.py``): the active tracks are predicted
into the frame (:class:`Linker`); the particles of those seen in two or more frames are
refined there through the camera model first (``refine_particles``); then new particles are
sought in the MART volume of the views less the known ones, fitted together with them, and
all of them are linked. One
road for ``lffsi track``, ``lffsi run`` and notebooks; the inputs mirror
``flow.reconstruct_pairs``.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence

import equinox as eqx
import numpy as np

from lffsi_jax._types import NumArray
from lffsi_jax.correlate import window_grid
from lffsi_jax.flow import (
    CallableProjector,
    FlowSettings,
    RayProjector,
    background,
    flow_geometry,
    flow_settings,
    reconstruct_volume,
)
from lffsi_jax.optics import Camera
from lffsi_jax.track._bin import TrackBins, bin_tracks
from lffsi_jax.track._link import Linker, TrackSettings, field_predictor
from lffsi_jax.track._settings import MERGED, SPLIT, LocateSettings
from lffsi_jax.track._shake import shake_frame
from lffsi_jax.track._tracks import Tracks


class TrackingSettings(eqx.Module):
    """flow: the volume, voxel and MART of the detection volumes (``flow.FlowSettings``: its
    background is removed from the views first, its threshold before MART only); locate: the
    particle fit (``LocateSettings``); link: :class:`TrackSettings`; shake: new particles are
    sought in the MART volume of the views less the known ones and fitted together with them
    (``_shake.py``; False: in each frame's own volume, fitted apart), static."""

    flow: FlowSettings
    locate: object
    link: TrackSettings
    shake: bool = eqx.field(static=True, default=True)


def tracking_settings(
    lines_of_sight=None,
    *,
    raw: bool = True,
    n_views: int | None = None,
    locate=None,
    link: TrackSettings | None = None,
    shake: bool = True,
    locate_overrides: dict | None = None,
    **flow_overrides,
) -> TrackingSettings:
    """:class:`TrackingSettings` with the flow part from ``flow.flow_settings`` (the same
    defaults and checks as ``lffsi flow``) and the defaults of the fit and the linking; the fit
    of views decoded from raw frames (``raw``) models each view pixel as one lenslet's light
    and starts from a depth search (``LocateSettings(pixel_area=True, sigma_px=0.4,
    search_samples=48, search_mm=3)``, as ``lffsi run``'s ``[tracking]``); either drops fits
    brighter than 1.5 × the frame's median (``max_intensity_ratio``: merged pairs), or, with
    ``split=True`` (``SPLIT``: off), splits them where the views show two particles.
    ``locate_overrides``: ``LocateSettings`` fields that replace those defaults (not with
    ``locate``)."""
    fs = flow_settings(lines_of_sight, raw=raw, n_views=n_views, **flow_overrides)
    if locate is None:
        fit = dict(max_intensity_ratio=MERGED, split=SPLIT)
        if raw:
            fit |= dict(pixel_area=True, sigma_px=0.4, search_samples=48, search_mm=3.0)
        locate = LocateSettings(**(fit | (locate_overrides or {})))
    elif locate_overrides:
        raise ValueError("tracking settings: give either locate or locate_overrides, not both")
    return TrackingSettings(fs, locate, link or TrackSettings(), bool(shake))


class TrackResult(eqx.Module):
    """tracks: :class:`Tracks` (two or more frames); bins: :class:`TrackBins` on the PIV grid;
    positions: the particles of each frame (N_t, 3) mm; fits: their ``ParticleFit`` per frame
    (intensity, σ, covariance, support of the same rows); statistics: ``Tracks.statistics``."""

    tracks: Tracks
    bins: TrackBins
    positions: list
    fits: list
    statistics: dict
    settings: TrackingSettings


def piv_axes(settings: FlowSettings) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """x, y, z (mm) of the vectors ``flow.reconstruct_pairs`` gives with ``settings``: the
    centres of the last pass's windows."""
    grid = settings.grid()
    wg = window_grid(grid.shape, settings.windows[-1], settings.overlaps[-1])
    o, vox = np.asarray(grid.origin, float), float(grid.voxel)
    return tuple(o[k] + vox * wg.centres(2 - k) for k in range(3))


def _projector(lines_of_sight):
    if isinstance(lines_of_sight, Camera):
        return RayProjector(lines_of_sight)
    return CallableProjector(lines_of_sight.dlfc, pointwise=True)


def _predictor(flow):
    """Per-pair predictors of a ``flow.FlowSeries`` (or one of a ``VectorField``)."""
    if flow is None:
        return None
    if hasattr(flow, "fields"):
        return [field_predictor(f) for f in flow.fields]
    return field_predictor(flow)


def reconstruct_tracks(
    views_of: Callable[[int], NumArray] | Sequence,
    n_frames: int,
    uv,
    lines_of_sight,
    settings: TrackingSettings,
    *,
    flow=None,
    volumes_of: Callable[[int], NumArray] | Sequence | None = None,
    progress: Callable | None = None,
    name: str = "frames",
) -> TrackResult:
    """Particle tracks of a sequence, and their Eulerian bins on the PIV grid.

    Args:
        views_of: frame index → particle views (K, T, S), or a sequence of view stacks.
        n_frames: number of frames (≥ 2). uv: (K, 2) perspectives of the views, px.
        lines_of_sight: the calibration (DLFC) or an exact camera model.
        settings: :class:`TrackingSettings` (see :func:`tracking_settings`).
        flow: optional MART + PIV ``flow.FlowSeries`` (or one ``VectorField``) of the same
            frames: its displacement predicts new particles, the bins take its grid, and it
            guides the bins' ``settings.link.bin_guide`` components (``bin_tracks``' ``guide``).
        volumes_of: optional frame index → the frame's MART volume (nz, ny, nx) on the grid of
            ``settings.flow`` (or a sequence of them), e.g. the volumes a run stored; None:
            each frame's volume is reconstructed here.
        progress: optional wrapper of the frame iterator (e.g. ``tqdm``).
    """
    if n_frames < 2:
        raise ValueError(f"{name}: tracking needs at least two frames, got {n_frames}")
    get = views_of if callable(views_of) else (lambda i: views_of[i])
    vol_of = volumes_of if volumes_of is None or callable(volumes_of) else volumes_of.__getitem__
    first = np.asarray(get(0))
    if first.ndim != 3:
        raise ValueError(f"{name}: each frame's views must be (K, n_t, n_s), got {first.shape}")
    fs = settings.flow
    grid, geom, resample = flow_geometry(lines_of_sight, fs, uv, first.shape[1:])
    proj = _projector(lines_of_sight)
    uv = np.asarray(uv, np.float32)
    bg = background(get, n_frames, fs.background)
    link = Linker(n_frames, settings.link, _predictor(flow))
    lo, hi = np.asarray(grid.bounds(), float).T  # fits that leave the volume are dropped

    def inside(xyz):
        return np.all((xyz >= lo) & (xyz <= hi), axis=1)

    # a new particle this close to a refined one is the same particle
    same = float(settings.locate.min_separation_vox) * fs.voxel_mm

    def frame_volume(raw, t, label):
        if vol_of is None:
            return reconstruct_volume(raw, geom, fs, background=bg, name=label)
        vol = np.asarray(vol_of(t), np.float32)
        if vol.shape != grid.shape:
            raise ValueError(
                f"{label}: its volume has shape {vol.shape}, the flow settings' grid "
                f"{grid.shape} (nz, ny, nx); pass the volumes reconstructed with them"
            )
        return vol

    positions, fits = [], []
    frames = range(n_frames)
    for t in progress(frames) if progress else frames:
        raw = get(t)
        label = f"{name}: frame {t}"
        # the fit compares the views (static background removed, noise kept) with rendered
        # particles; only MART gets them less the noise floor ``threshold``
        views = np.asarray(raw, np.float32) - bg
        pred, m_xyz, m_rad = None, np.zeros((0, 3), np.float32), np.zeros(0)
        if t > 0:
            pred = link.predict(t)
            est = ~pred[3]  # tracks of two or more frames: a polynomial prediction to refine
            m_xyz, m_rad = pred[1][est].astype(np.float32), pred[2][est]

        def volume_of(residual, raw=raw, t=t, label=label):
            if residual is None:
                return frame_volume(raw, t, label)
            if not residual.max() > fs.threshold:  # the known particles explain every view
                return None
            return reconstruct_volume(residual, geom, fs, name=f"{label} (residual views)")

        kept = shake_frame(
            views,
            uv,
            proj,
            settings.locate,
            m_xyz,
            m_rad,
            volume_of=volume_of,
            grid=grid,
            inside=inside,
            same=same,
            sep=0.5 * fs.voxel_mm,
            joint=settings.shake,
            resample=resample,
        )
        fits.append(kept)
        xyz = np.asarray(kept.xyz, float)
        positions.append(xyz)
        std = np.sqrt(np.diagonal(np.asarray(kept.covariance, float), axis1=1, axis2=2))
        link.step(t, xyz, prediction=pred, sigma=std)
    tracks = link.tracks()
    if flow is None:
        axes = piv_axes(fs)
    else:
        axes = flow.fields[0] if hasattr(flow, "fields") else flow
    ls = settings.link
    bins = bin_tracks(
        tracks,
        axes,
        min_length=ls.min_length,
        bounds=np.c_[lo, hi],
        weights=ls.bin_weights,
        statistic=ls.bin_statistic,
        max_chi2=ls.max_chi2,
        median_test=ls.median_test,
        guide=flow,
        guided=ls.bin_guide,
    )
    stats = tracks.statistics(settings.link.min_length)
    stats["dropped_points"] = int(link.n_dropped)
    return TrackResult(tracks, bins, positions, fits, stats, settings)
