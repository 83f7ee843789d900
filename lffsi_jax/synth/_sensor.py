"""Sensor readout: shot and read noise, gain, black level, saturation, and the fixed pattern of
one sensor (PRNU, dark-signal non-uniformity, column/row offsets, hot and dead pixels).

NumPy on the host: the readout draws from a ``numpy.random.Generator``; the fixed pattern is
drawn once per data set from its own seed, so it is the same in every image of the set.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from jaxtyping import ArrayLike, Float

from lffsi_jax._types import FloatLike, NumArray

_PATTERN_SALT = 0x5E25  # seed stream of the fixed pattern, apart from the readout noise


@dataclass(frozen=True)
class SensorPattern:
    """The fixed pattern of one sensor, shape (H, W) each; ``None`` = absent.

    Attributes:
        gain: per-pixel photo-response (1 + PRNU), multiplies the signal before shot noise.
        offset: per-pixel dark offset (DSNU + column + row offsets), counts, on the black level.
        hot: pixels stuck at the saturation level (bool).
        dead: pixels that read 0 (bool).
    """

    gain: NumArray | None = None
    offset: NumArray | None = None
    hot: NumArray | None = None
    dead: NumArray | None = None


def sensor_pattern(
    shape: tuple[int, int],
    seed: int,
    *,
    prnu: FloatLike = 0.0,
    dsnu: FloatLike = 0.0,
    column: FloatLike = 0.0,
    row: FloatLike = 0.0,
    hot_fraction: FloatLike = 0.0,
    dead_fraction: FloatLike = 0.0,
) -> SensorPattern | None:
    """Draw a sensor's fixed pattern (reproducible from ``seed``); ``None`` if every term is 0.

    Args:
        shape: (H, W), px.
        prnu: σ of the per-pixel gain, a fraction (0.01 = 1 %).
        dsnu, column, row: σ of the per-pixel, per-column and per-row dark offsets, counts.
        hot_fraction, dead_fraction: fraction of pixels stuck high / at 0 (exact counts
            ``round(fraction·H·W)``, disjoint positions).
    """
    if not (prnu or dsnu or column or row or hot_fraction or dead_fraction):
        return None
    h, w = shape

    def draw(term):  # one stream per term: switching one on leaves the others in place
        return np.random.default_rng([_PATTERN_SALT, seed, term])

    gain = 1.0 + prnu * draw(0).standard_normal(shape) if prnu else None
    offset = None
    if dsnu or column or row:
        offset = (
            dsnu * draw(1).standard_normal(shape)
            + column * draw(2).standard_normal((1, w))
            + row * draw(3).standard_normal((h, 1))
        )
    n_hot, n_dead = round(hot_fraction * h * w), round(dead_fraction * h * w)
    pick = draw(4).choice(h * w, n_hot + n_dead, replace=False)
    hot = dead = None
    if n_hot:
        hot = np.zeros(h * w, bool)
        hot[pick[:n_hot]] = True
        hot = hot.reshape(shape)
    if n_dead:
        dead = np.zeros(h * w, bool)
        dead[pick[n_hot:]] = True
        dead = dead.reshape(shape)
    return SensorPattern(gain, offset, hot, dead)


def sensor_readout(
    image: Float[ArrayLike, "H W"],
    rng: np.random.Generator,
    *,
    bit_depth: int = 12,
    read_noise: FloatLike = 2.0,
    electrons_per_count: FloatLike = 1.0,
    offset: FloatLike = 0.0,
    gain: FloatLike = 1.0,
    saturation: int | None = None,
    pattern: SensorPattern | None = None,
) -> np.ndarray:
    """Counts → raw frame (uint16).

    The signal (× the pattern's gain) gets shot noise (Poisson in electrons, off when
    ``electrons_per_count`` is 0), Gaussian read noise (σ ``read_noise`` counts), both amplified
    by ``gain``; then the black level ``offset`` (+ the pattern's offsets), rounding, and clipping
    to [0, ``saturation``] (default and at most 2^bit_depth − 1). Hot pixels read the
    saturation level, dead pixels 0.
    """
    top = 2**bit_depth - 1 if saturation is None else min(int(saturation), 2**bit_depth - 1)
    img = np.asarray(image, dtype=np.float64).clip(0)
    if pattern is not None and pattern.gain is not None:
        img = img * pattern.gain.clip(0)
    if electrons_per_count > 0:
        img = rng.poisson(img * electrons_per_count) / electrons_per_count
    if gain == 1.0:
        img = img + offset + read_noise * rng.standard_normal(img.shape)
    else:
        img = gain * (img + read_noise * rng.standard_normal(img.shape)) + offset
    if pattern is not None and pattern.offset is not None:
        img = img + pattern.offset
    img = np.clip(np.rint(img), 0, top).astype(np.uint16)
    if pattern is not None and pattern.hot is not None:
        img[pattern.hot] = top
    if pattern is not None and pattern.dead is not None:
        img[pattern.dead] = 0
    return img


def dark_subtracted(raw: NumArray, dark: NumArray, dtype: str) -> np.ndarray:
    """``raw − dark`` per pixel as ``dtype`` (``"float32"`` or ``"int16"``): zero-mean in the
    background, negatives kept (12-bit and deeper differences fit int16 up to ±32767)."""
    diff = raw.astype(np.int32) - dark.astype(np.int32)
    if dtype == "int16":
        return np.clip(diff, -(2**15), 2**15 - 1).astype(np.int16)
    return diff.astype(np.float32)
