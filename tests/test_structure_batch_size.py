"""The disparities do not depend on how the views are batched (issue 15.2, BATCH).

Batched FFTs and matrix products round differently with the number of transforms they hold
and a map's place among them (1 ulp), and the peak search (integer maximum, neighbour step,
fit fallback) and the median test turn that into different disparities: before the fix,
``measure_disparities`` with ``batch_size`` 1, 2, 3 or None differed here (the SNR by 1e-3;
the disparities of 80 pairs of 120×160 px by 5.6e-4 px). Now every view runs as one unbatched
call, so all batch sizes agree to float32 rounding.
"""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy import ndimage

from lffsi_jax.structure import measure_disparities

_KW = dict(windows=(16, 16), overlaps=(8, 8))


@pytest.fixture(scope="module")
def pair():
    """A 40×56 px speckle reference and 5 views shifted by up to 1.7 px (Fourier shift), and
    the disparities of every view at once (``batch_size=None``)."""
    rng = np.random.default_rng(3)
    img = ndimage.gaussian_filter(rng.uniform(size=(40, 56)) ** 8, 1.5)
    shifts = np.array([[0.4, -0.9], [-1.2, 0.3], [0.8, 1.1], [-0.5, -1.7], [1.3, 0.6]])
    f = np.fft.fft2(img)
    views = np.stack([np.real(np.fft.ifft2(ndimage.fourier_shift(f, s))) for s in shifts])
    ref, views = img.astype(np.float32), views.astype(np.float32)
    return ref, views, shifts, measure_disparities(ref, views, batch_size=None, **_KW)


def test_whole_batch_measures_the_shifts(pair):
    """The reference result is a real measurement (a zero or unprocessed one fails): interior
    windows read the applied shift (Δs, Δt) = (col, row) to 0.05 px."""
    _, _, shifts, full = pair
    d = np.asarray(full.disparity)
    ok = np.asarray(full.valid)
    assert ok.mean() > 0.5
    err = np.where(ok[..., None], d - shifts[None, :, ::-1], np.nan)
    assert np.nanmedian(np.abs(err)) < 0.05


@settings(max_examples=3, deadline=None)
@given(batch=st.sampled_from([1, 2, 3]))
def test_disparities_independent_of_batch_size(pair, batch):
    """Every field equals the all-at-once result to float32 rounding (3 leaves a remainder
    batch, a one-view ``vmap`` XLA compiles apart: a few ulps, 6.6e-7 px measured)."""
    ref, views, _, full = pair
    part = measure_disparities(ref, views, batch_size=batch, **_KW)
    for name in ("st", "disparity", "snr", "strength", "valid", "texture"):
        np.testing.assert_allclose(
            np.asarray(getattr(part, name)),
            np.asarray(getattr(full, name)),
            # the SNR divides by a second peak ~1/150 of the first: its ulps grow as much
            # (7e-6 relative measured on a loaded machine)
            rtol=2e-5 if name == "snr" else 2e-6,
            atol=1e-6,
            err_msg=name,
        )
