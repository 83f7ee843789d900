"""Cache-blocked correlation of a whole 2D window grid: cut, correlate and fit the peaks of a
chunk of windows at a time.

``extract_windows`` + ``correlate_windows`` + ``find_peaks`` on a full grid stream several
window-stack-sized arrays (4× the image at 50 % overlap) through memory, one pass per step; on
CPU that traffic, not the arithmetic, sets the time (measured 1.5–2× slower). Here a
``lax.map`` walks over chunks of about ``_CHUNK`` window pixels, so each chunk's windows,
spectra and maps stay in cache. The correlation maps are left unnormalised: the normalisation
(a positive factor per window) is applied to the peak values only, the subpixel fits being
ratio-invariant. Results equal the unchunked path to float32 rounding.

Under ``vmap`` (e.g. ``piv_stack`` over views, ``lax.map(batch_size=)``) the correlation and
peak fit of each mapped pair run one after another (``batch_invariant``): a batched FFT's
rounding depends on how many transforms it holds and where a map sits among them (1 ulp), and
the peak search's integer maximum, neighbour step and fit fallback turn that into different
results (one 16-px pass of 60×40-lenslet speckle views: shifts by 4e-6 px, SNR by 2e-3). Each
call then sees the shapes of an unbatched one, so results do not depend on the batch size.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
from jax import custom_batching, lax

from lffsi_jax.correlate._fft import correlate_raw
from lffsi_jax.correlate._peak import Peaks, locate_peaks
from lffsi_jax.correlate._windows import WindowGrid

_CHUNK = 1 << 20  # window pixels per chunk and image (4 MB); measured best for 16-64 px windows


def batch_invariant(fn):
    """``fn`` (positional array arguments, a pytree of arrays out), whose ``vmap`` maps the
    calls one after another (``lax.map``) instead of batching them, so every call sees the
    shapes of an unbatched one and gives the same bits whatever the batch (module doc)."""
    f = custom_batching.custom_vmap(fn)

    @f.def_vmap
    def _rule(axis_size, in_batched, *args):
        def one(xs):
            it = iter(xs)
            return f(*(next(it) if b else a for a, b in zip(args, in_batched, strict=True)))

        out = lax.map(one, [a for a, b in zip(args, in_batched, strict=True) if b])
        return out, jax.tree.map(lambda _: True, out)

    return f


def grid_peaks(a, b, grid: WindowGrid, *, weighting, subpixel, exclusion, overlap) -> Peaks:
    """Peaks of the correlation of every window pair of ``grid`` (2D): fields ``(*counts, ...)``,
    as ``find_peaks(correlate_windows(extract_windows(a, grid), extract_windows(b, grid)))``."""
    wy, wx = grid.window
    n = grid.n_windows
    n_chunks = -(-n // max(1, _CHUNK // (wy * wx)))
    batch = -(-n // n_chunks)  # equal chunks: the overlap of the last one is < n_chunks windows

    @batch_invariant
    def peaks(wa, wb, *ov):
        corr, scale = correlate_raw(wa, wb, ndim=2, weighting=weighting)
        return locate_peaks(
            corr,
            scale,
            ndim=2,
            subpixel=subpixel,
            exclusion=exclusion,
            overlap=ov[0] if ov else None,
        )

    ov = () if overlap is None else (jnp.asarray(overlap, jnp.float32),)

    def chunk(o):
        wa = jax.vmap(lambda o: lax.dynamic_slice(a, (o[0], o[1]), (wy, wx)))(o)
        wb = jax.vmap(lambda o: lax.dynamic_slice(b, (o[0], o[1]), (wy, wx)))(o)
        return peaks(wa, wb, *ov)

    # chunk k holds windows k*batch ... (the last one is moved back to end at the last window)
    first = np.minimum(np.arange(n_chunks) * batch, n - batch)
    origins = grid.origins()[first[:, None] + np.arange(batch)[None, :]]  # (n_chunks, batch, 2)
    res = lax.map(chunk, jnp.asarray(origins))
    tail = n - (n_chunks - 1) * batch

    def join(x):
        head = x[:-1].reshape(-1, *x.shape[2:])
        return jnp.concatenate([head, x[-1, batch - tail :]], 0).reshape(*grid.counts, *x.shape[2:])

    return jax.tree.map(join, res)
