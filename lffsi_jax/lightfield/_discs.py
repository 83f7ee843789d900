"""Per-lenslet microimage centres of a hexagonal array from a model of the white: discs.

In a white image each microimage is the main-lens aperture seen through one lenslet: a disc
of radius R about the lenslet's microimage centre c, its edge blurred (pixel area, optics),
brightness a per lenslet (vignetting, transmission). Hexagonal microimages touch their six
neighbours; where a decentred lenslet's disc overlaps a neighbour's, the light adds. A window
that sees a lenslet's own edge therefore also sees its neighbours' edges, and a symmetry
estimate (``_symmetry``) mistakes their overlap for its own displacement: on a 2 % jittered
array it measured 1.44× the true offsets. Here each lenslet's window is modelled with its own
disc *and* its six neighbours' discs,

    I(x) ≈ a_i D(|x − c_i|) + Σ_j a_j D(|x − c_j|),   D(r) = ½ erfc((r − R) / (√2 σ)),

and (c_i, a_i) are fitted by Gauss–Newton with the neighbours held at their current estimate,
all lenslets at once (Jacobi rounds); the shared R and σ are refitted over all lenslets at the
start of every round. Residuals are Huber-weighted (3 × the lenslet's robust scale), so hot
and dead pixels barely pull. The image is the white over its local mean *without* the 3×3
median: the median erases the one-pixel-wide overlap bands the model needs (RESULTS.md,
"Calibration column, fourth pass": 2 % jitter, per-lens − true 0.068 / 0.053 px after the
median, 0.023 / 0.021 px without; the symmetry estimate 0.178 / 0.183 px).
"""

from __future__ import annotations

import math
from functools import partial

import jax
import jax.numpy as jnp
import numpy as np
from jax.scipy.special import erfc
from jaxtyping import ArrayLike, Bool, Float


def hex_neighbours(n_t: int, n_s: int) -> tuple[np.ndarray, np.ndarray]:
    """Indices (t, s) of the six neighbours of every lenslet, (n_t, n_s, 6, 2), clipped to the
    array, and whether each exists, (n_t, n_s, 6) (odd rows sit half a pitch right)."""
    t, s = np.mgrid[0:n_t, 0:n_s]
    odd = t % 2 == 1
    nb = [np.stack([t, s - 1], -1), np.stack([t, s + 1], -1)]
    for dt in (-1, 1):
        nb += [np.stack([t + dt, s - 1 + odd], -1), np.stack([t + dt, s + odd], -1)]
    nb = np.stack(nb, 2)
    ok = (nb[..., 0] >= 0) & (nb[..., 0] < n_t) & (nb[..., 1] >= 0) & (nb[..., 1] < n_s)
    return np.clip(nb, 0, [n_t - 1, n_s - 1]), ok


def _disc(r, radius, sigma):
    return 0.5 * erfc((r - radius) / (jnp.sqrt(2.0) * sigma))


def _window(img, c, off, reach):
    """Pixel centres ``p`` (m, 2) about ``c``, their values and a mask (on the image, within
    ``reach`` px of ``c``)."""
    h, w = img.shape
    p = jnp.round(c)[None] + off
    ix, iy = p[:, 0].astype(jnp.int32), p[:, 1].astype(jnp.int32)
    on = (ix >= 0) & (ix < w) & (iy >= 0) & (iy < h)
    vals = img[jnp.clip(iy, 0, h - 1), jnp.clip(ix, 0, w - 1)]
    near = jnp.linalg.norm(p - c[None], axis=-1) <= reach
    return p, jnp.where(on, vals, 0.0), on & near


def _neighbours(p, cn, an, okn, radius, sigma):
    """The six neighbours' discs at pixel centres ``p`` (m, 2)."""
    d = jnp.linalg.norm(p[None] - cn[:, None], axis=-1)  # (6, m)
    return jnp.sum(jnp.where(okn[:, None], an[:, None] * _disc(d, radius, sigma), 0.0), 0)


def _model(p, c, a, cn, an, okn, radius, sigma):
    """Own disc + the neighbours' at pixel centres ``p`` (m, 2)."""
    own = a * _disc(jnp.linalg.norm(p - c[None], axis=-1), radius, sigma)
    return own + _neighbours(p, cn, an, okn, radius, sigma)


def _huber(r, mask):
    """Huber weights of residuals ``r`` at 3 × their robust scale (1.48 × median |r|)."""
    scale = 1.4826 * jnp.nanmedian(jnp.where(mask, jnp.abs(r), jnp.nan)) + 1e-6
    return jnp.where(mask, jnp.minimum(1.0, 3.0 * scale / jnp.maximum(jnp.abs(r), 1e-12)), 0.0)


def _lens_step(img, off, c, a, cn, an, okn, radius, sigma, max_shift, c0):
    """Two Gauss–Newton steps on (c, a) of one lenslet, neighbours fixed."""
    p, vals, mask = _window(img, c, off, radius + 2.0)
    rest = vals - _neighbours(p, cn, an, okn, radius, sigma)  # fixed this round

    def res(q):
        return q[2] * _disc(jnp.linalg.norm(p - q[None, :2], axis=-1), radius, sigma) - rest

    def step(_, q):
        r = res(q)
        w = _huber(r, mask)
        jac = jax.jacfwd(res)(q) * w[:, None]
        lhs = jac.T @ jac + (1e-6 * jnp.trace(jac.T @ jac) + 1e-12) * jnp.eye(3)
        return q - jnp.clip(jnp.linalg.solve(lhs, jac.T @ (r * w)), -1.0, 1.0)

    q = jax.lax.fori_loop(0, 2, step, jnp.concatenate([c, a[None]]))
    return c0 + jnp.clip(q[:2] - c0, -max_shift, max_shift), q[2]


def _shape_normal(img, off, c, a, cn, an, okn, use, radius, sigma):
    """Normal equations (2, 2), (2,) of one lenslet's window for the shared (R, σ)."""
    p, vals, mask = _window(img, c, off, radius + 2.0)
    mask = mask & use

    def res(q):
        return _model(p, c, a, cn, an, okn, q[0], q[1]) - vals

    q = jnp.stack([radius, sigma])
    r = res(q)
    w = _huber(r, mask)
    jac = jax.jacfwd(res)(q) * w[:, None]
    return jac.T @ jac, jac.T @ (r * w)


@partial(jax.jit, static_argnames=("half", "rounds"))
def _disc_kernel(img, c0, use, nb, nb_ok, radius, sigma, *, half, rounds):
    k = jnp.arange(-half, half + 1, dtype=jnp.float32)
    oy, ox = jnp.meshgrid(k, k, indexing="ij")
    off = jnp.stack([ox.reshape(-1), oy.reshape(-1)], -1)
    max_shift = 0.25 * 2.0 * radius
    a0 = jnp.ones(c0.shape[:2], jnp.float32)

    def one_round(carry, _):
        c, a, radius, sigma = carry
        cn, an = c[nb[..., 0], nb[..., 1]], a[nb[..., 0], nb[..., 1]]
        shape = jax.vmap(
            lambda c, a, cn, an, ok, u: _shape_normal(img, off, c, a, cn, an, ok, u, radius, sigma)
        )
        lhs, rhs = jax.lax.map(lambda x: shape(*x), (c, a, cn, an, nb_ok, use))
        lhs, rhs = lhs.sum((0, 1)), rhs.sum((0, 1))
        d = jnp.linalg.solve(lhs + 1e-9 * jnp.trace(lhs) * jnp.eye(2), rhs)
        radius = radius - jnp.clip(d[0], -0.5, 0.5)
        sigma = jnp.clip(sigma - jnp.clip(d[1], -0.2, 0.2), 0.1, 0.25 * radius)
        step = jax.vmap(
            lambda c, a, cn, an, ok, s: _lens_step(
                img, off, c, a, cn, an, ok, radius, sigma, max_shift, s
            )
        )
        c, a = jax.lax.map(lambda x: step(*x), (c, a, cn, an, nb_ok, c0))
        c = jnp.where(use[..., None], c, c0)
        return (c, a, radius, sigma), None

    (c, a, radius, sigma), _ = jax.lax.scan(one_round, (c0, a0, radius, sigma), None, length=rounds)
    return c, a, radius, sigma


def disc_centres(
    img: Float[ArrayLike, "H W"],
    centres: Float[ArrayLike, "n_t n_s 2"],
    use: Bool[ArrayLike, "n_t n_s"],
    pitch: float,
    *,
    rounds: int = 6,
) -> tuple[Float[ArrayLike, "n_t n_s 2"], Float[ArrayLike, "n_t n_s"], tuple[float, float]]:
    """Microimage centres of a hexagonal array by the joint disc model (module docstring).

    Args:
        img: dark-subtracted white over its local mean (lit level ≈ 1), *not* median-filtered.
        centres: starting centres (column, row), px: the lattice model or a first estimate
            within ~1 px.
        use: lenslets to refine (lit and whole); only those with all six neighbours in the
            array are, the others keep their start; all take part as neighbours (a fitted
            brightness each).
        pitch: microimage pitch, px (the disc's starting radius is half of it; sets the
            window, (2⌈pitch/2 + 3⌉ + 1)² px per lenslet).
        rounds: Jacobi rounds (static; 4–6 converge: the offsets' slope to the truth 0.93 after
            one round, 0.99 after four).

    Returns:
        centres (n_t, n_s, 2) px, each within half a pitch of its start; brightness per lenslet
        (n_t, n_s), in the units of ``img``; (R, σ) px of the disc.
    """
    pitch = float(pitch)
    half = math.ceil(0.5 * pitch + 3.0)
    c0 = jnp.asarray(centres, jnp.float32)
    nb, nb_ok = hex_neighbours(*c0.shape[:2])
    c, a, radius, sigma = _disc_kernel(
        jnp.asarray(img, jnp.float32),
        c0,
        jnp.asarray(use, bool) & jnp.asarray(nb_ok.all(-1)),
        jnp.asarray(nb, jnp.int32),
        jnp.asarray(nb_ok),
        jnp.float32(0.5 * pitch),
        jnp.float32(0.5),
        half=half,
        rounds=int(rounds),
    )
    return c, a, (float(radius), float(sigma))
