"""``calibrate``: white image + dot-target images → lenslet grid + DLFC model, with the
diagnostics of every depth and view (what ``lffsi calibrate`` prints and writes to CAL.report/).

Views with too few dots, and depths with no usable view, are dropped and recorded with the
reason; the run fails (:class:`CalibrationError`, one message naming the file, the view, the
depth, the cause and what to try) only when what remains cannot determine the polynomial.
Gross outliers of the first fit (misindexed dots: > max(6 × the median error, 0.25 lenslets))
are left out of a second fit and counted.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from lffsi_jax._types import FloatLike, NumArray
from lffsi_jax.calib._centres import PER_LENS_PX, lens_offset_px, per_lens_grid
from lffsi_jax.calib._diagnose import failure_message, first_reason
from lffsi_jax.calib._dlfc import IllConditionedFit, default_z_order, fit_dlfc
from lffsi_jax.calib._order import choose_order
from lffsi_jax.calib._pipeline import (
    Correspondences,
    axis_shift,
    view_correspondences,
    view_geometry,
    view_grid,
)
from lffsi_jax.calib._result import CalibrationError, CalibrationResult, DepthReport
from lffsi_jax.calib._target import Target
from lffsi_jax.calib._view_positions import fit_view_positions
from lffsi_jax.lightfield import KERNELS, aperture_radius, fit_grid, perspective_views
from lffsi_jax.optics import Camera

CENTRES = ("auto", "lattice", "per lens")
_WHITE_FLOOR = 0.05  # lit: white-image views above this fraction of their mean (as the decoder)
_OUTLIER = (6.0, 0.25)  # outliers: error > max(factor × median error, floor lenslets)


def calibrate(
    white: NumArray,
    target_images: Sequence[np.ndarray],
    target: Target,
    camera: Camera,
    *,
    dark: NumArray | None = None,
    order: int | str = "auto",
    z_order: int | None = None,
    uv_radius: FloatLike | None = None,
    name: str = "white image",
    min_dots: int = 5,
    view_kernel: str = "bilinear",
    centres: str = "auto",
    view_positions: bool = True,
) -> CalibrationResult:
    """Fit the lenslet grid to ``white`` and the DLFC polynomial to the dot-target images.

    Args:
        white: (H, W) white (flat-field) image, counts. target_images: one (H, W) image per
            position of ``target`` (``load_target``), in its order. camera: the nominal camera
            (lattice kind, magnification sign, parallax of the axis). dark: (H, W) dark image
            subtracted from every image. order, z_order: DLFC degrees (z_order None:
            ``default_z_order`` of the usable depths); ``order="auto"`` (default): 3 or 4,
            whichever predicts held-out dots better (``_order.choose_order``; a distorting
            main lens needs 4). uv_radius: perspectives with
            u² + v² ≤ R² px (default min(5, 0.4 × microimage pitch)). name: the white image's
            name in messages. min_dots: fewest dots a view must show. view_kernel: how the
            target views are sampled (``lightfield.KERNELS``; stored in the calibration, which
            the surface stage uses to place its own views). ``"gaussian"`` averages ~6 pixels
            per view sample where bilinear takes 1–4: on the 14 px-per-lenslet Table-1 camera
            the dot centroids' noise, which is the reprojection RMS, drops by 30 % (hexagonal
            0.052 → 0.037); on 10.5 px microimages its taper reaches the views and nothing is
            gained (RESULTS.md, "Calibration RMS decomposed").

    ``view_positions``: also decode the target with the other kernels and measure where their
    views look from in the DLFC's (u, v) (``_view_positions``; what the surface stage places
    its Gaussian views by); False: the surface stage models it (``lightfield.footprint_uv``).

    ``centres``: the microimage centres decoded with, ``"lattice"`` (the lattice model's),
    ``"per lens"`` (each lens's own) or ``"auto"``: per lens where the measured centres leave
    the model by more than 0.1 px RMS and fit the dots better (``_centres``).

    Raises:
        CalibrationError (a ValueError) with the partial result.
    """
    if view_kernel not in KERNELS:
        raise CalibrationError(f"view_kernel must be one of {tuple(KERNELS)}, got {view_kernel!r}")
    auto = order == "auto"
    if not auto and not isinstance(order, int):
        raise CalibrationError(f"order must be an int (3 or 4) or 'auto', got {order!r}")
    order = 3 if auto else order
    if centres not in CENTRES:
        raise CalibrationError(f"centres must be one of {CENTRES}, got {centres!r}")
    white = _image(white, name)
    dark = None if dark is None else _image(dark, "dark image", white.shape)
    empty = Correspondences(np.zeros((0, 3)), np.zeros((0, 2)), np.zeros((0, 2)))
    partial = CalibrationResult(
        None,
        None,
        None,
        empty,
        np.zeros(0, bool),
        np.zeros((0, 2)),
        0.0,
        order,
        z_order or 0,
        tuple(
            DepthReport(str(f), z, None, 0, "not reached")
            for f, z in zip(target.files, target.z_mm, strict=True)
        ),
        view_kernel=view_kernel,
    )
    if len(target_images) != len(target.files):
        raise CalibrationError(
            f"{target.source}: {len(target_images)} images for {len(target.files)} positions",
            partial,
        )
    try:  # every image is checked before any work
        target_images = [
            _image(img, str(f), white.shape)
            for f, img in zip(target.files, target_images, strict=True)
        ]
    except CalibrationError as err:
        raise CalibrationError(str(err), partial._replace(message=str(err))) from None
    try:
        grid = fit_grid(white, dark, lattice=camera.lattice.kind, name=name)
    except ValueError as err:
        msg = str(err) if name in str(err) else f"{name}: {err}"
        raise CalibrationError(msg, partial._replace(message=msg)) from None
    radius = float(uv_radius) if uv_radius is not None else min(5.0, 0.4 * float(grid.pitch_px))
    if not radius >= 1:
        raise CalibrationError(
            f"uv_radius must be at least 1 px, got {radius}", partial._replace(grid=grid)
        )
    partial = partial._replace(uv=view_grid(radius), radius=radius)
    offset = lens_offset_px(grid)
    tried = {
        "lattice": ("lattice",),
        "per lens": ("per lens",),
        "auto": ("lattice", "per lens") if offset > PER_LENS_PX else ("lattice",),
    }[centres]
    grids = [(c, grid if c == "lattice" else per_lens_grid(grid)) for c in tried]
    fits, first_error = [], None
    for which, g in grids:  # per-lens centres only if they fit the dots better (_centres)
        try:
            res = _measure(
                g, partial, white, dark, target_images, target, camera, min_dots, z_order
            )
        except CalibrationError as err:
            first_error = first_error or err
            continue
        fits.append(res._replace(centres=which, lens_offset_px=offset))
    if not fits:
        raise first_error
    tried = tuple((r.centres, float(r.report.rms)) for r in fits)
    best = min(fits, key=lambda r: r.report.rms)._replace(tried=tried)
    best = select_order(best, target, z_order) if auto else best
    if not view_positions:
        return best
    return _measure_view_positions(best, white, dark, target_images, target, camera, min_dots)


def select_order(
    result: CalibrationResult, target: Target, z_order: int | None = None
) -> CalibrationResult:
    """``result`` refitted at the order of the lower held-out RMS over its inlier dots (the
    lowest order where they do not span the lenslet grid: ``choose_order``'s ``field``), with
    the held-out table in ``order_cv``: what ``calibrate(order="auto")`` does after its fit at
    order 3. ``z_order``: as ``calibrate``'s (None: each order's default)."""
    keep, c, aspect = ~result.outliers, result.correspondences, result.report.aspect
    n_t, n_s = np.shape(result.grid.centers)[:2]
    order, zo, table = choose_order(
        c.xyz[keep], c.uv[keep], c.st[keep], aspect=aspect, z_order=z_order, field=(n_s, n_t)
    )
    if (order, zo) != (result.order, result.z_order):
        result = _fit(result._replace(order=order, z_order=zo), target, aspect)
    return result._replace(order_cv=table)


def _correspondences(grid, uv, kernel, white, dark, images, target, camera, min_dots):
    """Every target image decoded on ``grid`` with ``kernel``, its dots found and indexed:
    the per-depth reports and all correspondences."""
    geo = view_geometry(camera, grid)
    wv = np.asarray(perspective_views(white, grid, uv, dark=dark)[0])
    lit = wv > _WHITE_FLOOR * wv.mean()
    depths, corr = [], []
    for f, z, img in zip(target.files, target.z_mm, images, strict=True):
        views, st = perspective_views(img, grid, uv, dark=dark, white=white, kernel=kernel)
        c, diag = view_correspondences(
            np.asarray(views),
            np.asarray(st),
            uv,
            z,
            pitch_mm=target.pitch_mm,
            axis_st=geo.axis_st,
            shifts=axis_shift(camera, z, uv),
            sign=geo.sign,
            aspect=geo.aspect,
            lit=lit,
            dark_dots=target.dark_dots,
            min_dots=min_dots,
        )
        dropped = "" if c.xyz.shape[0] else f"no usable view ({first_reason(diag, uv)})"
        depths.append(DepthReport(str(f), float(z), diag, int(c.xyz.shape[0]), dropped))
        corr.append(c)
    return depths, Correspondences.concat(corr)


def _measure_view_positions(result, white, dark, images, target, camera, min_dots):
    """``result`` with ``view_positions``: for each kernel other than its own, where that
    kernel's views of ``report.views`` look from in the DLFC's (u, v) (``_view_positions``)."""
    out = []
    for kernel in KERNELS:
        if kernel == result.view_kernel:
            continue
        views = np.asarray(result.report.views)  # the file's report/views: those fitted
        try:
            _, c = _correspondences(
                result.grid, result.uv, kernel, white, dark, images, target, camera, min_dots
            )
            pos, _ = fit_view_positions(result.dlfc, c, views, aspect=result.report.aspect)
        except ValueError:  # not measurable: the surface stage models it (bundle_uv)
            pos = np.full(views.shape, np.nan)
        out.append((kernel, pos))
    return result._replace(view_positions=tuple(out))


def _measure(grid, partial, white, dark, images, target, camera, min_dots, z_order):
    """Decode every target image on ``grid``, find and index its dots, fit the DLFC."""
    depths, c = _correspondences(
        grid, partial.uv, partial.view_kernel, white, dark, images, target, camera, min_dots
    )
    result = partial._replace(
        grid=grid,
        correspondences=c,
        outliers=np.zeros(len(c.xyz), bool),
        depths=tuple(depths),
        aperture_radius_px=float(aperture_radius(white if dark is None else white - dark, grid)),
    )
    n_used = len({d.z_mm for d in depths if not d.dropped})
    order = partial.order
    z_order = default_z_order(order, n_used) if z_order is None else int(z_order)
    result = result._replace(z_order=z_order)
    need = max(order, z_order) + 1
    if n_used < need and any(d.dropped for d in depths):  # else fit_dlfc says what is missing
        msg = failure_message(target, depths, partial.uv, n_used, need, order, z_order)
        raise CalibrationError(msg, result._replace(message=msg))
    return _fit(result, target, view_geometry(camera, grid).aspect)


def provenance_inputs(white, target: Target, camera, dark=None) -> dict:
    """The ``inputs`` of ``save_calibration`` for these files: role → path (checksummed there)."""
    out = {
        "white": white,
        "target": target.source,
        "camera": camera,
        **{f"position[{i}]": f for i, f in enumerate(target.files)},
    }
    return out if dark is None else {**out, "dark": dark}


def _fit(result: CalibrationResult, target: Target, aspect: float) -> CalibrationResult:
    c = result.correspondences
    keep = np.ones(len(c.xyz), bool)
    try:
        for _ in range(2):
            model, report = fit_dlfc(
                c.xyz[keep],
                c.uv[keep],
                c.st[keep],
                order=result.order,
                z_order=result.z_order,
                aspect=aspect,
            )
            err = report.errors()
            bad = err > max(_OUTLIER[0] * np.median(err), _OUTLIER[1])
            if not bad.any():
                break
            keep[np.flatnonzero(keep)[bad]] = False
    except IllConditionedFit as e:
        used = ", ".join(f"{d.z_mm:+.3f}" for d in result.depths if not d.dropped)
        msg = f"{target.source}: {e} (usable depths z = {used} mm; see the dropped views per depth)"
        raise CalibrationError(msg, result._replace(message=msg)) from None
    points = {z: int(n) for z, n in zip(report.depths, report.points_per_depth, strict=True)}
    depths = tuple(d._replace(points=points.get(round(d.z_mm, 6), 0)) for d in result.depths)
    return result._replace(dlfc=model, report=report, outliers=~keep, depths=depths)


def _image(a, name: str, shape: tuple[int, int] | None = None) -> np.ndarray:
    a = np.asarray(a, np.float32)
    if a.ndim != 2 or (shape is not None and a.shape != shape):
        want = "a 2D image" if shape is None else f"the white image's shape {shape}"
        raise CalibrationError(f"{name}: image shape {a.shape}, expected {want}")
    if not np.isfinite(a).all():
        raise CalibrationError(
            f"{name}: {int((~np.isfinite(a)).sum())} pixels are NaN or infinite; "
            "give the recorded image"
        )
    return a
