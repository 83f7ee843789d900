"""The surface stage's driver: raw frames → perspective views → point clouds (→ fitted surfaces).

One road for ``lffsi surface``, ``lffsi run``, notebooks and Dask tasks:
:func:`surface_settings` fills every setting that follows from the calibration (perspectives,
hexagonal resampling and aspect, windows that fit the views, the peak-ratio exclusion, the
RANSAC inlier count), :func:`reconstruct_frame` is the per-frame task and
:func:`reconstruct_frames` maps it over a sequence; :func:`fit_surface` fits the smooth height
grid and its curvatures to one point cloud.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable, Sequence

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import PRNGKeyArray

from lffsi_jax._notice import compiling
from lffsi_jax._types import FloatLike, NumArray
from lffsi_jax.calib import Calibration, view_grid
from lffsi_jax.lightfield import KERNELS, footprint_uv, perspective_views
from lffsi_jax.structure._bundle import BundleConfig, reconstruct
from lffsi_jax.structure._coverage import view_box
from lffsi_jax.structure._curvature import height_curvature
from lffsi_jax.structure._pointcloud import PointCloud
from lffsi_jax.structure._surface_fit import HeightGrid, fit_smooth_surface

HEX_ASPECT = float(np.sqrt(3) / 2)


class SurfaceSettings(eqx.Module):
    """Every setting of the surface stage.

    bundle: the disparity-bundling settings (:class:`BundleConfig`).
    uv_radius: perspectives u² + v² ≤ r² px (the centre view is the reference).
    view_kernel: how views are sampled from the raw frame (``lightfield.perspective_views``).
    z_range_mm: (lower, upper) depths where the structure can be; points outside are dropped
        (e.g. particle leftovers in POD-separated surface images); None keeps all.
    max_sigma_z_mm: points whose 1σ depth uncertainty exceeds this are dropped (near the focal
        plane depth is ill-posed), mm.
    bundle_uv: (K, 2) where the views look from, px, for the bundling and the DLFC, in the order
        of ``uv`` (:func:`bundle_uv`); None: ``uv``.
    """

    bundle: BundleConfig
    uv_radius: float = 5.0
    view_kernel: str = "gaussian"
    z_range_mm: tuple[float, float] | None = None
    max_sigma_z_mm: float = 1.0
    bundle_uv: NumArray | None = None

    def __check_init__(self):
        if not self.uv_radius >= 1:
            raise ValueError(f"uv_radius must be at least 1 px, got {self.uv_radius}")
        if self.view_kernel not in KERNELS:
            raise ValueError(
                f"view_kernel must be one of {tuple(KERNELS)}, got {self.view_kernel!r}"
            )
        if self.z_range_mm is not None and not self.z_range_mm[0] < self.z_range_mm[1]:
            raise ValueError(
                f"z_range_mm must be (lower, upper) with lower < upper, got {self.z_range_mm}"
            )
        if not self.max_sigma_z_mm > 0:
            raise ValueError(f"max_sigma_z_mm must be > 0 mm, got {self.max_sigma_z_mm}")
        if self.bundle_uv is not None and np.shape(self.bundle_uv) != self.uv.shape:
            raise ValueError(
                f"bundle_uv must be {self.uv.shape} (one row per view of uv_radius "
                f"{self.uv_radius}), got {np.shape(self.bundle_uv)}; use surface_settings"
            )

    @property
    def uv(self) -> np.ndarray:
        """(K, 2) perspectives, px (centre first)."""
        return view_grid(self.uv_radius)


VIEW_POSITIONS = ("measured", "model")


def default_view_positions(kind: str) -> str:
    """Where :func:`bundle_uv` takes the views' positions from by default: ``"measured"`` on
    rectangular lattices, ``"model"`` on hexagonal ones. Fig. 4 decides (RESULTS.md, "Fig. 4
    drift"): on the 96×64 Table-1 crop the measured positions take the 0° plates from 0.130 to
    0.095 microlenses and the depth-scale error from +0.08 % to −0.01 %; on the 11.5 px
    hexagonal crop they give −0.24 … −0.30 % where the model gives −0.09 … +0.08 %."""
    return "model" if kind == "hexagonal" else "measured"


def bundle_uv(
    calibration: Calibration, uv: NumArray, kernel: str, source: str | None = None
) -> np.ndarray:
    """(K, 2) positions (px) of views sampled at ``uv`` by ``kernel``, in the DLFC's (u, v).

    A view looks from the light centroid of its footprint, which near the microimage edge lies
    inside ``uv``, the more the wider the kernel; the DLFC's (u, v) are those of the
    calibration's views (``calibration.view_kernel``). ``source`` ``"measured"`` (None: the
    lattice's :func:`default_view_positions`): where the calibration measured where
    ``kernel``'s views look from (``calibration.measured_uv``, from its own dots) and holds
    every view of ``uv``, those positions. Else modelled (``lightfield.footprint_uv``): each
    view's (u, v) scaled per axis by its centroid over the centroid the calibration's kernel
    gives there, on the calibration's disk (``aperture_radius_px``, or half the microimage
    pitch, f-number matched, for files that lack it).
    """
    uv = np.asarray(uv, np.float32)
    radius = calibration.aperture_radius_px or 0.5 * float(calibration.grid.pitch_px)
    if kernel == calibration.view_kernel:
        return uv
    source = default_view_positions(calibration.grid.kind) if source is None else source
    if source not in VIEW_POSITIONS:
        raise ValueError(f"view positions must be one of {VIEW_POSITIONS}, got {source!r}")
    measured = calibration.measured_uv(kernel, uv) if source == "measured" else None
    if measured is not None:
        return measured
    ours = np.asarray(footprint_uv(uv, kernel, radius, calibration.grid))
    theirs = np.asarray(footprint_uv(uv, calibration.view_kernel, radius, calibration.grid))
    nz = np.abs(theirs) > 1e-6
    return np.where(nz, uv * ours / np.where(nz, theirs, 1.0), uv).astype(np.float32)


def _pair(w) -> tuple[int, int]:
    """A window (or overlap) entry, an int (square) or (rows, cols), as (rows, cols) px."""
    w = tuple(int(x) for x in np.atleast_1d(w))
    if len(w) not in (1, 2):
        raise ValueError(f"a window entry is an int or (rows, cols), got {w}")
    return (w[0], w[0]) if len(w) == 1 else w


def _windows(view_shape, windows=None, overlaps=None, resample_s=1):
    """Correlation windows: (32, 16, 16) rows (the paper's (64, 32, 32) at native resolution),
    halved until they fit the views; overlaps: a step of half the window's rows on both axes.

    The default windows span as many lenslets along s as rows: ``resample_s``·w columns
    (hexagonal: w rows × 2w columns on half-pitch views; a square w-px window there covers
    0.43× the lenslets of the rectangular camera's), still w/2 view px apart along s (a step
    of w lenslets gave 2× fewer points and, at ±20 mm, a coarser predictor: depth bias up to
    +0.9 microlenses, RESULTS.md). Given windows are used as given (an int is a square of view
    px, a pair is (rows, cols)); rectangular cameras: unchanged.
    """
    if windows is None:
        windows = (32, 16, 16)
        too_big = lambda w: w > view_shape[0] or resample_s * w > view_shape[1]  # noqa: E731
        while too_big(max(windows)) and min(windows) > 8:
            windows = tuple(w // 2 for w in windows)
        if resample_s > 1:
            windows = tuple((w, resample_s * w) for w in windows)
    windows = tuple(int(w) if np.ndim(w) == 0 else _pair(w) for w in windows)
    if overlaps is None:
        overlaps = tuple(
            w // 2 if np.ndim(w) == 0 else (w[0] // 2, w[1] - w[0] // 2) for w in windows
        )
    overlaps = tuple(int(o) if np.ndim(o) == 0 else _pair(o) for o in overlaps)
    if len(overlaps) != len(windows):
        raise ValueError(f"overlaps {overlaps} need one entry per window {windows}")
    if any(not _pair(w)[k] <= view_shape[k] for w in windows for k in range(2)):
        raise ValueError(
            f"windows {windows} do not fit the {view_shape[1]}×{view_shape[0]} perspective views; "
            "use smaller windows"
        )
    return windows, overlaps


EDGE_ROOM_SIGMAS = 2.4  # an outer view keeps this many kernel σ to the microimage edge


def default_uv_radius(calibration: Calibration, view_kernel: str = "gaussian") -> float:
    """The surface stage's perspectives u² + v² ≤ r², px: the calibration's own
    (``report/views``; else 5 px), and with a Gaussian kernel no further out than half the
    lenslet pitch less ``EDGE_ROOM_SIGMAS`` σ.

    The kernel's window is symmetric about the sample (``lightfield._sample.symmetric_taper``),
    so an outer view's footprint narrows to the room left to the microimage edge (half the pitch
    − |uv|) and its disparities get noisier. Measured on the 96×64 Fig. 4 plates (RESULTS.md,
    "Symmetric view footprints"): the hexagonal camera's 11.5 px lenslets with the calibration's
    69 views to |uv| 4.47 px (room 1.28 px) 0.139 microlenses at 0°, its 49 views to 4 px (room
    1.75 px, this rule) 0.122; the Table-1 camera's 14 px lenslets keep all 81 (room 2.0 px at 5
    px), and its outer ring dropped changes nothing (0.103 → 0.104)."""
    radius = 5.0 if calibration.uv_radius is None else calibration.uv_radius
    sigma = KERNELS[view_kernel]
    if sigma > 0:
        half_pitch = 0.5 * float(calibration.grid.pitch_px)
        radius = min(radius, max(1.0, half_pitch - EDGE_ROOM_SIGMAS * sigma))
    return radius


def surface_settings(
    calibration: Calibration,
    *,
    uv_radius: FloatLike | None = None,
    view_kernel: str = "gaussian",
    z_range_mm=None,
    max_sigma_z_mm: FloatLike = 1.0,
    view_positions: str | None = None,
    **bundle,
) -> SurfaceSettings:
    """:class:`SurfaceSettings` with the defaults that follow from the calibration.

    uv_radius: default :func:`default_uv_radius` (the calibration's own perspectives, those
        with room to the microimage edge for the kernel).
    bundle: :class:`BundleConfig` fields; not given (or None): windows that fit the views
        (see ``_windows``), overlaps a step of half the window rows, the peak-ratio exclusion
        a quarter of the final window's rows (≥ 2 px), at most K − 1 RANSAC inliers, and for
        a hexagonal lattice views resampled at half pitch along s (``resample_s = 2``) with
        ``aspect = √3/2`` and windows of w rows × 2w columns, and the view pixels whose
        sampling footprint lies on the sensor in every view (``view_box``; None where that is
        all of them, as on a grid whose lenslets all sit inside the sensor). ``sweep=True``
        starts the first pass from the slope sweep over all views (off by default: RESULTS.md,
        "Far plates").
    view_positions: where the views look from, ``"measured"`` (the calibration's dots) or
        ``"model"`` (their footprint); None: :func:`default_view_positions` (:func:`bundle_uv`).
    """
    bundle = {k: v for k, v in bundle.items() if v is not None}
    unknown = set(bundle) - set(BundleConfig.__dataclass_fields__)
    if unknown:
        raise ValueError(f"unknown surface setting(s) {sorted(unknown)}")
    grid = calibration.grid
    if uv_radius is None:
        uv_radius = default_uv_radius(calibration, view_kernel)
    hexagonal = grid.kind == "hexagonal"
    resample = bundle.setdefault("resample_s", 2 if hexagonal else 1)
    bundle.setdefault("aspect", HEX_ASPECT if hexagonal else 1.0)
    view_shape = (grid.n_t, resample * grid.n_s)
    w, o = _windows(view_shape, bundle.get("windows"), bundle.get("overlaps"), resample)
    bundle.update(windows=w, overlaps=o)
    bundle.setdefault("snr_exclusion", max(2, _pair(w[-1])[0] // 4))
    k = len(view_grid(uv_radius)) - 1
    bundle["min_inliers"] = min(bundle.get("min_inliers", BundleConfig.min_inliers), k)
    if "view_box" not in bundle:
        bundle["view_box"] = view_box(grid, view_grid(uv_radius), view_kernel, resample)
    return SurfaceSettings(
        BundleConfig(**bundle),
        float(uv_radius),
        view_kernel,
        None if z_range_mm is None else tuple(map(float, z_range_mm)),
        float(max_sigma_z_mm),
        bundle_uv(calibration, view_grid(uv_radius), view_kernel, view_positions),
    )


def frame_views(
    raw: NumArray, calibration: Calibration, settings: SurfaceSettings, *, dark=None, white=None
):
    """Perspective views (K, T, S) of one raw frame (H, W), sampled by ``settings.view_kernel``
    after ``dark`` subtraction and ``white`` devignetting. The frame goes to the device in its
    own dtype (camera counts: uint16, half the bytes of float32) and is converted there."""
    d = None if dark is None else jnp.asarray(dark, jnp.float32)
    w = None if white is None else jnp.asarray(white, jnp.float32)
    views, _ = perspective_views(
        jnp.asarray(raw),
        calibration.grid,
        jnp.asarray(settings.uv, jnp.float32),
        resample=settings.bundle.resample_s,
        dark=d,
        white=w,
        kernel=settings.view_kernel,
    )
    return views


def reconstruct_frame(
    raw: NumArray,
    calibration: Calibration,
    settings: SurfaceSettings,
    key: PRNGKeyArray,
    *,
    dark=None,
    white=None,
    name: str = "frame",
) -> PointCloud:
    """Point cloud of one raw frame: views → disparity bundling → inverse-DLFC triangulation,
    then the depth checks of ``settings`` (``valid`` is False for dropped points)."""
    xp = jnp if isinstance(raw, jax.Array) else np  # a device frame stays on the device
    raw = xp.asarray(raw)
    if raw.shape != tuple(calibration.grid.image_shape):
        raise ValueError(
            f"{name}: image shape {raw.shape} differs from the calibration's "
            f"{calibration.grid.image_shape} "
            "(the calibration was made for another camera or crop)"
        )
    if raw.dtype.kind in "fc" and not bool(xp.all(xp.isfinite(raw))):
        raise ValueError(
            f"{name}: the frame holds NaN or inf pixels; give raw camera frames (integer counts)"
        )
    views = frame_views(raw, calibration, settings, dark=dark, white=white)
    compiling(
        "surface reconstruction", f"{views.shape[0]} views of {views.shape[2]}×{views.shape[1]}"
    )
    uv = settings.uv if settings.bundle_uv is None else settings.bundle_uv
    pc = reconstruct(views, jnp.asarray(uv, jnp.float32), calibration.dlfc, key, settings.bundle)
    valid = (
        pc.valid & jnp.all(jnp.isfinite(pc.xyz), -1) & (pc.sigma[:, 2] <= settings.max_sigma_z_mm)
    )
    if settings.z_range_mm is not None:
        z = jnp.nan_to_num(pc.xyz[:, 2], nan=-jnp.inf)
        valid &= (z >= settings.z_range_mm[0]) & (z <= settings.z_range_mm[1])
    return dataclasses.replace(
        pc,
        valid=valid,
        xyz=jnp.where(valid[:, None], pc.xyz, jnp.nan),
        confidence=jnp.where(valid, pc.confidence, 0.0),
    )


def frame_key(seed: int, index: int) -> PRNGKeyArray:
    """The RANSAC key of frame ``index`` of a run with ``seed`` (what ``lffsi surface`` and
    ``lffsi run`` use, so both give identical point clouds)."""
    return jax.random.fold_in(jax.random.key(int(seed)), int(index))


def reconstruct_frames(
    frames: Callable[[int], NumArray] | Sequence,
    n_frames: int,
    calibration: Calibration,
    settings: SurfaceSettings,
    key: PRNGKeyArray,
    *,
    dark=None,
    white=None,
    progress: Callable | None = None,
    name: str = "frames",
) -> list[PointCloud]:
    """:func:`reconstruct_frame` of every frame (``frames(i)`` or ``frames[i]``, raw (H, W)),
    frame i with the RANSAC key ``jax.random.fold_in(key, i)``."""
    get = frames if callable(frames) else (lambda i: frames[i])
    idx = range(n_frames)
    return [
        reconstruct_frame(
            get(i),
            calibration,
            settings,
            jax.random.fold_in(key, i),
            dark=dark,
            white=white,
            name=f"{name}: frame {i}",
        )
        for i in (progress(idx) if progress else idx)
    ]


def fit_surface(
    pc: PointCloud, nodes: int = 32, smooth: FloatLike = 1.0
) -> tuple[HeightGrid, dict] | None:
    """Smoothness-regularised height grid (``nodes`` × ``nodes``, smoothness λ mm²) over the
    valid points, weighted by confidence, and its curvatures (``height_curvature``); None with
    fewer than 3 valid points."""
    if pc.n_valid < 3:
        return None
    xyz = jnp.where(pc.valid[:, None], pc.xyz, jnp.nan)
    hg = fit_smooth_surface(
        xyz,
        jnp.where(pc.valid, pc.confidence + 1e-3, 0.0),
        (nodes, nodes),
        jnp.asarray(smooth, jnp.float32),
    )
    dx, dy = (float(v) for v in hg.spacing)
    return hg, {k: np.asarray(v) for k, v in height_curvature(hg.z, dx, dy).items()}
