"""The calibration's microimage centres and dot backgrounds (RESULTS.md, "Calibration RMS
decomposed"): a jittered lenslet array is decoded at each lens's own centre; a dot's centroid
is taken over its own local background. References: ``optics.project`` of the rendering camera
(the fitted DLFC must reproduce it), the lattice model plus its residual, and the known centres
of synthetic dots.

Scene: the Table-1 camera at 10.5 px per lenslet, 26×20 lenslets with 2 % jitter, 0.6 mm dot
pitch, 5 depths in ±10 mm, 8 rays per pixel, read and shot noise.
"""

from __future__ import annotations

from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.special import erfc

from lffsi_jax import optics as o
from lffsi_jax import synth
from lffsi_jax.calib import Target, calibrate, detect_dots, dlfc_map
from lffsi_jax.calib._centres import PER_LENS_PX, lens_offset_px, per_lens_grid
from lffsi_jax.lightfield import STATUS, LensletGrid

PITCH, DIAM, DEPTHS, SPP = 0.6, 0.35, (-10.0, -5.0, 0.0, 5.0, 10.0), 8


def _camera(kind, crop, jitter=0.0):
    full = o.imperx_b6620(kind)
    full = full.replace(pixel_pitch=full.lattice.pitch * full.microimage_scale * full.relay / 10.5)
    cam = o.crop(full, *crop)
    if jitter:
        lat = cam.lattice
        z = np.random.default_rng(5).standard_normal((lat.n_t, lat.n_s, 2))
        lat = lat.replace(jitter=np.clip(z, -3, 3) * jitter * float(lat.pitch))
        return cam, cam.replace(lattice=lat)
    return cam, cam


def _scene(kind, crop, jitter=0.0):
    """(nominal camera, rendering camera, white, target images, target, dark) with noise."""
    nominal, cam = _camera(kind, crop, jitter)
    key, rng = jax.random.key(3), np.random.default_rng(0)
    read = lambda im: synth.sensor_readout(im, rng, offset=10.0, read_noise=2.0)  # noqa: E731
    white = 3000.0 * o.render_surface(
        cam, synth.Plate(0.0, synth.UniformTexture()), key, samples_per_pixel=16
    )
    dots = synth.DotGridTexture(PITCH, DIAM)
    images = [
        read(
            2500.0
            * np.asarray(
                o.render_surface(
                    cam, synth.Plate(z, dots), jax.random.fold_in(key, i), samples_per_pixel=SPP
                )
            )
        )
        for i, z in enumerate(DEPTHS)
    ]
    files = tuple(Path(f"calib/z{z:+.3f}.tif") for z in DEPTHS)
    target = Target(PITCH, DIAM, False, files, DEPTHS, Path("target.toml"))
    dark = read(np.zeros_like(np.asarray(white)))
    return nominal, cam, read(np.asarray(white)), images, target, dark


def _model_rms(res, cam) -> float:
    """Fitted DLFC − ``optics.project`` over the observed points, lenslets (a whole-lenslet
    renumbering of the grid removed)."""
    c = res.correspondences
    pred = np.asarray(dlfc_map(res.dlfc, c.xyz, c.uv))
    true = np.asarray(
        jax.vmap(o.project, (None, 0, 0))(
            cam, jnp.asarray(c.xyz, jnp.float32), jnp.asarray(c.uv, jnp.float32)
        )
    )
    d = pred - true
    return float(np.sqrt(np.mean(np.sum((d - np.rint(d.mean(0))) ** 2, -1))))


def test_jittered_lenslets_are_decoded_at_their_own_centres():
    """2 % lenslet jitter: the lattice-model centres sample every lens at the wrong (u, v)."""
    nominal, cam, white, images, target, dark = _scene("rectangular", (26, 20), jitter=0.02)
    res = calibrate(white, images, target, nominal, dark=dark, order=3)  # tried: order 3
    print(res.summary(), "\nDLFC − project", _model_rms(res, cam))
    rms = dict(res.tried)
    assert res.centres == "per lens" and res.lens_offset_px > 0.1
    # measured: lattice centres 0.062, per lens 0.0515 (8 rays/px: mostly Monte-Carlo noise)
    assert rms["lattice"] > 0.057 and res.report.rms < min(0.055, 0.9 * rms["lattice"])
    assert res.report.rms == rms["per lens"] and _model_rms(res, cam) < 0.03


def _dot_views(offsets, card, pedestal):
    """One 48×48 view: Gaussian dots (σ 1.2 px, peak 1000) 8 px apart at sub-pixel
    ``offsets``, on a card of ``pedestal`` counts over rows/columns ``card`` (black beyond)."""
    ii, jj = np.mgrid[0:48, 0:48].astype(float)
    img = np.zeros((48, 48))
    lo, hi = card
    img[lo:hi, lo:hi] = pedestal
    centres = []
    for n, (a, b) in enumerate(offsets):
        ci, cj = 20 + 8 * (n // 2) + a, 20 + 8 * (n % 2) + b
        img += 1000.0 * np.exp(-0.5 * ((ii - ci) ** 2 + (jj - cj) ** 2) / 1.2**2)
        centres.append((cj, ci))
    t, s_ = np.mgrid[0:48, 0:48].astype(float)
    return img[None], np.stack([s_, t], -1), np.array(centres)


@settings(deadline=None, max_examples=15)
@given(off=st.lists(st.tuples(st.floats(-0.5, 0.5), st.floats(-0.5, 0.5)), min_size=4, max_size=4))
def test_dot_centroids_take_their_own_background(off):
    """A card smaller than the view: the view's median is the black beyond the card, so a
    view-wide background leaves the card's light under every dot's window, pulling each
    centroid towards its window's centre (measured on 30 draws: up to 0.19 px with the view's
    level, 0.028 px with each blob's own: what is left is the tails the window cuts)."""
    views, st_coords, truth = _dot_views(off, (12, 36), pedestal=150.0)
    dots = detect_dots(views, st_coords, min_contrast=3.0)
    assert len(dots.view) == 4
    d = np.linalg.norm(dots.st[:, None] - truth[None], axis=-1)
    # the bar holds the window's own cut of the tails: worst at dots on exact half-pixel
    # offsets, 0.054 px with the metric window (0.048 with the old 2-px dilation; hypothesis)
    assert np.all(d.min(1) < 0.06)
    flat, _, _ = _dot_views(off, (0, 48), pedestal=150.0)  # a full card: as good
    same = detect_dots(flat, st_coords, min_contrast=3.0)
    assert np.all(np.linalg.norm(same.st[:, None] - truth[None], axis=-1).min(1) < 0.06)


@settings(deadline=None, max_examples=10)
@given(seed=st.integers(0, 2**31 - 1), kind=st.sampled_from(["rectangular", "hexagonal"]))
def test_per_lens_grid_is_model_plus_residual_on_ok_lenslets(seed, kind):
    rng = np.random.default_rng(seed)
    res = rng.normal(0, 0.3, (6, 7, 2))
    status = np.where(rng.random((6, 7)) < 0.2, STATUS.index("dim"), STATUS.index("ok"))
    g = LensletGrid(
        kind,
        (120, 140),
        (10.0, 12.0),
        [[14.0, 0.2], [-0.1, 12.1]],
        n_s=7,
        n_t=6,
        residual=res,
        status=status,
    )
    ok = status == STATUS.index("ok")
    p = per_lens_grid(g)
    model = np.asarray(g.model_centers())
    want = np.where(ok[..., None], model + res, model)
    np.testing.assert_allclose(np.asarray(p.centers), want, atol=1e-4)
    assert abs(lens_offset_px(g) - np.sqrt(np.mean(res[ok] ** 2))) < 1e-5
    assert lens_offset_px(p) == lens_offset_px(g)  # the residual stays the white's measurement


def test_hexagonal_per_lens_centres_have_no_pixel_phase_bias():
    """Per-lens (point-symmetry) centres of a regular hexagonal array against the rendering
    camera's microimage centres. The symmetry window used to be half a row spacing (√3/2 of
    half the pitch): it stopped short of the microimages' top and bottom, and the pixel phase
    pulled y by up to ±0.24 px (measured here 0.146 / 0.182 px RMS in x / y); with half the
    nearest-neighbour distance 0.080 / 0.050; with the joint disc model (``lightfield._discs``)
    0.020 / 0.024 (the lattice model 0.032 / 0.015), and the measured centres stay within
    ``PER_LENS_PX`` of the model, so ``calibrate(centres="auto")`` decodes once."""
    cfg = synth.SynthConfig.model_validate(
        {"camera": {"preset": "imperx_b6620", "lattice": "hexagonal", "crop": [20, 16]}}
    )
    cam = synth.build_camera(cfg)
    img = o.render_surface(
        cam, synth.Plate(0.0, synth.UniformTexture()), jax.random.key(1), samples_per_pixel=16
    )
    raw = synth.sensor_readout(
        3000.0 * np.asarray(img), np.random.default_rng(0), read_noise=2.0, offset=10.0
    ).astype(np.float32)
    from lffsi_jax.lightfield import fit_grid

    grid = fit_grid(raw, np.full_like(raw, 10.0))
    ok = np.asarray(grid.status) == STATUS.index("ok")
    own = (np.asarray(grid.model_centers()) + np.asarray(grid.residual))[ok]
    truth = np.asarray(cam.microimage_centers()).reshape(-1, 2)
    near = np.linalg.norm(own[:, None] - truth[None], axis=-1)
    assert ok.sum() > 200 and near.min(1).max() < 0.6
    err = own - truth[near.argmin(1)]
    rms = np.sqrt(np.mean((err - err.mean(0)) ** 2, 0))
    assert rms[1] < 0.04 and rms[0] < 0.04, rms
    assert lens_offset_px(grid) < PER_LENS_PX


def _hex_dot_views(rng):
    """A hexagonal array's view resampled at half a pitch along s (``perspective_views``):
    s = j / 2, t = i (rows √3/2 of a pitch apart); 9 Gaussian dots (σ 1 lenslet, round in the
    metric) at random sub-sample positions; noise-free."""
    aspect = np.sqrt(3.0) / 2.0
    t, j = np.mgrid[0:40, 0:96].astype(float)
    s = j / 2.0
    img, truth = np.full((40, 96), 10.0), []
    for a in range(3):
        for b in range(3):
            cs, ct = 8 + 12 * b + rng.uniform(-0.5, 0.5), 8 + 12 * a + rng.uniform(-0.5, 0.5)
            img += 1000.0 * np.exp(-0.5 * ((s - cs) ** 2 + ((t - ct) * aspect) ** 2))
            truth.append((cs, ct))
    return img[None], np.stack([s, t], -1), np.array(truth), aspect


@settings(deadline=None, max_examples=8)
@given(seed=st.integers(0, 2**31 - 1))
def test_dot_window_is_measured_in_lenslets_on_hexagonal_views(seed):
    """The centroid window reaches ``grow`` lenslets beyond the blob in s and in t. Counted in
    view pixels it reached 1 lenslet in s (half-pitch samples) but 1.7 in t, cut the dots'
    tails in s, and the centroids locked to the samples: noise-free errors up to 0.040 / 0.032
    lenslets in s / t, 0.015 / 0.012 RMS (measured on 360 dots); in lenslets ≤ 0.011,
    0.003 / 0.005 RMS."""
    views, st_coords, truth, aspect = _hex_dot_views(np.random.default_rng(seed))
    dots = detect_dots(views, st_coords, min_contrast=3.0, aspect=aspect)
    assert len(dots.view) == 9
    d = np.linalg.norm(dots.st[:, None] - truth[None], axis=-1)
    err = dots.st - truth[d.argmin(1)]
    assert np.abs(err).max() < 0.02 and np.sqrt(np.mean(err**2)) < 0.008, err


def _noisy_disc_views(rng, dark, n_views=24):
    """``n_views`` 48×48 views of 9 blurred discs each (radius 2 px, edge σ 0.8 px) at random
    sub-pixel positions, dots at 125 counts on a 2500-count card (``dark``) or the reverse, shot
    noise (Poisson) + read noise 2. Returns views, their (s, t) coordinates and the true centres
    (view, s, t)."""
    t, s = np.mgrid[0:48, 0:48].astype(float)
    views, truth = [], []
    card, dot = (2500.0, 125.0) if dark else (125.0, 2500.0)
    for k in range(n_views):
        prof = np.zeros((48, 48))
        for a in range(3):
            for b in range(3):
                cs, ct = 12 + 12 * b + rng.uniform(-0.5, 0.5), 12 + 12 * a + rng.uniform(-0.5, 0.5)
                prof += 0.5 * erfc((np.hypot(s - cs, t - ct) - 2.0) / (np.sqrt(2) * 0.8))
                truth.append((k, cs, ct))
        views.append(rng.poisson(card + (dot - card) * prof) + rng.normal(0, 2.0, prof.shape))
    return np.array(views, np.float32), np.stack([s, t], -1), np.array(truth)


@settings(deadline=None, max_examples=3)
@given(seed=st.integers(0, 2**31 - 1))
def test_dark_dots_weigh_the_cards_noise_down(seed):
    """Dark dots on a bright card: every window pixel carries the card's shot noise (σ ≈ 50
    counts, against ≈ 11 under bright dots on a dark card). Plain background-subtracted weights
    gave 0.0167 / 0.0173 px RMS (s / t) on 648 dots (bright dots 0.0095 / 0.0102); dark-dot
    weights d² / (d + 3σ) 0.0134 / 0.0140. Bars: dark < 0.0155 px per axis (the RMS of 216 dots
    scatters ±5 %); bright dots keep the plain weights, < 0.0105."""
    rng = np.random.default_rng(seed)
    for dark, bar in ((True, 0.0155), (False, 0.0105)):
        views, st_coords, truth = _noisy_disc_views(rng, dark)
        dots = detect_dots(views, st_coords, dark_dots=dark, min_contrast=3.0)
        assert len(dots.view) == len(truth)
        err = []
        for k, p in zip(dots.view, dots.st, strict=True):
            mine = truth[truth[:, 0] == k][:, 1:]
            err.append(p - mine[np.argmin(np.linalg.norm(mine - p, axis=1))])
        rms = np.sqrt(np.mean(np.square(err), 0))
        assert np.all(rms < bar), (dark, rms)
