"""Global depth search before the local fit: a particle's lateral position is well determined
by the centre view, its depth is not (a MART seed is elongated along z, and the lenslet-box
misfit has local minima about a microlens apart in z). Each particle's line of sight through
the centre view (the image position of its start there held fixed, x, y following it as z
changes, through the same projector the fit uses) is scanned over ``±settings.search_mm``:
``settings.search_samples`` samples, then as many again over ±1 coarse step around the best.
The score of a sample is the light the particle model explains there, ``max(⟨g, d⟩, 0)² /
⟨g, g⟩`` (``g``: the unit-intensity image at the fit's σ on the sample's patches, ``d``: the
views there less the other particles): the drop of the least-squares misfit when the particle
is put at that sample with its best intensity ``⟨g, d⟩ / ⟨g, g⟩``, comparable between samples
whose patches differ. Vmapped over particles and samples, inside the jitted refinement."""

from __future__ import annotations

import jax
import jax.numpy as jnp
from jax import lax
from jaxtyping import ArrayLike, Float

from lffsi_jax.track._model import gaussian, inside, patch_pixels, project_views, sample
from lffsi_jax.track._settings import LocateSettings

_NEWTON = 3  # Newton steps putting a sample's x, y back on the centre view's line of sight


def sight_line(
    projector, u_c, xyz0: Float[ArrayLike, "3"], z: Float[ArrayLike, " S"]
) -> Float[ArrayLike, "S 3"]:
    """Points ``(S, 3)`` mm at depths ``z`` whose projection into the centre view ``u_c (2,)``
    is that of ``xyz0`` (the line of sight through it, curved as the projector is)."""

    def proj(xy, zz):
        return projector(jnp.concatenate([xy, zz[None]])[None, :], u_c)[0]

    target = proj(xyz0[:2], xyz0[2])
    jac = jax.jacfwd(lambda p: projector(p[None, :], u_c)[0])(xyz0)  # (2, 3)
    slope = -jnp.linalg.solve(jac[:, :2], jac[:, 2])  # dx, dy / dz at the start

    def one(zz):
        def newton(_, xy):
            return xy - jnp.linalg.solve(jax.jacfwd(proj)(xy, zz), proj(xy, zz) - target)

        xy = lax.fori_loop(0, _NEWTON, newton, xyz0[:2] + slope * (zz - xyz0[2]))
        return jnp.concatenate([xy, zz[None]])

    return jax.vmap(one)(z)


def _scores(projector, uv, pts, resid, own, sigma, settings: LocateSettings, resample):
    """Explained light and best intensity of the particle at each of ``pts (S, 3)``; ``resid``:
    views less all particles; ``own(pix)``: this particle's current image at pixels."""

    def one(p):
        st = project_views(projector, uv, p, resample)
        pix = patch_pixels(st, settings.radius)
        mask = inside(pix, resid.shape[1:])
        d = (sample(resid, pix) + own(pix)) * mask
        g = gaussian(pix, st[:, None, :], 1.0, sigma, settings.pixel_area) * mask
        gd, gg = jnp.sum(g * d), jnp.maximum(jnp.sum(g * g), 1e-12)
        return jnp.maximum(gd, 0.0) ** 2 / gg, jnp.maximum(gd, 0.0) / gg

    return jax.vmap(one)(pts)


def own_image(pix, st0, q_p, settings: LocateSettings) -> Float[ArrayLike, "K m"]:
    """A particle's current image ``q_p`` (projected at ``st0 (K, 2)``) at pixels ``pix (K, m,
    2)``, truncated to its patch as ``render`` draws it."""
    box = jnp.round(st0).astype(jnp.int32)
    near = jnp.all(jnp.abs(pix - box[:, None, :]) <= settings.radius, axis=-1)
    return gaussian(pix, st0[:, None, :], q_p[3], q_p[4], settings.pixel_area) * near


def depth_search(
    projector,
    uv: Float[ArrayLike, "K 2"],
    centre: int,
    q_p: Float[ArrayLike, "5"],
    resid: Float[ArrayLike, "K T S"],
    settings: LocateSettings,
    resample: int,
) -> Float[ArrayLike, "5"]:
    """One particle's parameters ``q_p`` (x, y, z mm, intensity, σ px) moved to the best
    sample of its line of sight in view ``centre`` (coarse, then fine), with the intensity
    that explains it best; ``resid``: the views less the rendering of all particles (this one
    included, at ``q_p``)."""
    n_s = settings.search_samples
    span = settings.search_mm
    grid = jnp.linspace(-1.0, 1.0, n_s)
    step = 2.0 * span / max(n_s - 1, 1)
    st0 = project_views(projector, uv, q_p[:3], resample)

    def best(z):
        pts = sight_line(projector, uv[centre], q_p[:3], z)
        own = lambda pix: own_image(pix, st0, q_p, settings)  # noqa: E731
        score, inten = _scores(projector, uv, pts, resid, own, q_p[4], settings, resample)
        k = jnp.argmax(score)
        return pts[k], inten[k]

    p, _ = best(q_p[2] + span * grid)
    p, inten = best(p[2] + step * grid)
    return jnp.concatenate([p, inten[None], q_p[4:]])
