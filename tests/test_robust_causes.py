"""The named outcomes of the robustness matrix's rect surface column (issue 13; RESULTS.md, "Rect
surface column, third pass"): every surface cell that misses the bar says why, and each named
cause is asserted here against an independent reference — the plate verdict over noise draws
(``benchmarks/robustness.py``'s ``plate_verdict``), the renderer's random ray sampling against a
many-ray render, the cubic DLFC against exact projections of a distorting main lens, and a DLFC
fitted to a small card's dots against one fitted over the whole field.
"""

from __future__ import annotations

import sys
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from lffsi_jax import optics as o
from lffsi_jax.calib import dlfc_map, view_grid
from lffsi_jax.calib._dlfc import fit_dlfc
from lffsi_jax.synth import SynthConfig, build_camera
from lffsi_jax.synth._dataset import build_surface

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))
import robustness as rob

# 0° plate at −8 mm, points' std per noise draw (microlenses), 5 draws (RESULTS.md, third pass)
DEFAULT_0 = [0.1123, 0.1107, 0.1099, 0.1202, 0.1518]
PRNU_0 = [0.1658, 0.2710, 0.0792, 0.1886, 0.1222]
DISTORTION_0 = [0.316, 0.350, 0.376]  # order-3 calibration, 3 draws (0.346 ± 0.030)
RANDOM_0 = [0.122, 0.144, 0.166]  # random rays: the cell's 3-draw mean ± half range, 0.144 ± 0.022
HEX_DISTORTION_0 = [0.221, 0.227]  # the hex row, order 3, 2 draws (0.224 ± 0.003; HEX0)


def test_plate_verdict_names_what_the_draws_do_not_resolve():
    bar = rob.FIG4[0.0]
    assert rob.plate_verdict(DEFAULT_0, bar) == ("pass", "")  # mean 0.121
    assert rob.plate_verdict(PRNU_0, bar) == ("FAIL", rob.UNRESOLVED)  # 0.165, sem 0.032
    assert rob.plate_verdict(DISTORTION_0, bar) == ("FAIL", "")  # measured: its cause is named
    assert rob.plate_verdict([0.2], bar) == ("FAIL", rob.UNRESOLVED)  # one draw resolves nothing
    assert rob._cell(("FAIL", 1.3, "0.165±0.096/0.13; " + rob.UNRESOLVED)).endswith("draws)")


@settings(deadline=None, max_examples=30)
@given(
    draws=st.lists(st.floats(0.05, 0.4), min_size=2, max_size=6),
    shift=st.floats(0.0, 0.3),
)
def test_plate_verdict_is_monotone_in_the_error(draws, shift):
    """A larger error never judges better: pass < unresolved FAIL < measured FAIL."""
    rank = {("pass", ""): 0, ("FAIL", rob.UNRESOLVED): 1, ("FAIL", ""): 2}
    a = rank[rob.plate_verdict(draws, 0.123)]
    b = rank[rob.plate_verdict(np.asarray(draws) + shift, 0.123)]
    assert b >= a


@pytest.mark.parametrize("lattice", ["rectangular", "hexagonal"])
def test_random_ray_sampling_is_a_noisier_image(lattice):
    """The "random ray sampling" cell: 16 independent uniform rays per pixel against the
    default quasi-random pattern (the matrix's 0° plate at −8 mm, 8×6 lenslets). The
    Monte-Carlo noise of each, from two renders with independent keys (std of their difference
    / √2, no reference needed), is ≥ 1.3× larger with random rays (measured 0.0047 / 0.0031)
    and over half the sensor's noise (read 2 counts + shot, 2000 counts per unit radiance:
    0.0068): the condition is a noisier image, not a camera the pipeline mis-handles.
    (12×10 lenslets against a 256-ray render: 0.0080 / 0.0046, sensor 0.0072; the hexagonal
    lattice, 8×6: 0.0044 / 0.0031, sensor 0.0069.)"""
    cfg = SynthConfig.model_validate(
        rob._config(
            lattice,
            (8, 6),
            {},
            surface={"kind": "plate", "motion": "static", "z_mm": -8.0, "tilt_deg": 0.0},
        )
    )
    cam = build_camera(cfg)
    surface = build_surface(cfg, cam, 0.0)

    def render(sampling, i):
        key = jax.random.key(10 + i)
        return np.asarray(
            o.render_surface(cam, surface, key, samples_per_pixel=16, sampling=sampling)
        )

    quasi_a = render("quasi", 0)
    lit = quasi_a > 0.05 * quasi_a.max()
    noise = {
        s: float(np.std((a - render(s, 1))[lit]) / np.sqrt(2.0))
        for s, a in (("quasi", quasi_a), ("random", render("random", 0)))
    }
    counts = cfg.surface.counts
    sensor = float(np.sqrt(np.mean(2.0**2 + counts * quasi_a[lit])) / counts)
    print(f"{lattice}: Monte-Carlo noise {noise}; sensor noise {sensor:.4f}")
    assert noise["random"] > 1.3 * noise["quasi"]
    assert noise["random"] > 0.5 * sensor
    assert (lattice, "random ray sampling") in rob.CAUSES  # the cell names this cause


def _projections(k1=0.0, step=0.9, lattice="rectangular"):
    """Dots every ``step`` mm over the matrix's 56×42 crop's field (``lattice``) at its 7
    depths, views |uv| ≤ 3 px: world ``x (n, 3)`` mm, views ``u (n, 2)`` px and their exact
    ``optics.project`` ``s (n, 2)`` lenslets (finite rows only), lens distortion ``k1``."""
    condition = {"camera": {"distortion_k1": k1}} if k1 else {}
    cam = build_camera(SynthConfig.model_validate(rob._config(lattice, (56, 42), condition)))
    uv = np.asarray(view_grid(3.0))
    gx, gy = np.meshgrid(np.arange(-3.6, 3.7, step), np.arange(-2.7, 2.8, step))
    xy = np.stack([gx.ravel(), gy.ravel()], -1)
    xyz = np.concatenate([np.c_[xy, np.full(len(xy), z)] for z in range(-15, 16, 5)])
    x, u = np.repeat(xyz, len(uv), 0), np.tile(uv, (len(xyz), 1))
    s = np.asarray(
        jax.vmap(o.project, (None, 0, 0))(cam, jnp.asarray(x, jnp.float32), jnp.asarray(u))
    )
    ok = np.all(np.isfinite(s), 1)
    return x[ok], u[ok], s[ok]


def _fits(k1, lattice="rectangular"):
    """(order-3 + z⁵, order-4) DLFC fit RMS (lenslets) to the exact projections
    (:func:`_projections`) of a lens with distortion ``k1`` on a ``lattice`` camera."""
    x, u, s = _projections(k1, lattice=lattice)
    out = []
    for order, z_order in ((3, 5), (4, 0)):
        model, _ = fit_dlfc(x, u, s, order=order, z_order=z_order)
        e = np.asarray(dlfc_map(model, x, u)) - s
        out.append(float(np.sqrt(np.mean(np.sum(e**2, -1)))))
    return out


@pytest.mark.parametrize("lattice", ["rectangular", "hexagonal"])
def test_cubic_dlfc_misses_radial_distortion(lattice):
    """The "radial distortion" cells (k1 = 2e-3 mm⁻², order-3 calibration), on both lattices:
    the cubic DLFC cannot represent the distorting lens's projection, order 4 can (the README's
    remedy, ``calibrate --order 4``, the next row, passes); without distortion both reproduce
    it."""
    cubic, quartic = _fits(2e-3, lattice)  # measured rect 0.0111, 0.0012 lenslets
    plain3, _ = _fits(0.0, lattice)
    print(f"{lattice} k1 2e-3: order 3 {cubic:.4f}, order 4 {quartic:.4f}; k1 0: {plain3:.4f}")
    assert cubic > 3.0 * quartic and cubic > 3.0 * plain3
    assert (lattice, "radial distortion") in rob.CAUSES  # the cell names this cause


def test_surface_cell_names_its_failure(monkeypatch, tmp_path):
    """``surface_stage`` turns the draws into the cell: a measured fail carries the condition's
    named cause, an unresolved one the ``UNRESOLVED`` message (plates and calibration stubbed:
    the draws are those measured)."""
    import lffsi_jax.calib
    import lffsi_jax.flow

    monkeypatch.setattr(lffsi_jax.calib, "load_calibration", lambda p: None)
    monkeypatch.setattr(lffsi_jax.flow, "object_lenslet_mm", lambda c: 1.0)
    monkeypatch.setattr(rob, "_write", lambda cfg, out: out)
    for lattice, name, zero, cause in (
        (
            "rectangular",
            "radial distortion",
            DISTORTION_0,
            rob.CAUSES[("rectangular", "radial distortion")],
        ),
        (
            "hexagonal",
            "radial distortion",
            HEX_DISTORTION_0,
            rob.CAUSES[("hexagonal", "radial distortion")],
        ),
        ("rectangular", "PRNU 2 % + row/column pattern", PRNU_0, rob.UNRESOLVED),
        ("rectangular", "random ray sampling", RANDOM_0, rob.UNRESOLVED),
        ("rectangular", "default (black level 10)", DEFAULT_0, None),
    ):
        draws = iter(zero + [0.15] * len(zero))  # the 30° plate passes

        def plate(cal, ml, z0, tilt, target, ds, draws=draws):
            return next(draws), 0.1

        monkeypatch.setattr(rob, "_plate_std", plate)
        seeds = (None, *range(1, len(zero)))
        status, worst, detail = rob.surface_stage(
            lattice, (56, 42), {}, tmp_path, tmp_path, seeds=seeds, name=name
        )
        assert worst == np.mean(zero) / rob.FIG4[0.0]
        assert status == ("pass" if cause is None else "FAIL")
        assert (cause is None and ";" not in detail) or detail.endswith(f"; {cause}")
        if name == "random ray sampling":  # unresolved, and its measured cause beside it
            assert rob.CAUSES[("rectangular", name)] in detail


def _card_fits(noise=0.03, seed=0):
    """Model error (lenslets, RMS) on and beyond a ±2 mm card of a cubic + z⁵ DLFC fitted to
    noisy exact projections of the card's dots alone, and of one fitted to dots over the whole
    field (the matrix's 7 depths, views |uv| ≤ 3 px, dot noise 0.03 lenslets)."""
    x, u, s = _projections(step=0.45)
    measured = s + np.random.default_rng(seed).normal(0.0, noise, s.shape)
    card = np.all(np.abs(x[:, :2]) <= 2.0, 1)
    out = {}
    for name, use in (("card", card), ("field", np.ones(len(x), bool))):
        model, _ = fit_dlfc(x[use], u[use], measured[use], order=3, z_order=5)
        e2 = np.sum((np.asarray(dlfc_map(model, x, u)) - s) ** 2, -1)
        out[name] = (float(np.sqrt(e2[card].mean())), float(np.sqrt(e2[~card].mean())))
    return out


def test_a_small_card_extrapolates_beyond_its_dots():
    """The "card smaller than the view" cells (hex 0° 0.133, through the default's calibration
    0.078): a DLFC fitted to a ±2 mm card's dots holds on the card but carries its dots' noise,
    amplified, beyond it, where a plate in the 8.6 × 6.5 mm field is measured; fitted to dots
    over the whole field it does not."""
    fits = _card_fits()  # measured: card (0.0025, 0.0087), field (0.0014, 0.0018) lenslets
    print(fits)
    (card_on, card_off), (field_on, field_off) = fits["card"], fits["field"]
    assert card_off > 3.0 * field_off and card_off > 2.5 * card_on
    assert card_on < 2.5 * field_on  # on the card itself the two agree to the noise
