"""``order="auto"`` (``calib/_order.py``): the held-out RMS of whole dots chooses the DLFC
order — cubic for an undistorted camera, quartic for a distorting main lens — on exact
projections with the dot-centroid noise of a real calibration."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from lffsi_jax.calib import view_grid
from lffsi_jax.calib._dlfc import fit_dlfc
from lffsi_jax.calib._order import choose_order, held_out_rms, spans_field
from lffsi_jax.optics import crop, imperx_b6620, project

BASE = crop(imperx_b6620(), 56, 42)
DEPTHS = (-15.0, -10.0, -5.0, 0.0, 5.0, 10.0, 15.0)


def _dots(camera, noise=0.03, seed=0):
    """Correspondences of a 1 mm dot grid over the field at 7 depths in the views of |uv| ≤ 3 px,
    st + N(0, noise) lenslets per axis (≈ 10 000 observations)."""
    gx, gy = np.meshgrid(np.arange(-4.2, 4.21, 1.0), np.arange(-3.2, 3.21, 1.0))
    uv = view_grid(3.0)
    xyz = np.concatenate(
        [np.stack([gx.ravel(), gy.ravel(), np.full(gx.size, z)], 1) for z in DEPTHS]
    )
    st = np.asarray(
        jax.vmap(lambda u: jax.vmap(project, (None, 0, None))(camera, jnp.asarray(xyz), u))(
            jnp.asarray(uv, jnp.float32)
        ),
        np.float64,
    )  # (K, n, 2)
    lat = camera.lattice
    inside = (st[..., 0] > 1) & (st[..., 0] < lat.n_s - 2) & (st[..., 1] > 1)
    inside &= st[..., 1] < lat.n_t - 2
    k, i = np.nonzero(inside)
    st = st[k, i] + np.random.default_rng(seed).normal(0, noise, (len(k), 2))
    return xyz[i], uv[k], st


@pytest.mark.parametrize(("k1", "want"), [(0.0, 3), (2e-3, 4)])
def test_held_out_dots_choose_the_order(k1, want):
    cam = BASE.replace(distortion=(k1, 0.0)) if k1 else BASE
    xyz, uv, st = _dots(cam)
    order, z_order, table = choose_order(xyz, uv, st)
    cv = dict(table)
    assert order == want, cv
    assert z_order == (5 if want == 3 else 0)  # 7 depths: the cubic's default depth terms
    # measured: cubic 0.04249 / quartic 0.04267 without distortion, 0.04372 / 0.04253 with it
    # (on the robustness matrix's calibration of this lens: 0.0482 / 0.0456)
    if k1:
        assert cv[4] < 0.985 * cv[3]
    # the held-out RMS is honest: never below the fit's own RMS, and near the noise
    _, rep = fit_dlfc(xyz, uv, st, order=order, z_order=z_order)
    assert rep.rms <= cv[order] < 0.03 * np.sqrt(2) * 1.1


def test_held_out_rms_reports_an_undeterminable_fold():
    xyz, uv, st = _dots(BASE)
    two = np.isin(xyz[:, 2], (-5.0, 5.0))  # 2 depths cannot fix a cubic in z
    assert held_out_rms(xyz[two], uv[two], st[two], order=3, z_order=0) == float("inf")


def test_a_card_smaller_than_the_view_keeps_the_lowest_order():
    """The held-out dots all lie on the card, so they cannot see a quartic's extrapolation
    beyond it: where the dots span under ``SPAN`` of the lenslet grid, auto keeps order 3 even
    where the card's own held-out dots choose 4 (k1 = 5e-3 mm⁻²: cubic 0.0439, quartic 0.0434
    on the central 60 % of the grid; without ``field`` the quartic wins)."""
    cam = BASE.replace(distortion=(5e-3, 0.0))
    xyz, uv, st = _dots(cam)
    field = (cam.lattice.n_s, cam.lattice.n_t)
    assert spans_field(st, field) and choose_order(xyz, uv, st, field=field)[0] == 4
    mid = np.asarray(field, float) / 2
    card = np.all(np.abs(st - mid) < 0.3 * np.asarray(field, float), axis=1)
    xyz, uv, st = xyz[card], uv[card], st[card]
    assert not spans_field(st, field)
    assert choose_order(xyz, uv, st)[0] == 4  # what the held-out dots alone would pick
    order, z_order, table = choose_order(xyz, uv, st, field=field)
    assert order == 3 and z_order == 5 and {o for o, _ in table} == {3, 4}
