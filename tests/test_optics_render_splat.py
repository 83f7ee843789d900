"""render_particles' pipelined trace + splat against an unfused reference: the same rays traced
by the packed ``o.trace`` (its own jit) and splatted in float64 by ``np.add.at``; ``splat`` of
both kernels against float64 deposits."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from lffsi_jax import optics as o
from lffsi_jax.optics._sampling import _GOLDEN_ANGLE, hash_uniform

RAYS = 32


def reference_image(cam, pts, values, key):
    """The renderer's stratified aperture samples (same hash), traced ray by ray, splatted
    bilinearly in float64."""
    n = pts.shape[0]
    seed = jax.random.bits(key, (), jnp.uint32)
    i, j = np.arange(n)[:, None], np.arange(RAYS)[None, :]
    radius = 0.5 * cam.aperture
    r = radius * jnp.sqrt((j + hash_uniform(i, j, seed, 0)) / RAYS)
    phi = j * _GOLDEN_ANGLE + 2 * jnp.pi * hash_uniform(i, 0, seed, 1)
    ap = jnp.stack([r * jnp.cos(phi), r * jnp.sin(phi)], axis=-1)
    rays = jax.vmap(jax.vmap(o.ray_through, (None, None, 0)), (None, 0, 0))(cam, pts, ap)
    px, ok = jax.jit(jax.vmap(jax.vmap(o.trace, (None, 0)), (None, 0)))(cam, rays)
    px, ok = np.asarray(px, np.float64)[np.asarray(ok)], np.asarray(ok)
    w = np.broadcast_to(np.asarray(values, np.float64)[:, None] / RAYS, ok.shape)[ok]
    img = np.zeros((cam.height_px, cam.width_px))
    c0, r0 = np.floor(px[:, 0]).astype(int), np.floor(px[:, 1]).astype(int)
    fc, fr = px[:, 0] - c0, px[:, 1] - r0
    taps = [(0, 0, (1 - fc) * (1 - fr)), (1, 0, fc * (1 - fr))]
    taps += [(0, 1, (1 - fc) * fr), (1, 1, fc * fr)]
    for dc, dr, wt in taps:
        cc, rr = c0 + dc, r0 + dr
        m = (cc >= 0) & (cc < cam.width_px) & (rr >= 0) & (rr < cam.height_px)
        np.add.at(img, (rr[m], cc[m]), (w * wt)[m])
    return img


# (particles, chunk): one particle (empty scan), two (a one-step scan XLA inlines), several
# pipelined steps with a padded last chunk
@pytest.mark.parametrize("n, chunk", [(1, 64), (2, 64), (7, 3)])
def test_render_matches_unfused_reference(n, chunk, rng):
    cam = o.crop(o.imperx_b6620(), 12, 10)
    half = 0.4 * np.array([cam.width_px, cam.height_px]) * float(cam.pixel_pitch)
    x, y = rng.uniform(-half[0], half[0], n), rng.uniform(-half[1], half[1], n)
    pts = np.column_stack([x, y, rng.uniform(-10, 10, n)])
    pts = jnp.asarray(pts, jnp.float32)
    values = jnp.asarray(rng.uniform(0.5, 2.0, n), jnp.float32)
    key = jax.random.key(3)
    img = np.asarray(o.render_particles(cam, pts, values, key, rays_per_particle=RAYS, chunk=chunk))
    ref = reference_image(cam, pts, values, key)
    assert ref.sum() > 0.5 * float(values.sum())  # the particles are in view: not vacuous
    # float32 rounding: a column near 170 px carries ~1.5e-5 px of rounding, which moves
    # ≤ 1.5e-5 × (value/RAYS ≤ 0.07) of a deposit; a few rays share a pixel; 1e-5 covers it
    np.testing.assert_allclose(img, ref, atol=1e-5)


def _splat_reference(h, w, px, value, kind, sigma):
    """Deposit by deposit, float64 ``np.add.at``: the bilinear 2×2 or Gaussian 3×3 taps."""
    img = np.zeros((h, w))
    col, row = np.asarray(px, np.float64).T
    value = np.asarray(value, np.float64)
    if kind == "bilinear":
        c0, r0 = np.floor(col), np.floor(row)
        taps = [
            (dc, dr, np.abs(1 - dc - (col - c0)) * np.abs(1 - dr - (row - r0)))
            for dr in (0, 1)
            for dc in (0, 1)
        ]
    else:
        c0, r0 = np.round(col), np.round(row)
        raw = [
            (dc, dr, np.exp(-0.5 * ((c0 + dc - col) ** 2 + (r0 + dr - row) ** 2) / sigma**2))
            for dr in (-1, 0, 1)
            for dc in (-1, 0, 1)
        ]
        norm = sum(r for _, _, r in raw)
        taps = [(dc, dr, r / norm) for dc, dr, r in raw]
    for dc, dr, wt in taps:
        cc, rr = (c0 + dc).astype(int), (r0 + dr).astype(int)
        m = (cc >= 0) & (cc < w) & (rr >= 0) & (rr < h)
        np.add.at(img, (rr[m], cc[m]), (value * wt)[m])
    return img


@pytest.mark.parametrize("kind", ["bilinear", "gaussian"])
def test_splat_matches_float64_deposits(kind, rng):
    # positions straddle every edge and fall off the image (dropped), plus far-off blocked rays
    h, w, n = 23, 31, 4000
    px = np.column_stack([rng.uniform(-3, w + 2, n), rng.uniform(-3, h + 2, n)])
    px[:50] = (-4.0, 5.0)  # a blocked ray's column: every tap off the image
    value = rng.uniform(0.5, 2.0, n)
    base = rng.uniform(0, 1, (h, w))  # deposits add to an existing image
    got = np.asarray(
        o.splat(jnp.asarray(base, jnp.float32), jnp.asarray(px, jnp.float32), value, kind)
    )
    ref = base + _splat_reference(h, w, px.astype(np.float32), value, kind, 0.6)
    assert np.abs(ref - base).max() > 1.0  # deposits landed: not the unprocessed input
    # float32 sums of ~4000·4/713 ≈ 20 deposits per pixel of ≤ 2: rounding ≈ 1e-6 relative
    np.testing.assert_allclose(got, ref, rtol=1e-5, atol=1e-5)
    inside = (px[:, 0] > 1) & (px[:, 0] < w - 2) & (px[:, 1] > 1) & (px[:, 1] < h - 2)
    assert got.sum() - base.sum() >= value[inside].sum() - 1e-2  # energy of inner deposits kept


def test_render_groups_of_chunks_match_unfused_reference(rng, monkeypatch):
    # several trace groups of several chunks each (the last group padded), particles spread over
    # the field so the raster ordering permutes them: the same image as the reference
    from lffsi_jax.optics import _render

    monkeypatch.setattr(_render, "_TRACE_RAYS", 2 * 2 * RAYS)  # groups of 2 chunks of 2
    cam = o.crop(o.imperx_b6620(), 12, 10)
    n = 7
    half = 0.4 * np.array([cam.width_px, cam.height_px]) * float(cam.pixel_pitch)
    x, y = rng.uniform(-half[0], half[0], n), rng.uniform(-half[1], half[1], n)
    pts = jnp.asarray(np.column_stack([x, y, rng.uniform(-10, 10, n)]), jnp.float32)
    values = jnp.asarray(rng.uniform(0.5, 2.0, n), jnp.float32)
    key = jax.random.key(4)
    img = np.asarray(o.render_particles(cam, pts, values, key, rays_per_particle=RAYS, chunk=2))
    ref = reference_image(cam, pts, values, key)
    assert ref.sum() > 0.5 * float(values.sum())  # the particles are in view: not vacuous
    np.testing.assert_allclose(img, ref, atol=1e-5)  # float32 rounding, as above
