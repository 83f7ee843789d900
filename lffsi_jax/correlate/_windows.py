"""Interrogation-window grids with overlap and window extraction (2D images, 3D volumes).

A grid is static (numpy / Python ints): it fixes the shapes of everything downstream. Window
``i`` along axis ``k`` starts at pixel ``offset[k] + i * step[k]`` and its centre, the position
the measured displacement is attributed to, is ``start + (window[k] - 1) / 2`` in pixel-index
coordinates (pixel ``j`` covers ``[j - 0.5, j + 0.5]``). The grid is centred in the image: the
unused margin is split evenly between both ends.
"""

from __future__ import annotations

import dataclasses

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jax import lax
from jaxtyping import ArrayLike, Float, Int


def as_tuple(value: int | tuple[int, ...], ndim: int, name: str) -> tuple[int, ...]:
    """``value`` as an ``ndim``-tuple of Python ints (an int is repeated on every axis)."""
    if isinstance(value, int | np.integer):
        return (int(value),) * ndim
    out = tuple(int(v) for v in value)
    if len(out) != ndim:
        raise ValueError(
            f"{name} has {len(out)} entries but the data is {ndim}-D; give one int "
            f"(same on every axis) or {ndim} ints"
        )
    return out


@dataclasses.dataclass(frozen=True)
class WindowGrid:
    """Static description of a regular grid of (overlapping) interrogation windows.

    Attributes (all per array axis, in array-axis order: 2D ``(row=y, col=x)``, 3D ``(z, y, x)``):
        shape: image/volume shape, px.
        window: window size, px.
        step: window spacing, px (``window - overlap``).
        counts: number of windows.
        offset: start pixel of the first window.
    """

    shape: tuple[int, ...]
    window: tuple[int, ...]
    step: tuple[int, ...]
    counts: tuple[int, ...]
    offset: tuple[int, ...]

    @property
    def ndim(self) -> int:
        return len(self.shape)

    @property
    def n_windows(self) -> int:
        return int(np.prod(self.counts))

    def starts(self, axis: int) -> np.ndarray:
        """Start pixels of the windows along ``axis``, shape ``(counts[axis],)``."""
        return self.offset[axis] + self.step[axis] * np.arange(self.counts[axis])

    def centres(self, axis: int) -> np.ndarray:
        """Window-centre coordinates along ``axis`` (px, float64), shape ``(counts[axis],)``."""
        return self.starts(axis) + (self.window[axis] - 1) / 2.0

    def positions(self) -> np.ndarray:
        """Window centres, shape ``(*counts, ndim)`` (px, array-axis order)."""
        return np.stack(
            np.meshgrid(*[self.centres(k) for k in range(self.ndim)], indexing="ij"), -1
        )

    def origins(self) -> np.ndarray:
        """Window start pixels, shape ``(n_windows, ndim)`` int32, C order over the grid."""
        grids = np.meshgrid(*[self.starts(k) for k in range(self.ndim)], indexing="ij")
        return np.stack([g.ravel() for g in grids], -1).astype(np.int32)


def window_grid(
    shape: tuple[int, ...], window: int | tuple[int, ...], overlap: int | tuple[int, ...] = 0
) -> WindowGrid:
    """Grid of windows of size ``window`` overlapping by ``overlap`` px, centred in ``shape``."""
    shape = tuple(int(s) for s in shape)
    ndim = len(shape)
    win = as_tuple(window, ndim, "window")
    ovl = as_tuple(overlap, ndim, "overlap")
    for k in range(ndim):
        if not 4 <= win[k] <= shape[k]:
            raise ValueError(
                f"window {win} does not fit the data shape {shape} (axis {k}); "
                "use windows of at least 4 px and at most the data size"
            )
        if not 0 <= ovl[k] < win[k]:
            raise ValueError(
                f"overlap {ovl} must satisfy 0 <= overlap < window {win} on every axis"
            )
    step = tuple(w - o for w, o in zip(win, ovl, strict=True))
    counts = tuple((s - w) // st + 1 for s, w, st in zip(shape, win, step, strict=True))
    offset = tuple(
        (s - (w + (n - 1) * st)) // 2 for s, w, st, n in zip(shape, win, step, counts, strict=True)
    )
    return WindowGrid(shape, win, step, counts, offset)


@eqx.filter_jit
def extract_windows(image: Float[ArrayLike, "..."], grid: WindowGrid) -> Float[ArrayLike, "..."]:
    """All windows of ``grid`` cut from ``image``: shape ``(*grid.counts, *grid.window)``.

    One XLA gather of whole windows (a batched ``dynamic_slice`` at the static grid origins);
    no Python loop over windows. (An open-mesh advanced-indexing gather is ~5× slower on CPU:
    it materialises one index per pixel.)
    """
    if tuple(image.shape) != grid.shape:
        raise ValueError(
            f"image shape {tuple(image.shape)} does not match the grid's {grid.shape}; "
            "build the grid with window_grid(image.shape, ...)"
        )
    wins = extract_at(image, jnp.asarray(grid.origins()), grid.window)
    return wins.reshape(*grid.counts, *grid.window)


@eqx.filter_jit
def extract_at(
    image: Float[ArrayLike, "*shape"], origins: Int[ArrayLike, "n ndim"], window: tuple[int, ...]
) -> Float[ArrayLike, "n ..."]:
    """Windows of size ``window`` starting at ``origins`` (int, px): shape ``(n, *window)``.

    A batched ``dynamic_slice`` (one XLA gather); used for chunked processing (``lax.map``),
    where only a subset of the windows is held in memory at once. Origins are clamped so the
    window stays inside the image.
    """
    return jax.vmap(lambda o: lax.dynamic_slice(image, tuple(o), window))(origins)
