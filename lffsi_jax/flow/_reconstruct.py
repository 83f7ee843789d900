"""The flow stage's driver: particle frames → MART volumes → 3D PIV vector fields.

One road for every caller (``lffsi flow``, ``lffsi run``, notebooks, Dask tasks):

* :func:`flow_settings` fills every setting that follows from the calibration, once, in one
  place: the default volume (90 % of the calibrated field of view, depth ±60 % of its smaller
  half-width), a voxel no coarser than the object-space lenslet, the view blur for views
  decoded from raw plenoptic frames, PIV windows that fit the volume, MART view blocks;
* :func:`raw_views` decodes raw frames into the particle perspective views;
* :func:`flow_geometry` factors the calibrated lines of sight over the volume;
* :func:`reconstruct_volume` (one frame) and :func:`pair_field` (one pair) are the per-item
  tasks; :func:`reconstruct_pairs` chains them over a sequence.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable, Sequence

import equinox as eqx
import jax.numpy as jnp
import numpy as np
from jaxtyping import ArrayLike, Float

from lffsi_jax._notice import compiling
from lffsi_jax._types import FloatLike, NumArray
from lffsi_jax.calib import Calibration, view_grid
from lffsi_jax.correlate import TABLE2_OVERLAPS, TABLE2_WINDOWS, PIVSettings
from lffsi_jax.flow._field import VectorField, volume_piv
from lffsi_jax.flow._mart import mart
from lffsi_jax.flow._mart_settings import MARTSettings
from lffsi_jax.flow._projector import CallableProjector, RayProjector, ViewGeometry, fit_geometry
from lffsi_jax.flow._series import FlowSeries
from lffsi_jax.flow._volume import VolumeGrid
from lffsi_jax.lightfield import perspective_views
from lffsi_jax.optics import Camera

BACKGROUNDS = ("none", "min", "median")
RAW_VIEW_BLUR = 0.8  # lenslets: an in-focus particle lights one lenslet per raw view (RESULTS.md)
MEDIAN_FRAMES = 64  # frames (evenly spaced) behind a median background: memory bound by a chunk
# how far a volume may reach beyond the calibrated box, as a fraction of its size: the DLFC
# polynomial extrapolates smoothly a little sideways, but not in depth (a cubic in z diverges)
_LATERAL_MARGIN, _DEPTH_MARGIN = 0.25, 0.05


class FlowSettings(eqx.Module):
    """Every setting of the flow stage (defaults: the paper's Table 2 where it gives one).

    volume_mm: (x0, x1, y0, y1, z0, z1) reconstruction volume, mm.
    voxel_mm: voxel edge, mm (sets the grid shape: static).
    uv_radius: perspectives u² + v² ≤ r² px decoded from raw frames.
    iterations, relaxation, views_per_block: MART sweeps, μ, views per multiplicative update.
    view_blur: Gaussian σ applied to every view before MART, lenslets.
    windows, overlaps: 3D PIV passes, voxels.
    background: ``"none"``, ``"min"`` or ``"median"`` per view pixel over the frames (a static
        background such as a plate left in the frames); threshold: subtracted noise floor.
    geometry_tol: allowed non-affinity of the calibrated lines of sight per slice, view px.
    """

    volume_mm: tuple[float, float, float, float, float, float]
    voxel_mm: float = 0.1
    uv_radius: float = 4.0
    iterations: int = 8
    relaxation: float = 0.8
    views_per_block: int = 1
    view_blur: float = 0.0
    windows: tuple[int, ...] = TABLE2_WINDOWS
    overlaps: tuple[int, ...] = TABLE2_OVERLAPS
    background: str = "none"
    threshold: float = 0.0
    geometry_tol: float = 0.05

    def __check_init__(self):
        b = np.asarray(self.volume_mm, float)
        if b.shape != (6,) or not np.all(np.isfinite(b)) or np.any(b[1::2] <= b[::2]):
            raise ValueError(
                "volume_mm must be (x0, x1, y0, y1, z0, z1) with x0 < x1 "
                f"etc., got {self.volume_mm}"
            )
        checks = (
            (self.voxel_mm > 0, "voxel_mm must be > 0 mm"),
            (self.uv_radius >= 1, "uv_radius must be ≥ 1 px"),
            (self.iterations >= 1, "iterations must be ≥ 1"),
            (0 < self.relaxation <= 2, "relaxation must lie in (0, 2]"),
            (self.views_per_block >= 1, "views_per_block must be ≥ 1"),
            (self.view_blur >= 0, "view_blur must be ≥ 0 lenslets"),
            (self.threshold >= 0, "threshold must be ≥ 0"),
            (self.geometry_tol > 0, "geometry_tol must be > 0 px"),
            (
                len(self.windows) == len(self.overlaps) and len(self.windows) > 0,
                "windows and overlaps need one value per pass each",
            ),
            (
                all(0 <= o < w for w, o in zip(self.windows, self.overlaps, strict=False)),
                "each overlap must lie in [0, window)",
            ),
            (self.background in BACKGROUNDS, f"background must be one of {BACKGROUNDS}"),
        )
        for ok, msg in checks:
            if not ok:
                raise ValueError(f"flow settings: {msg} (got {self})")

    @property
    def uv(self) -> np.ndarray:
        """(K, 2) perspectives of raw-frame decoding, px (centre first)."""
        return view_grid(self.uv_radius)

    def grid(self) -> VolumeGrid:
        return VolumeGrid.from_bounds(self.volume_mm, self.voxel_mm)

    def mart_settings(self) -> MARTSettings:
        """The MART part (float settings traced: a new μ or σ does not recompile)."""
        return MARTSettings(
            iterations=self.iterations,
            relaxation=self.relaxation,
            views_per_block=self.views_per_block,
            view_blur=self.view_blur,
        )

    def piv_settings(self) -> PIVSettings:
        """The 3D PIV part (window passes static; window-overlap correction off, as ``piv3d``)."""
        return PIVSettings(windows=tuple(self.windows), overlaps=tuple(self.overlaps), unbias=False)


def object_lenslet_mm(calibration: Calibration) -> float:
    """One lenslet in object space at the focal plane, mm: 1 / |ds/dx| of the calibrated DLFC
    (centre view, z = 0), the calibration's own measure of pitch / |M|."""
    from lffsi_jax.calib import dlfc_map

    h = 0.1
    pts = jnp.asarray([[-h, 0.0, 0.0], [h, 0.0, 0.0]], jnp.float32)
    st = np.asarray(dlfc_map(calibration.dlfc, pts, jnp.zeros((2, 2), jnp.float32)))
    return float(2 * h / np.hypot(*(st[1] - st[0])))


def _round_down(x: FloatLike) -> float:
    """``x`` rounded down to two significant digits (0.154 → 0.15)."""
    scale = 10.0 ** (math.floor(math.log10(x)) - 1)
    return math.floor(x / scale + 1e-9) * scale


def _fitting_windows(windows, overlaps, shape) -> tuple[tuple[int, ...], tuple[int, ...]]:
    """Halve the PIV windows (and overlaps) until the largest fits the smallest volume axis."""
    w, o = tuple(windows), tuple(overlaps)
    while max(w) > min(shape) and min(w) >= 16:
        w, o = tuple(v // 2 for v in w), tuple(v // 2 for v in o)
    if max(w) > min(shape):
        raise ValueError(
            f"the volume ({shape[2]}, {shape[1]}, {shape[0]}) voxels (x, y, z) is smaller than the "
            f"PIV window {max(w)}; enlarge volume_mm or use a smaller voxel_mm or smaller windows"
        )
    return w, o


def _block(k: int) -> int:
    """Views per MART block: the largest divisor of K that is at most √K."""
    return max(d for d in range(1, math.isqrt(k) + 1) if k % d == 0)


def flow_settings(
    lines_of_sight: Calibration | Camera | None = None,
    *,
    raw: bool = True,
    n_views: int | None = None,
    **overrides,
) -> FlowSettings:
    """:class:`FlowSettings` with every default that follows from the calibration filled in.

    Args:
        lines_of_sight: the camera's calibration (lattice, DLFC), or an exact camera model
            (views with ray-model lines of sight); None: ``volume_mm`` must be given.
        raw: the views are decoded from raw plenoptic frames (view blur 0.8 lenslets by default;
            perspectives: the calibration's own, ``uv_radius``).
        n_views: number of views when they do not come from ``uv_radius`` (view files).
        overrides: any :class:`FlowSettings` field; None values mean "default".

    The default voxel is never coarser than the object-space lenslet: coarser voxels alias
    against the lenslet sampling (a pure depth shift then reads ≈ 0, ``benchmarks/RESULTS.md``);
    a coarser ``voxel_mm`` given explicitly is used as given (e.g. for a quick preview).

    Raises:
        ValueError naming the setting: a volume outside the calibrated range, PIV windows
        larger than the volume, views per block that do not divide the views.
    """
    given = {k: v for k, v in overrides.items() if v is not None}
    unknown = set(given) - set(FlowSettings.__dataclass_fields__)
    if unknown:
        raise ValueError(f"unknown flow setting(s) {sorted(unknown)}")
    if isinstance(lines_of_sight, Camera):
        lenslet = float(lines_of_sight.object_pitch)
        lat = lines_of_sight.lattice
        half = 0.45 * lenslet * np.array([lat.n_s, lat.n_t], float)
        centre, box = np.zeros(3), None
    elif lines_of_sight is not None:
        lenslet = object_lenslet_mm(lines_of_sight)
        if lines_of_sight.uv_radius is not None and "uv_radius" not in given:
            given["uv_radius"] = lines_of_sight.uv_radius  # the calibration's own perspectives
        centre = np.asarray(lines_of_sight.dlfc.center, float)
        box = np.asarray(lines_of_sight.dlfc.half_range, float)
        half = 0.9 * box[:2]
    elif "volume_mm" not in given:
        raise ValueError(
            "volume_mm is needed when no calibration or camera gives the field of view"
        )
    if lines_of_sight is not None:
        if "voxel_mm" not in given:  # Table 2's 0.1 mm, or finer where the lenslet is finer
            given["voxel_mm"] = min(0.1, _round_down(lenslet))
        if "volume_mm" not in given:
            dz = 0.6 * half.min()
            given["volume_mm"] = (
                centre[0] - half[0],
                centre[0] + half[0],
                centre[1] - half[1],
                centre[1] + half[1],
                -dz,
                dz,
            )
        if box is not None:
            _check_calibrated(centre, box, given["volume_mm"])
    given.setdefault("view_blur", RAW_VIEW_BLUR if raw else 0.0)
    s = FlowSettings(**given)
    k = n_views if n_views is not None else len(s.uv)
    if "views_per_block" not in given:
        s = dataclasses.replace(s, views_per_block=_block(k))
    elif k % s.views_per_block:
        raise ValueError(f"views_per_block {s.views_per_block} must divide the number of views {k}")
    if "windows" not in given or "overlaps" not in given:
        w, o = _fitting_windows(s.windows, s.overlaps, s.grid().shape)
        s = dataclasses.replace(s, windows=w, overlaps=o)
    elif max(s.windows) > min(s.grid().shape):
        shape = s.grid().shape
        raise ValueError(
            f"the volume ({shape[2]}, {shape[1]}, {shape[0]}) voxels (x, y, z) is "
            f"smaller than the largest PIV window {max(s.windows)}; enlarge volume_mm, "
            "reduce voxel_mm or the windows"
        )
    return s


def _check_calibrated(c, h, bounds) -> None:
    b = np.asarray(bounds, float).reshape(3, 2)
    for k, (name, margin) in enumerate(
        (("x", _LATERAL_MARGIN), ("y", _LATERAL_MARGIN), ("z", _DEPTH_MARGIN))
    ):
        lo, hi = c[k] - h[k] * (1 + 2 * margin), c[k] + h[k] * (1 + 2 * margin)
        if b[k, 0] < lo - 1e-9 or b[k, 1] > hi + 1e-9:
            raise ValueError(
                f"volume_mm {name} ∈ [{b[k, 0]:g}, {b[k, 1]:g}] mm is not covered by the "
                f"calibration: it was fitted on {name} ∈ [{c[k] - h[k]:g}, "
                f"{c[k] + h[k]:g}] mm (usable to [{lo:g}, {hi:g}]); shrink the volume or "
                "calibrate with target positions spanning it"
            )


def view_resample(kind: str, lattice: tuple[int, int], view_shape) -> int:
    """View samples per lenslet along s: 1, or 2 for the resampled views of a hexagonal lattice.

    Raises ValueError when the views do not fit the lattice (another camera's views)."""
    n_t, n_s = (int(v) for v in view_shape)
    if n_t == lattice[0] and n_s == lattice[1]:
        return 1
    if kind == "hexagonal" and n_t == lattice[0] and n_s == 2 * lattice[1]:
        return 2
    raise ValueError(
        f"the views are {n_s}×{n_t} but the camera's lenslet array is {lattice[1]}×{lattice[0]} "
        f"({kind}); use the calibration (or camera) the views were decoded with"
    )


def flow_geometry(
    lines_of_sight: Calibration | Camera, settings: FlowSettings, uv, view_shape
) -> tuple[VolumeGrid, ViewGeometry, int]:
    """Volume grid, factored MART geometry and view samples per lenslet along s of the
    calibrated (DLFC) or exact (ray-model) lines of sight, for the perspectives ``uv`` (K, 2)
    px and views ``view_shape`` (n_t, n_s)."""
    grid = settings.grid()
    if isinstance(lines_of_sight, Camera):
        lat = lines_of_sight.lattice
        proj, kind, shape = RayProjector(lines_of_sight), lat.kind, (lat.n_t, lat.n_s)
    else:
        g = lines_of_sight.grid
        proj, kind, shape = (
            CallableProjector(lines_of_sight.dlfc, pointwise=True),
            g.kind,
            (g.n_t, g.n_s),
        )
    r = view_resample(kind, shape, view_shape)
    geom = fit_geometry(
        proj,
        grid,
        jnp.asarray(uv, jnp.float32),
        tuple(int(v) for v in view_shape),
        resample=r,
        tol=settings.geometry_tol,
    )
    return grid, geom, r


def raw_views(
    frame: NumArray, calibration: Calibration, settings: FlowSettings, *, dark=None, white=None
) -> Float[ArrayLike, "K T S"]:
    """Particle perspective views (K, T, S) of one raw frame (H, W): the perspectives of
    ``settings.uv`` sampled bilinearly after ``dark`` subtraction and ``white`` devignetting."""
    d = None if dark is None else jnp.asarray(dark, jnp.float32)
    w = None if white is None else jnp.asarray(white, jnp.float32)
    views, _ = perspective_views(
        jnp.asarray(frame, jnp.float32),
        calibration.grid,
        jnp.asarray(settings.uv, jnp.float32),
        dark=d,
        white=w,
    )
    return views


def background(views_of: Callable[[int], NumArray], n: int, mode: str) -> np.ndarray | float:
    """Static background per view pixel over ``n`` frames: ``"min"`` (streamed), ``"median"``
    (of at most MEDIAN_FRAMES evenly spaced frames), or 0 for ``"none"``."""
    if mode not in BACKGROUNDS:
        raise ValueError(f"background must be one of {BACKGROUNDS}, got {mode!r}")
    if mode == "none":
        return 0.0
    if mode == "min":
        bg = np.asarray(views_of(0), np.float32)
        for i in range(1, n):
            bg = np.minimum(bg, np.asarray(views_of(i), np.float32))
        return bg
    if n < 3:
        raise ValueError(f"a median background needs at least 3 frames, got {n}")
    idx = np.unique(np.linspace(0, n - 1, min(n, MEDIAN_FRAMES)).round().astype(int))
    return np.median(np.stack([np.asarray(views_of(i), np.float32) for i in idx]), axis=0)


def reconstruct_volume(
    views: Float[ArrayLike, "K T S"],
    geometry: ViewGeometry,
    settings: FlowSettings,
    *,
    background: NumArray | float = 0.0,
    name: str = "frame",
) -> Float[ArrayLike, "nz ny nx"]:
    """MART volume (nz, ny, nx) of one frame's particle views, after removing ``background``
    and ``settings.threshold``. ValueError naming ``name`` for NaN/inf or empty views."""
    v = np.asarray(views, np.float32)
    if not np.all(np.isfinite(v)):
        raise ValueError(f"{name} holds NaN or inf values")
    if not v.max() > 0:
        raise ValueError(f"{name} is an empty particle image (all views ≤ 0)")
    v = np.maximum(v - background - settings.threshold, 0)
    if not v.max() > 0:
        raise ValueError(
            f"{name} is empty after removing the background ({settings.background!r}) and the "
            f"threshold {settings.threshold:g} (nothing above the background)"
        )
    compiling("MART", f"{geometry.n_views} views, a {geometry.vol_shape[::-1]}-voxel volume")
    return mart(geometry, jnp.asarray(v), settings=settings.mart_settings()).volume


def pair_field(vol_a, vol_b, grid: VolumeGrid, settings: FlowSettings) -> VectorField:
    """3D multipass PIV of two consecutive volumes (mm/frame)."""
    compiling("3D PIV", f"{grid.shape[::-1]} voxels, windows {list(settings.windows)}")
    return volume_piv(
        jnp.asarray(vol_a), jnp.asarray(vol_b), grid, settings=settings.piv_settings()
    )


def ideal_field(pos_a, pos_b, settings: FlowSettings) -> VectorField:
    """The paper's *ideal solution* of a pair: the same 3D PIV (:func:`pair_field`) on volumes of
    Gaussian particles at the true positions ``(n, 3)`` mm (no reconstruction), i.e. what the
    correlation alone leaves."""
    from lffsi_jax.flow._ideal import particle_volume

    grid = settings.grid()
    va, vb = (particle_volume(grid, jnp.asarray(p, jnp.float32)) for p in (pos_a, pos_b))
    return pair_field(va, vb, grid, settings)


def reconstruct_pairs(
    views_of: Callable[[int], NumArray] | Sequence,
    n_frames: int,
    uv,
    lines_of_sight: Calibration | Camera,
    settings: FlowSettings,
    *,
    keep_volumes: bool = False,
    progress: Callable | None = None,
    name: str = "frames",
) -> FlowSeries:
    """MART volume of every frame and 3D PIV of every consecutive pair.

    Args:
        views_of: frame index → particle views (K, T, S) (e.g. ``lambda i: raw_views(...)``),
            or a sequence of view stacks.
        n_frames: number of frames (≥ 2). uv: (K, 2) perspectives of the views, px.
        lines_of_sight: the calibration (DLFC) or an exact camera model.
        progress: optional wrapper of the pair iterator (e.g. ``tqdm``).
    """
    if n_frames < 2:
        raise ValueError(f"{name}: needs at least two frames for PIV, got {n_frames}")
    get = views_of if callable(views_of) else (lambda i: views_of[i])
    first = np.asarray(get(0))
    if first.ndim != 3:
        raise ValueError(f"{name}: each frame's views must be (K, n_t, n_s), got {first.shape}")
    grid, geom, resample = flow_geometry(lines_of_sight, settings, uv, first.shape[1:])
    bg = background(get, n_frames, settings.background)
    vol = lambda i: reconstruct_volume(  # noqa: E731
        get(i), geom, settings, background=bg, name=f"{name}: frame {i}"
    )
    prev = vol(0)
    vols = [np.asarray(prev)] if keep_volumes else None
    fields = []
    pairs = range(n_frames - 1)
    for i in progress(pairs) if progress else pairs:
        cur = vol(i + 1)
        fields.append(pair_field(prev, cur, grid, settings))
        if keep_volumes:
            vols.append(np.asarray(cur))
        prev = cur
    return FlowSeries(fields, grid, settings, vols, resample, float(geom.residual))
