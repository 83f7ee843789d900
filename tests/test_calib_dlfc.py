"""DLFC polynomial: exact recovery, model error vs the ray model, conditioning errors."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from lffsi_jax.calib import IllConditionedFit, dlfc_map, exponents, fit_dlfc
from lffsi_jax.optics import crop, imperx_b6620, project

UV = np.array([(u, v) for u in range(-4, 5, 2) for v in range(-4, 5, 2)], float)


def _samples(rng, n, z_levels):
    xyz = np.stack([rng.uniform(-6, 6, n), rng.uniform(-4, 4, n), rng.choice(z_levels, n)], axis=1)
    uv = UV[rng.integers(0, len(UV), n)]
    return xyz, uv


def test_term_counts():
    # C(K+5, 5) monomials in 5 variables up to total order K
    assert [exponents(k).shape[0] for k in (1, 2, 3, 4)] == [6, 21, 56, 126]
    assert np.all(exponents(3).sum(axis=1) <= 3)
    # depth terms z^j·{1, x, y, u, v} of total degree 4 and 5: 2 × 5 more
    e = exponents(3, 5)
    assert e.shape == (66, 5) and np.array_equal(e[:56], exponents(3))
    assert (
        np.all(e[56:].sum(axis=1) > 3)
        and np.all(e[56:, 2] >= 3)
        and np.all(np.delete(e[56:], 2, 1).sum(1) <= 1)
    )
    assert len({tuple(r) for r in e}) == 66
    with pytest.raises(ValueError, match="z_order must be 0"):
        exponents(3, 3)
    from lffsi_jax.calib import default_z_order

    assert [default_z_order(3, n) for n in (5, 6, 7, 9)] == [0, 0, 5, 5] and default_z_order(
        4, 9
    ) == 0


@given(order=st.sampled_from([3, 4]), seed=st.integers(0, 2**31 - 1))
def test_exact_polynomial_recovered(order, seed):
    rng = np.random.default_rng(seed)
    xyz, uv = _samples(rng, 1500, np.linspace(-20, 20, 7))
    p = np.concatenate([xyz, uv], 1)
    lo, hi = p.min(0), p.max(0)
    q = (p - 0.5 * (lo + hi)) / (0.5 * (hi - lo))
    e = exponents(order)
    coef = rng.normal(0, 1, (e.shape[0], 2)) * np.array([10.0, 5.0])
    st_ = np.prod(q[:, None, :] ** e[None], axis=2) @ coef  # NumPy reference evaluation
    model, rep = fit_dlfc(xyz, uv, st_, order=order)
    # exact data: float64 solve, well conditioned (cond < 1e3) → coefficients to ~1e-9 relative
    np.testing.assert_allclose(
        np.asarray(model.coeffs, np.float64), coef, atol=1e-6 * np.abs(coef).max()
    )
    assert rep.rms < 1e-4  # float32 storage of coefficients: |st| ≲ 1e3 × 1e-7
    np.testing.assert_allclose(np.asarray(dlfc_map(model, xyz[:50], uv[:50])), st_[:50], atol=1e-3)


def test_fit_ray_model_model_error():
    """Fit on exact ray-model correspondences (no image processing): the pure model error."""
    cam = crop(imperx_b6620(), 96, 64)
    g = np.arange(-7.0, 8.0, 2.0)  # every other mm: 10 800 rows, the model errors of every mm
    pts = np.array([(x, y, z) for z in np.linspace(-20, 20, 9) for x in g for y in g[1:-1]])
    xyz, uv = np.repeat(pts, len(UV), 0), np.tile(UV, (len(pts), 1))
    with jax.enable_x64(True):
        c64 = jax.tree.map(
            lambda a: jnp.asarray(a, jnp.float64) if isinstance(a, jax.Array) else a, cam
        )
        st_ = np.asarray(jax.vmap(project, (None, 0, 0))(c64, jnp.asarray(xyz), jnp.asarray(uv)))
    rms = {}
    for order, z_order in ((3, 0), (4, 0), (3, 5)):
        _, rep = fit_dlfc(xyz, uv, st_, order=order, z_order=z_order)
        rms[order, z_order] = rep.rms
        assert rep.rms_per_depth.shape == (9,) and rep.rms_per_view.shape == (len(UV),)
    # the ray model is rational in z (1/(s_o + z), |z|/s_o ≤ 0.08): 3rd order 0.0067, 4th 2.7e-4
    # lenslets; 3rd order + depth terms to z^5 (66 terms) 9.8e-6 (measured): the lateral
    # (x, y, u, v) dependence is nearly linear, the depth dependence is what needs the degree.
    assert rms[3, 0] < 0.01 and rms[4, 0] < 1e-3 and rms[4, 0] < rms[3, 0] / 10
    assert rms[3, 5] < 1e-4 and rms[3, 5] < rms[4, 0] / 5


def test_one_depth_is_ill_conditioned(rng):
    xyz, uv = _samples(rng, 500, [5.0])
    with pytest.raises(IllConditionedFit, match="z takes 1 distinct value"):
        fit_dlfc(xyz, uv, rng.normal(size=(500, 2)), order=3)
    xyz, uv = _samples(rng, 500, [-10.0, 0.0, 10.0])
    with pytest.raises(ValueError, match="at least 5 depths"):
        fit_dlfc(xyz, uv, rng.normal(size=(500, 2)), order=4)


def test_shape_errors():
    with pytest.raises(ValueError, match=r"need xyz \(n, 3\)"):
        fit_dlfc(np.zeros((10, 2)), np.zeros((10, 2)), np.zeros((10, 2)))


def test_calibration_file_round_trip_with_depth_terms(rng, tmp_path):
    from lffsi_jax.calib import load_calibration, save_calibration
    from lffsi_jax.lightfield import LensletGrid

    xyz, uv = _samples(rng, 800, np.linspace(-20, 20, 7))
    st_ = np.stack([xyz[:, 0] + 0.01 * xyz[:, 2] ** 4 / 400, xyz[:, 1] - 0.1 * uv[:, 0]], 1)
    grid = LensletGrid("rectangular", (60, 80), (5, 5), [[10, 0], [0, 10]], n_s=7, n_t=5)
    for z_order in (5, 0):
        model, rep = fit_dlfc(xyz, uv, st_, order=3, z_order=z_order)
        path = save_calibration(
            tmp_path / f"cal{z_order}.npz",
            grid=grid,
            dlfc=model,
            report=rep,
            camera_toml="",
            inputs={},
        )
        cal = load_calibration(path)
        assert (cal.dlfc.order, cal.dlfc.z_order) == (3, z_order)
        np.testing.assert_array_equal(
            np.asarray(dlfc_map(cal.dlfc, xyz[:20], uv[:20])),
            np.asarray(dlfc_map(model, xyz[:20], uv[:20])),
        )
    # a file written before z_order existed (no dlfc/z_order key) reads as z_order = 0
    old = dict(np.load(tmp_path / "cal0.npz"))
    del old["dlfc/z_order"]
    np.savez(tmp_path / "old.npz", **old)
    assert load_calibration(tmp_path / "old.npz").dlfc.z_order == 0
    # a z_order key that does not match the coefficients is refused, naming the file
    bad = dict(np.load(tmp_path / "cal0.npz"))
    bad["dlfc/z_order"] = np.array(5)
    np.savez(tmp_path / "bad.npz", **bad)
    with pytest.raises(ValueError, match=r"bad\.npz: dlfc/exponents or dlfc/coeffs do not match"):
        load_calibration(tmp_path / "bad.npz")


def test_hexagonal_report_is_a_length_in_pitches(rng):
    """On hexagonal views t counts lenslet rows (√3/2 pitch): the report's errors scale Δt by
    the aspect; the fitted model is the same (s and t have separate coefficients)."""
    xyz, uv = _samples(rng, 800, np.linspace(-20, 20, 7))
    p = np.concatenate([xyz, uv], 1)
    q = (p - 0.5 * (p.min(0) + p.max(0))) / (0.5 * (p.max(0) - p.min(0)))
    e = exponents(3)
    st_ = np.prod(q[:, None, :] ** e[None], axis=2) @ rng.normal(0, 5, (e.shape[0], 2))
    noisy = st_ + rng.normal(0, [0.02, 0.05], st_.shape)  # t noisier than s
    rect_model, rect = fit_dlfc(xyz, uv, noisy, order=3)
    aspect = np.sqrt(3) / 2
    hex_model, hexr = fit_dlfc(xyz, uv, noisy, order=3, aspect=aspect)
    np.testing.assert_array_equal(np.asarray(hex_model.coeffs), np.asarray(rect_model.coeffs))
    r = rect.residuals
    assert rect.rms == pytest.approx(np.sqrt(np.mean(r[:, 0] ** 2 + r[:, 1] ** 2)), rel=1e-9)
    want = np.sqrt(np.mean(r[:, 0] ** 2 + (aspect * r[:, 1]) ** 2))
    assert hexr.rms == pytest.approx(want, rel=1e-9) and hexr.rms < 0.95 * rect.rms
    np.testing.assert_allclose(hexr.errors(), np.hypot(r[:, 0], aspect * r[:, 1]))
    assert hexr.max_error == pytest.approx(hexr.errors().max(), rel=1e-9)
