"""2D multipass PIV on real image pairs we did not render (``../shared/data/pivlab_pairs``: the
PIVlab examples, a Kármán street in an 8-bit BMP and a JPEG jet with particle-free regions).
No truth ships with them, so our ``piv2d`` is compared with OpenPIV's ``windef`` (an
independent implementation) on the same 64 → 32 px passes at 50 % overlap."""

import contextlib
import io

import jax.numpy as jnp
import numpy as np
import pytest
from scipy.interpolate import griddata
from skimage import io as skio

from lffsi_jax.correlate import piv2d

WINDOWS, OVERLAPS = (64, 32), (32, 16)

# pair, min valid fraction, min median |dx| (a zero field must fail), max median / p90 |ours −
# OpenPIV| px per component. Measured: Kármán valid 0.993, median |dx| 1.78 px, difference
# median 0.023 / 0.034, p90 0.10 / 0.15; jet valid 0.908, median |d| 0.27 / 0.31, difference
# median 0.035 / 0.035, p90 0.24 / 0.24.
PAIRS = [
    (("PIVlab_Karman_01.bmp", "PIVlab_Karman_02.bmp"), 0.97, 1.0, 0.06, 0.3),
    (("Jet_0001A.jpg", "Jet_0001B.jpg"), 0.85, 0.15, 0.07, 0.4),
]


def _gray(path):
    img = skio.imread(path).astype(np.float32)
    return img.mean(-1) if img.ndim == 3 else img


def _openpiv(a, b):
    """OpenPIV windef displacement (drow, dcol) px at its window centres (row, col)."""
    openpiv = pytest.importorskip("openpiv.windef")
    s = openpiv.PIVSettings()
    s.windowsizes, s.overlap, s.num_iterations = WINDOWS, OVERLAPS, len(WINDOWS)
    s.show_plot = s.save_plot = False
    with contextlib.redirect_stdout(io.StringIO()):
        x, y, u, v = openpiv.simple_multipass(a, b, s)[:4]
    rows = a.shape[0] - np.asarray(y).ravel()  # OpenPIV: y up, v = −drow
    return np.stack([rows, np.asarray(x).ravel()], -1), np.stack([-v.ravel(), u.ravel()], -1)


@pytest.mark.parametrize(("files", "min_valid", "min_motion", "max_median", "max_p90"), PAIRS)
def test_piv2d_agrees_with_openpiv_on_real_pairs(
    shared_data, files, min_valid, min_motion, max_median, max_p90
):
    a, b = (_gray(shared_data / "pivlab_pairs" / f) for f in files)
    res = piv2d(jnp.asarray(a), jnp.asarray(b), WINDOWS, OVERLAPS)
    ours = np.asarray(res.displacement).reshape(-1, 2)
    where = np.asarray(res.positions).reshape(-1, 2)
    opos, odisp = _openpiv(a, b)
    ref = np.stack([griddata(opos, odisp[:, k], where, method="linear") for k in (0, 1)], -1)
    ok = np.isfinite(ref).all(1) & np.isfinite(ours).all(1)
    diff = np.abs(ours[ok] - ref[ok])
    print(files[0], np.median(diff, 0), np.percentile(diff, 90, 0), np.mean(np.asarray(res.valid)))
    assert ok.sum() > 1000
    assert np.mean(np.asarray(res.valid)) > min_valid
    assert np.max(np.median(np.abs(ours[ok]), 0)) > min_motion
    assert np.all(np.median(diff, 0) < max_median)
    assert np.all(np.percentile(diff, 90, 0) < max_p90)
