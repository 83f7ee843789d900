"""``unbias`` as a traced switch: a bool array gives the static choice's results bit for bit
(÷1 is exact; on unit values the corrected-neighbour step is a no-op), and on and off share one
program (``structure.BundleConfig.unbias`` uses it; ``test_structure_traces.py`` checks the
bundling program)."""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from lffsi_jax.correlate import (
    PIVSettings,
    _multipass,
    correlate_windows,
    find_peaks,
    pair_overlap,
    piv_stack,
    unbias_overlap,
)
from lffsi_jax.correlate._testing import particle_pair

ON, OFF = jnp.asarray(True), jnp.asarray(False)


def _same(x, y):
    for a, b in zip(jax.tree.leaves(x), jax.tree.leaves(y), strict=True):  # NaN equals NaN
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))


@pytest.mark.parametrize("ndim, subpixel", [(2, "gauss9"), (2, "gauss3"), (3, "gauss3")])
def test_traced_switch_gives_the_static_peaks(rng, ndim, subpixel):
    """Windows of broad particles shifted by up to ±6 px, and pure noise (border and invalid
    peaks among them): every field equals the static choice's; on and off differ."""
    window = (16,) * ndim if ndim == 2 else (8,) * ndim
    n = 24 if ndim == 2 else 6
    a, b = particle_pair(
        (n * window[0], *window[1:]), np.array([2.7, -1.4, 0.6][:ndim]), rng, diameter=5.0
    )
    wa = a.reshape(n, *window)
    wb = np.concatenate([b.reshape(n, *window)[: n // 2], rng.normal(size=(n // 2, *window))])
    corr = correlate_windows(jnp.asarray(wa), jnp.asarray(wb), ndim=ndim, weighting="blackman")
    ov = pair_overlap(window, "blackman")
    kw = dict(ndim=ndim, subpixel=subpixel)
    static = {True: find_peaks(corr, overlap=ov, **kw), False: find_peaks(corr, **kw)}
    for flag, traced in ((True, ON), (False, OFF)):
        _same(find_peaks(corr, overlap=unbias_overlap(ov, traced), **kw), static[flag])
    assert unbias_overlap(ov, False) is None
    v = np.asarray(static[True].valid)
    assert v.sum() >= n // 3  # the particle windows give valid peaks
    moved = np.abs(np.asarray(static[True].shift) - np.asarray(static[False].shift))[v]
    assert moved.max() > 0.05  # the correction moves the fits: the two settings differ


def test_piv_stack_on_and_off_share_one_program(monkeypatch, rng):
    """One 16-px pass (correlation, peaks, median test; later passes run the same peak code) of
    a 48×64 pair against 2 views."""
    true = np.array([1.6, -2.3])
    a, b = particle_pair((48, 64), true, rng, diameter=4.0, density=0.03)
    ref, stack = jnp.asarray(a), jnp.asarray(np.stack([b, np.roll(b, 1, 1)]))
    kw = dict(windows=(16,), overlaps=(8,), weighting="blackman", subpixel="gauss9")
    static = {f: piv_stack(ref, stack, unbias=f, **kw) for f in (True, False)}
    counted = eqx.debug.assert_max_traces(_multipass._piv, max_traces=1)
    monkeypatch.setattr(_multipass, "_piv", counted)  # traced once for both settings
    for flag, traced in ((True, ON), (False, OFF)):
        _same(piv_stack(ref, stack, unbias=traced, **kw), static[flag])
    d = {f: np.asarray(static[f].displacement) for f in static}
    truth = np.stack([true, true + np.array([0.0, 1.0])])[
        :, None, None
    ]  # the second view rolled 1 px
    assert np.abs(d[True][:, 1:-1, 1:-1] - truth).max() < 0.2  # not a trivial field
    assert np.abs(d[True] - d[False]).max() > 1e-3


def test_unbias_must_be_a_scalar_bool():
    assert PIVSettings(unbias=np.bool_(False)).unbias is False
    assert isinstance(PIVSettings(unbias=ON).unbias, jnp.ndarray)
    with pytest.raises(ValueError, match="unbias must be a bool or a scalar bool array"):
        PIVSettings(unbias=jnp.ones(2, bool))
