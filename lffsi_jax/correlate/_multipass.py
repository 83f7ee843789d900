"""Multigrid iterative window-deformation PIV (Scarano & Riethmüller 2000), 2D and 3D.

Each pass (a static window/overlap config; shapes differ between passes, so the passes are
unrolled at trace time inside one jitted function):

1. resample the previous pass's validated field to every pixel and to the new window
   centres (separable interpolation matrices);
2. deform both images by ±half the predictor (or the second image by all of it);
3. cut all windows, correlate them (batched rfftn/irfftn), fit the peaks; in 2D in cache-sized
   chunks of windows (``_gridcorr``), which is 1.5-2x faster on CPU than whole-grid arrays;
4. displacement = predictor at the centre + measured residual;
5. normalised median test, then replacement of outliers by the median of valid neighbours.

The first pass has no predictor and correlates the raw images. The same code path serves 2D
images and 3D volumes; all of it is vectorised over windows (optionally in chunks via
``lax.map`` to bound memory for large volumes).
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jax import lax
from jaxtyping import ArrayLike, Bool, Float

from lffsi_jax._devices import device_map
from lffsi_jax.correlate._deform import deform_padded, interp_matrix, padded_source, resample
from lffsi_jax.correlate._fft import correlate_raw, pair_overlap
from lffsi_jax.correlate._gridcorr import grid_peaks
from lffsi_jax.correlate._peak import Peaks, locate_peaks, unbias_overlap
from lffsi_jax.correlate._piv_settings import PIVSettings, piv_settings
from lffsi_jax.correlate._validate import normalized_median_test, replace_outliers
from lffsi_jax.correlate._windows import WindowGrid, extract_windows, window_grid


class PIVResult(eqx.Module):
    """Vector field of one image/volume pair (grid shape ``*g``; ``ndim`` = 2 or 3).

    positions: ``(*g, ndim)`` window centres, px (pixel-index coordinates, array-axis order:
        2D ``(row=y, col=x)``, 3D ``(z, y, x)``).
    displacement: ``(*g, ndim)`` displacement from image a to image b, px, same axis order;
        outliers are replaced (see ``replaced``).
    snr: ``(*g,)`` correlation peak ratio of the final pass (0 where the peak was invalid).
    strength: ``(*g,)`` normalised correlation peak height of the final pass.
    valid: ``(*g,)`` the final-pass peak was valid and passed the median test.
    replaced: ``(*g,)`` the vector is an interpolated replacement (``~valid``).
    """

    positions: Float[ArrayLike, "*g ndim"]
    displacement: Float[ArrayLike, "*g ndim"]
    snr: Float[ArrayLike, "*g"]
    strength: Float[ArrayLike, "*g"]
    valid: Bool[ArrayLike, "*g"]
    replaced: Bool[ArrayLike, "*g"]


def _unfused(fn, token, *args):
    """``fn(*args)``, computed as its own XLA computation and materialised.

    Without this, XLA's CPU fusion inlines the image warp (a gather-sum) into the window
    gather that consumes it, recomputing every interpolation once per overlapping window
    (4× in 2D, 8× in 3D at 50 % overlap; measured 5× slower). Both branches of the
    conditional are ``fn``, so the (data-dependent, hence not constant-folded) predicate
    ``token == token`` never changes the result; ``token`` must not be batched under vmap.
    """
    return lax.cond(token == token, fn, fn, *args)


CHUNK_VOXELS = 1 << 19  # 3D windows per chunk on CPU: both windows, spectra, map ≈ 10 MB


def auto_window_batch(window: tuple[int, ...]) -> int:
    """Windows per chunk when ``window_batch`` is ``None`` (3D): on CPU about ``CHUNK_VOXELS``
    window voxels (32³: 16 windows, 48³: 4, 64³: 2), so each chunk's cut, FFTs and peak search
    stay in cache (measured: 1.7-1.8× less CPU time per 32³ or 48³ pass than whole-grid stacks
    streamed through memory, 1.15× for Table 2's four passes with their deformations; the
    same results to float rounding); other backends: every window at once."""
    if jax.default_backend() != "cpu":
        return np.iinfo(np.int32).max
    return max(1, CHUNK_VOXELS // int(np.prod(window)))


def _peaks_on_grid(
    a, b, grid: WindowGrid, ndim, weighting, subpixel, window_batch, exclusion, unbias
) -> Peaks:
    overlap = unbias_overlap(pair_overlap(grid.window, weighting), unbias)

    def peaks_of(wa, wb):  # maps left unnormalised: only the peak values are scaled
        corr, scale = correlate_raw(wa, wb, ndim=ndim, weighting=weighting)
        return locate_peaks(
            corr, scale, ndim=ndim, subpixel=subpixel, exclusion=exclusion, overlap=overlap
        )

    if ndim == 2 and window_batch is None:
        return grid_peaks(
            a, b, grid, weighting=weighting, subpixel=subpixel, exclusion=exclusion, overlap=overlap
        )
    if window_batch is None:
        window_batch = auto_window_batch(grid.window)
    if window_batch >= grid.n_windows:
        return peaks_of(extract_windows(a, grid), extract_windows(b, grid))
    origins = jnp.asarray(grid.origins())
    res = device_map(  # the chunks split over the devices (_devices)
        lambda o: peaks_of(
            lax.dynamic_slice(a, tuple(o), grid.window), lax.dynamic_slice(b, tuple(o), grid.window)
        ),
        origins,
        batch_size=window_batch,
    )
    return jax.tree.map(lambda x: x.reshape(*grid.counts, *x.shape[1:]), res)


def _smoother(n: int, smooth: bool) -> np.ndarray:
    """``n × n`` binomial [1, 2, 1] / 4 filter matrix, or identity.

    The end nodes are left as they are (a ghost node f[-1] = 2 f[0] - f[1] beyond each end), so
    linear fields pass unchanged: repeating the edge value instead pulls the end node a
    quarter of the grid-step gradient towards the interior, a displacement error of the
    border windows wherever the field has a gradient.
    """
    m = np.eye(n)
    if smooth and n >= 3:
        idx = np.arange(1, n - 1)
        m[idx, idx] = 0.5
        m[idx, idx - 1] = 0.25
        m[idx, idx + 1] = 0.25
    return m.astype(np.float32)


def _component_first(field, mats):
    """The components of ``resample(field, mats)``, as a list (no transposes, no stacking)."""
    if len(mats) == 2:  # M_y @ f @ M_x^T: two plain matmuls, output already row-major
        my, mxt = jnp.asarray(mats[0]), jnp.asarray(np.ascontiguousarray(mats[1].T))
        return [(my @ field[..., c]) @ mxt for c in range(field.shape[-1])]
    return [resample(field[..., c : c + 1], mats)[..., 0] for c in range(field.shape[-1])]


def _one_pass(a, b, src, token, prev, prev_grid, grid, order, s: PIVSettings, unbias):
    ndim = a.ndim
    predictor_order, smooth, symmetric = s.predictor_order, s.smooth, s.symmetric
    if prev is None:
        pred = jnp.zeros((*grid.counts, ndim), jnp.float32)
        da, db = a, b
    else:
        filt = [_smoother(prev_grid.counts[k], smooth) for k in range(ndim)]
        to_centres = [
            interp_matrix(prev_grid.centres(k), grid.centres(k), predictor_order) @ filt[k]
            for k in range(ndim)
        ]
        to_pixels = [
            interp_matrix(prev_grid.centres(k), np.arange(grid.shape[k]), predictor_order) @ filt[k]
            for k in range(ndim)
        ]
        pred = resample(prev, to_centres)
        da, db = _unfused(
            lambda pa, pb, d: deform_padded(
                pa,
                pb,
                a.shape,
                d,
                order=order,
                symmetric=symmetric,
                keep_a=None if order > 1 else a,
            ),
            token,
            *src,
            _component_first(prev, to_pixels),
        )
    pk = _peaks_on_grid(
        da, db, grid, ndim, s.weighting, s.subpixel, s.window_batch, s.exclusion, unbias
    )
    disp = pred + pk.shift  # NaN where the peak is invalid
    outlier, _ = normalized_median_test(
        disp, pk.valid, eps=s.median_eps, threshold=s.median_threshold
    )
    valid = pk.valid & ~outlier
    filled, ok = replace_outliers(disp, valid, n_iter=s.replace_iter)
    # Last resort where no valid neighbour exists: the predictor (later passes) or the median
    # of all valid vectors (first pass); zero when nothing at all is valid.
    if prev is None:
        axes = tuple(range(ndim))
        glob = jnp.nanmedian(jnp.where(valid[..., None], disp, jnp.nan), axis=axes)
        fallback = jnp.broadcast_to(jnp.where(jnp.isfinite(glob), glob, 0.0), disp.shape)
    else:
        fallback = pred
    disp = jnp.where(ok[..., None], filled, fallback)
    return disp, pk, valid


def _per_pass(order, n: int, ndim: int) -> tuple[int, ...]:
    if order is None:  # cheap intermediate passes, accurate last ones (see ``piv``)
        last = (3, 5) if ndim == 2 else (1, 3)
        orders = ((1,) * n + last)[-n:]
    else:
        orders = (order,) * n if isinstance(order, int) else tuple(order)
    if len(orders) != n:
        raise ValueError(f"order {order} must be an int or give one order per pass ({n} passes)")
    return orders


def _check(img_a, img_b, windows, overlaps, ndim):
    if img_a.ndim != ndim or img_a.shape != img_b.shape:
        raise ValueError(
            f"expected two {ndim}-D arrays of the same shape, got {img_a.shape} and {img_b.shape}"
        )
    return [window_grid(img_a.shape, w, o) for w, o in zip(windows, overlaps, strict=True)]


def _piv(img_a, img_b, grids, token, s: PIVSettings, predictor=None):
    a = img_a.astype(jnp.float32)
    b = img_b.astype(jnp.float32)
    orders = _per_pass(s.order, len(grids), a.ndim)
    unbias = True if s.unbias is None else s.unbias
    # Deformation samples the original images every pass: spline coefficients once per order.
    deformed = orders if predictor is not None else orders[1:]
    srcs = {o: (padded_source(a, o), padded_source(b, o)) for o in set(deformed)}
    prev, prev_grid = (None, None) if predictor is None else (predictor, grids[0])
    for i, grid in enumerate(grids):
        prev, pk, valid = _one_pass(
            a, b, srcs.get(orders[i]), token, prev, prev_grid, grid, orders[i], s, unbias
        )
        prev_grid = grid
    pos = jnp.asarray(grids[-1].positions(), jnp.float32)
    return PIVResult(pos, prev, pk.snr, pk.strength, valid, ~valid)


def _settings(settings, windows, overlaps, kw) -> PIVSettings:
    given = dict(kw)
    if windows is not None:
        given["windows"] = windows
    if overlaps is not None:
        given["overlaps"] = overlaps
    if settings is None and ("windows" not in given or "overlaps" not in given):
        raise ValueError(
            "piv needs windows and overlaps (one entry per pass), or settings=PIVSettings(...)"
        )
    return piv_settings(settings, **given)


def piv(
    img_a: Float[ArrayLike, "*shape"],
    img_b: Float[ArrayLike, "*_shape"],  # shape validated, with a message
    windows: tuple | None = None,
    overlaps: tuple | None = None,
    *,
    settings: PIVSettings | None = None,
    **kw,
) -> PIVResult:
    """Multipass window-deformation PIV of one pair of 2D images or 3D volumes.

    settings: a :class:`PIVSettings`; ``windows``, ``overlaps`` and any of its fields given as
    keywords replace its values (without ``settings``, ``windows`` and ``overlaps`` are needed):

    windows, overlaps: one entry per pass; each an int (same on every axis) or an ``ndim``
        tuple, px. E.g. ``(64, 32, 32)`` and ``(32, 16, 16)``.
    order: image interpolation for the deformation: 1 (multilinear), 3 or 5 (cubic or quintic
        B-spline); an int, or one per pass (the first pass is never deformed). ``None``: quintic
        for the last pass and cubic for the one before (3D: cubic, linear), linear before
        that; intermediate errors are re-measured by the later passes (2D 942×628, 64→32→16:
        RMS 0.0225 px at 0.73× the time of cubic everywhere, which gives 0.0263 px).
    predictor_order: interpolation of the vector field to pixels, 1 (linear) or 3 (Keys cubic).
    smooth: low-pass the predictor ([1, 2, 1]/4 per grid axis) before it deforms the images and
        is corrected (Schrijer & Scarano 2008): without it, predictor noise at the grid scale
        is not damped by the iterations (the window average of a 2-vector wavelength is ~0).
    symmetric: deform both images by ±half the predictor (else only image b).
    weighting: ``None`` or ``"blackman"`` window weighting.
    subpixel: ``"gauss3"``, ``"gauss9"`` (2D) or ``"parabolic"``.
    median_eps, median_threshold: normalised median test parameters (px, -); traced.
    replace_iter: sweeps of neighbour-median replacement.
    window_batch: windows per chunk (``lax.map``) to bound memory; ``None``: automatic (2D:
        chunks of about a million window pixels, kept in cache; 3D on CPU: chunks of about
        half a million voxels, ``auto_window_batch``; 3D on other backends: all at once).
    exclusion: half-width (px) of the main-peak box ignored when searching the second peak
        (peak-ratio SNR); about the particle/speckle image radius.
    unbias: divide the window-overlap factor (``pair_overlap``) out of the peak fit, removing
        the pull towards zero shift of the window edge and weighting (largest for broad
        peaks: large speckles, blurred images, and in the first, undeformed pass); None: on.
    """
    s = _settings(settings, windows, overlaps, kw)
    _check(img_a, img_b, s.windows, s.overlaps, img_a.ndim)
    return _piv_jit(img_a, img_b, s)


@eqx.filter_jit
def _piv_jit(img_a, img_b, s: PIVSettings) -> PIVResult:
    grids = _check(img_a, img_b, s.windows, s.overlaps, img_a.ndim)
    return _piv(img_a, img_b, grids, img_a.reshape(-1)[0], s)


def piv2d(
    img_a: Float[ArrayLike, "H W"],
    img_b: Float[ArrayLike, "_H _W"],  # shape validated, with a message
    windows: tuple = (64, 32, 32),
    overlaps: tuple = (32, 16, 16),
    **kw,
) -> PIVResult:
    """2D multipass PIV (see ``piv``); defaults 64→32→32 px windows at 50 % overlap."""
    if img_a.ndim != 2:
        raise ValueError(f"piv2d takes 2-D images, got shape {img_a.shape}; use piv3d for volumes")
    return piv(img_a, img_b, tuple(windows), tuple(overlaps), **kw)


def piv3d(
    vol_a: Float[ArrayLike, "D H W"],
    vol_b: Float[ArrayLike, "_D _H _W"],  # shape validated, with a message
    windows: tuple | None = None,
    overlaps: tuple | None = None,
    *,
    settings: PIVSettings | None = None,
    **kw,
) -> PIVResult:
    """3D multipass PIV of two volumes (see ``piv``); defaults (``PIVSettings``) 64→48→32→32
    voxels, 50 % overlap, displacements in voxels, axis order ``(z, y, x)``.

    The window-overlap correction is off by default in 3D (``unbias=False``; pass True to have
    it): plenoptic/tomographic particles are elongated along z (light-field MART: depth s.d.
    1.6–3.4 mm for 0.2 mm across at 49 views), their correlation peak is flatter along z than
    the overlap factor, and dividing by it makes the peak walk outwards about a voxel per pass
    (a pure 0.3 mm x shift read w = +0.24 mm after two passes, +0.49 after three; off:
    −0.001 mm). For compact particles it does not help in 3D either (d = 2.5 voxels, 16³
    windows: RMS 0.026–0.032 voxel on, 0.021–0.025 off)."""
    if vol_a.ndim != 3:
        raise ValueError(f"piv3d takes 3-D volumes, got shape {vol_a.shape}; use piv2d for images")
    if settings is None or settings.unbias is None:
        kw.setdefault("unbias", False)
    s = _settings(settings if settings is not None else PIVSettings(), windows, overlaps, kw)
    return piv(vol_a, vol_b, settings=s)


def piv_stack(
    reference: Float[ArrayLike, "*shape"],
    stack: Float[ArrayLike, "K ..."],
    windows: tuple | None = None,
    overlaps: tuple | None = None,
    *,
    batch_size: int | None = None,
    settings: PIVSettings | None = None,
    predictor: Float[ArrayLike, "K *_g ndim"] | None = None,  # shape validated, with a message
    **kw,
) -> PIVResult:
    """PIV of one reference image against each of ``K`` images (e.g. the centre perspective
    against every other perspective): every field of the result gains a leading ``K`` axis.

    batch_size: pairs processed at once (``lax.map``) to bound memory; ``None``: all K.
    predictor: optional ``(K, *g, ndim)`` displacement per pair on the first pass's window grid
        ``g``, px; the first pass then deforms the images by it like a later pass (e.g. a
        predictor from a multi-view search, for displacements beyond a quarter of the first
        window); ``None``: the first pass correlates the raw images.
    settings and other keywords as for ``piv``.
    """
    if stack.ndim != reference.ndim + 1 or stack.shape[1:] != reference.shape:
        raise ValueError(
            f"stack must be (K, *reference.shape) = (K, {reference.shape}), got {stack.shape}"
        )
    s = _settings(settings, windows, overlaps, kw)
    grids = _check(reference, stack[0], s.windows, s.overlaps, reference.ndim)
    want = (stack.shape[0], *grids[0].counts, reference.ndim)
    if predictor is not None and tuple(predictor.shape) != want:
        raise ValueError(
            f"predictor must be (K, *first-pass grid, ndim) = {want}, got {predictor.shape}"
        )
    return _piv_stack(
        reference,
        stack,
        s,
        stack.shape[0] if batch_size is None else int(batch_size),
        None if predictor is None else jnp.asarray(predictor, jnp.float32),
    )


@eqx.filter_jit
def _piv_stack(reference, stack, s: PIVSettings, batch_size: int, predictor=None) -> PIVResult:
    grids = _check(reference, stack[0], s.windows, s.overlaps, reference.ndim)
    token = reference.reshape(-1)[0]  # unbatched, see _unfused
    if predictor is None:
        return lax.map(lambda b: _piv(reference, b, grids, token, s), stack, batch_size=batch_size)
    return lax.map(
        lambda x: _piv(reference, x[0], grids, token, s, x[1]),
        (stack, predictor),
        batch_size=batch_size,
    )
