"""MLOS initialisation, MART reconstruction (Elsinga et al. 2006) and reconstruction quality Q.

MART here is the view-block form of the multiplicative update: for a block of ``B`` views,
with ``r = (I + ε)/(A E + ε)`` pixel by pixel,

    E ← E · exp( μ/B · Σ_views Aᵀ log r ),

i.e. ``E_j ← E_j · Π_i r_i^(μ w_ij / B)``: the classic pixel-wise MART factors of all pixels of
the block, applied together (``B = 1``: one view at a time, the usual matrix-free MART; ``B = K``:
simultaneous MART). Weights of one voxel in one view sum to ≤ 1, so each factor lies between
``min r^μ`` and ``max r^μ``. The volume stays non-negative by construction (a product of a
non-negative start and positive factors; pixels with ``I = 0`` drive their voxels to ≈ 0).
"""

from __future__ import annotations

import equinox as eqx
import jax.numpy as jnp
from jax import lax
from jaxtyping import ArrayLike, Float

from lffsi_jax.flow._batched import from_layout, prepare, prepared, to_layout
from lffsi_jax.flow._mart_settings import MARTSettings, mart_settings
from lffsi_jax.flow._project import back_slices, check_box, forward_views
from lffsi_jax.flow._projector import ViewGeometry
from lffsi_jax.flow._rectify import rectify_views
from lffsi_jax.flow._uniform import uniform_sum
from lffsi_jax.flow._views import blur_traced


class MARTResult(eqx.Module):
    """volume: ``(nz, ny, nx)`` reconstructed intensity; error: ``(iterations,)`` relative
    projection error ‖A E − I‖/‖I‖ (exact after each iteration with ``exact_error``, else
    accumulated over the blocks of the sweep before their update)."""

    volume: Float[ArrayLike, "nz ny nx"]
    error: Float[ArrayLike, " iterations"]


def _check_views(geom: ViewGeometry, views):
    if views.shape != (geom.n_views, *geom.view_shape):
        raise ValueError(
            f"views must have shape (K, n_t, n_s) = {(geom.n_views, *geom.view_shape)}, "
            f"got {views.shape}"
        )


def _scale_to(geom, e, views):
    proj = forward_views(geom, e, geom.disparity)
    return e * (jnp.sum(views) / jnp.maximum(jnp.sum(proj), 1e-30))


@eqx.filter_jit
def mlos(geom: ViewGeometry, views: Float[ArrayLike, "K n_t n_s"]) -> Float[ArrayLike, "nz ny nx"]:
    """Multiplicative line of sight: the geometric mean over the views that see a voxel of
    their normalised back-projected intensity ``Aᵀ_k I_k / Aᵀ_k 1``, scaled so that the total
    projected intensity matches the views. Zero wherever any view sees no light."""
    _check_views(geom, views)
    geom = prepare(geom)
    views = views.astype(jnp.float32)
    ones = jnp.ones((1, *geom.view_shape), jnp.float32)

    def step(carry, k):
        acc, cnt = carry
        d = lax.dynamic_slice_in_dim(geom.disparity, k, 1)
        w = back_slices(geom, ones, d)
        b = back_slices(geom, lax.dynamic_slice_in_dim(views, k, 1), d)
        seen = w > 1e-6
        logb = jnp.log(jnp.where(seen, jnp.maximum(b, 0.0) / jnp.where(seen, w, 1.0), 1.0))
        return (acc + jnp.where(seen, logb, 0.0), cnt + seen), None

    z = jnp.zeros(geom.vol_shape, jnp.float32)
    (acc, cnt), _ = lax.scan(step, (z, z), jnp.arange(geom.n_views))
    e = jnp.where(cnt > 0, jnp.exp(acc / jnp.maximum(cnt, 1.0)), 0.0)
    return _scale_to(geom, e, views)


def uniform_init(geom: ViewGeometry, views) -> Float[ArrayLike, "nz ny nx"]:
    """Constant volume whose total projected intensity matches the views (``Σ A 1`` in closed
    form, ``_uniform.py``: no projection of the views)."""
    c = jnp.sum(views.astype(jnp.float32)) / jnp.maximum(uniform_sum(geom), 1e-30)
    return jnp.full(geom.vol_shape, c, jnp.float32)


def projection_error(geom: ViewGeometry, volume, views, layout=False) -> Float[ArrayLike, ""]:
    """Relative projection error ‖A E − I‖ / ‖I‖ (``layout``: ``volume`` in the batched plan's
    layout)."""
    r = forward_views(geom, volume, geom.disparity, layout) - views
    return jnp.sqrt(jnp.sum(r**2) / jnp.sum(views**2))


def mart(
    geom: ViewGeometry,
    views: Float[ArrayLike, "K n_t n_s"],
    *,
    settings: MARTSettings | None = None,
    init: str | Float[ArrayLike, "nz ny nx"] = "mlos",
    **overrides,
) -> MARTResult:
    """MART reconstruction of the particle volume from perspective views.

    settings: a :class:`MARTSettings` (default: its defaults); any of its fields may also be
        given as a keyword (``iterations=10, relaxation=0.75, views_per_block=9, eps=1e-6,
        exact_error=True, view_blur=0.8``), replacing the value of ``settings``.
    init: ``"mlos"``, ``"uniform"`` or a non-negative start volume.

    Blocks of ``views_per_block`` views take every ``K / views_per_block``-th view so each spans
    the aperture. Float settings are traced: a new μ, ε or σ reuses the compiled function.
    """
    s = mart_settings(settings, **overrides)
    _check_views(geom, views)
    check_box(geom)
    k = geom.n_views
    if k % s.views_per_block:
        raise ValueError(f"views_per_block={s.views_per_block} must divide the number of views {k}")
    if isinstance(init, str):
        if init not in ("mlos", "uniform"):
            raise ValueError(f"init must be 'mlos', 'uniform' or a volume, got {init!r}")
    elif init.shape != geom.vol_shape:
        raise ValueError(f"init volume shape {init.shape} must be {geom.vol_shape}")
    return _mart(prepared(geom), views, s, init)


@eqx.filter_jit
def _mart(geom: ViewGeometry, views, s: MARTSettings, init) -> MARTResult:
    k = geom.n_views
    views = views.astype(jnp.float32)
    if geom.warp is not None:  # a distorting lens: the views on the affine grid (_rectify.py)
        views = jnp.maximum(rectify_views(views, geom.warp), 0.0)
    views = lax.cond(
        s.view_blur > 0, lambda v: blur_traced(v, s.view_blur, s.blur_radius), lambda v: v, views
    )
    if isinstance(init, str):
        e0 = mlos(geom, views) if init == "mlos" else uniform_init(geom, views)
    else:
        e0 = jnp.maximum(init.astype(jnp.float32), 0.0)
    lay = geom.plan is not None  # the batched path: the volume in its layout for the sweeps
    e0 = to_layout(geom, e0) if lay else e0
    n_blocks = k // s.views_per_block
    # block b holds the views b, b + n_blocks, …: strided reads of (B, n_blocks, …), no copy
    blk_views = views.reshape(s.views_per_block, n_blocks, *geom.view_shape)
    blk_disp = geom.disparity.reshape(s.views_per_block, n_blocks, *geom.disparity.shape[1:])
    e_abs = s.eps * jnp.mean(views)
    norm = jnp.sum(views**2)
    mu = s.relaxation / s.views_per_block

    def block(carry, b):
        e, sq = carry
        img = lax.dynamic_index_in_dim(blk_views, b, axis=1, keepdims=False)
        d = lax.dynamic_index_in_dim(blk_disp, b, axis=1, keepdims=False)
        proj = forward_views(geom, e, d, lay)
        logr = jnp.log((img + e_abs) / (proj + e_abs))
        e = back_slices(geom, logr, d, fn=lambda v, b: v * jnp.exp(mu * b), volume=e, layout=lay)
        return (e, sq + jnp.sum((proj - img) ** 2)), None

    def sweep(e, _):
        (e, sq), _ = lax.scan(block, (e, jnp.zeros((), jnp.float32)), jnp.arange(n_blocks))
        err = projection_error(geom, e, views, lay) if s.exact_error else jnp.sqrt(sq / norm)
        return e, err

    e, err = lax.scan(sweep, e0, None, length=s.iterations)
    return MARTResult(from_layout(geom, e) if lay else e, err)


def quality(
    reconstructed: Float[ArrayLike, "..."], truth: Float[ArrayLike, "..."]
) -> Float[ArrayLike, ""]:
    """Reconstruction quality Q = Σ E·T / √(Σ E² Σ T²) (Elsinga et al. 2006), 1 = perfect."""
    a = jnp.asarray(reconstructed, jnp.float32).ravel()
    b = jnp.asarray(truth, jnp.float32).ravel()
    return jnp.vdot(a, b) / jnp.sqrt(jnp.vdot(a, a) * jnp.vdot(b, b))
