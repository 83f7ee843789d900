"""Perspective views: synthetic ones for tests and studies, rendered by a route independent of
the MART projector (particle centres projected with any projector and drawn as Gaussian blobs;
a textured surface seen along each perspective's chief rays), and the Gaussian view blur that
matches decoded plenoptic views to MART's footprint."""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
from jax import lax
from jaxtyping import ArrayLike, Float

from lffsi_jax._types import FloatLike
from lffsi_jax.flow._mart_settings import BLUR_RADIUS
from lffsi_jax.optics import Camera, rtm


def _blob_image(st, val, view_shape, sigma, radius):
    nt, ns = view_shape
    o = jnp.arange(-radius, radius + 1)
    offs = jnp.stack(jnp.meshgrid(o, o, indexing="xy"), -1).reshape(-1, 2)
    c = jnp.round(st)[:, None, :] + offs[None]
    w = jnp.exp(-0.5 * jnp.sum((c - st[:, None, :]) ** 2, axis=-1) / sigma**2)
    w = w / (2 * jnp.pi * sigma**2) * val[:, None]
    ci = c.astype(jnp.int32)
    inside = (ci[..., 0] >= 0) & (ci[..., 0] < ns) & (ci[..., 1] >= 0) & (ci[..., 1] < nt)
    flat = jnp.where(inside, ci[..., 1] * ns + ci[..., 0], nt * ns)
    return (
        jnp.zeros(nt * ns, jnp.float32).at[flat.ravel()].add(w.ravel(), mode="drop").reshape(nt, ns)
    )


def _gauss_1d(x, k, axis: int):
    """Convolution with the ``2r + 1`` taps ``k`` along ``axis``, edge values repeated (SciPy
    ``mode="nearest"``)."""
    r = (k.shape[0] - 1) // 2
    pad = [(0, 0)] * x.ndim
    pad[axis] = (r, r)
    xp = jnp.pad(x, pad, mode="edge")
    n = x.shape[axis]
    return sum(k[i] * lax.slice_in_dim(xp, i, i + n, axis=axis) for i in range(2 * r + 1))


def gauss_taps(sigma: Float[ArrayLike, ""], radius: int) -> Float[ArrayLike, " taps"]:
    """``2·radius + 1`` normalised Gaussian taps of σ = ``sigma`` px (traced), zero beyond SciPy's
    truncation ``int(4σ + 0.5)`` (as ``scipy.ndimage.gaussian_filter``); σ = 0: a unit impulse."""
    i = jnp.arange(-radius, radius + 1, dtype=jnp.float32)
    keep = jnp.abs(i) <= jnp.floor(4.0 * sigma + 0.5)
    k = jnp.where(keep, jnp.exp(-0.5 * (i / jnp.maximum(sigma, 1e-6)) ** 2), 0.0)
    return k / jnp.sum(k)


def blur_traced(views: Float[ArrayLike, "K n_t n_s"], sigma: Float[ArrayLike, ""], radius: int):
    """Separable Gaussian blur of every view with a traced σ and a static tap radius."""
    k = gauss_taps(sigma, radius)
    return _gauss_1d(_gauss_1d(views.astype(jnp.float32), k, 1), k, 2)


@eqx.filter_jit
def _blur(views, sigma, radius: int):
    return blur_traced(views, sigma, radius)


def blur_views(
    views: Float[ArrayLike, "K n_t n_s"], sigma: FloatLike
) -> Float[ArrayLike, "K n_t n_s"]:
    """Separable Gaussian blur of σ = ``sigma`` view pixels (lenslets) of every view (σ traced:
    values below 1.125 share one compilation).

    A decoded plenoptic view is lenslet-quantised: an in-focus particle lights one lenslet per
    view, while MART's bilinear footprint spreads a voxel over four; σ ≈ 0.8 lenslets makes the
    data and the model agree (``benchmarks/RESULTS.md``, "lffsi run pipeline")."""
    s = float(sigma)
    if not s > 0:
        raise ValueError(f"view blur σ must be > 0 lenslets, got {sigma}")
    return _blur(views, jnp.asarray(s, jnp.float32), max(BLUR_RADIUS, int(4.0 * s + 0.5)))


@eqx.filter_jit
def _particle_views(
    projector, uv, view_shape: tuple[int, int], positions, intensities, sigma_px, radius: int
):
    val = jnp.ones(positions.shape[0], jnp.float32) if intensities is None else intensities
    pos = jnp.asarray(positions, jnp.float32)
    return jax.lax.map(
        lambda u: _blob_image(projector(pos, u), val, view_shape, sigma_px, radius),
        jnp.asarray(uv, jnp.float32),
    )


def particle_views(
    projector,
    uv: Float[ArrayLike, "K 2"],
    view_shape: tuple[int, int],
    positions: Float[ArrayLike, "n 3"],
    intensities: Float[ArrayLike, " n"] | None = None,
    *,
    sigma_px: FloatLike = 0.7,
    radius: int = 2,
) -> Float[ArrayLike, "K n_t n_s"]:
    """Perspective views ``P_{u,v}[t, s]`` of point particles drawn as Gaussian blobs of σ =
    ``sigma_px`` lenslets (traced; peak-normalised to unit volume × intensity) at their
    projections, truncated ``radius`` px (static) around the nearest pixel."""
    return _particle_views(
        projector,
        uv,
        tuple(int(v) for v in view_shape),
        positions,
        intensities,
        jnp.asarray(sigma_px, jnp.float32),
        int(radius),
    )


def chief_ray(
    camera: Camera, st: Float[ArrayLike, "2"], uv: Float[ArrayLike, "2"]
) -> Float[ArrayLike, "4"]:
    """World ray ``(x0, y0, tx, ty)`` seen by perspective ``uv`` at lenslet coordinates ``st``."""
    lat = camera.lattice
    local = jnp.stack(
        [(st[0] - (lat.n_s - 1) / 2) * lat.pitch, (st[1] - (lat.n_t - 1) / 2) * lat.row_spacing]
    )
    x_mla = lat._rot() @ local + lat.offset  # inverse of Lattice.fractional_index
    xa = camera.baseline(uv)
    th = (x_mla - xa) / camera.image_distance
    th = th + xa / camera.main_focal  # undo the thin main lens (θ' = θ − x/F)
    x0, th0 = rtm.apply(jnp.linalg.inv(camera.object_to_lens(0.0)), xa, th)
    return jnp.concatenate([x0, -th0])


@eqx.filter_jit
def surface_views(
    camera: Camera, surface, uv: Float[ArrayLike, "K 2"]
) -> Float[ArrayLike, "K n_t n_s"]:
    """Perspective views of a textured surface (``intersect`` / ``radiance`` as in
    ``synth``), one chief ray per lenslet and perspective (no antialiasing)."""
    nt, ns = camera.lattice.n_t, camera.lattice.n_s
    t, s = jnp.meshgrid(
        jnp.arange(nt, dtype=jnp.float32), jnp.arange(ns, dtype=jnp.float32), indexing="ij"
    )
    st = jnp.stack([s.ravel(), t.ravel()], axis=-1)

    def one(u):
        def px(p):
            ray = chief_ray(camera, p, u)
            z, hit = surface.intersect(ray)
            return jnp.where(hit, surface.radiance(ray, z), 0.0)

        return jax.vmap(px)(st).reshape(nt, ns)

    return jax.lax.map(one, jnp.asarray(uv, jnp.float32))
