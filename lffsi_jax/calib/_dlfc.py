"""Direct Light Field Calibration (Hall et al. 2018): the polynomial (s, t) = P(x, y, z, u, v).

P holds every monomial of the five normalised coordinates up to total order K (K = 3: 56
terms, K = 4: 126 terms). Optionally (``z_order`` Z > K) it also holds the higher depth
powers of the constant and linear terms, z^j·m for m ∈ {1, x, y, u, v} up to total degree Z:
the true mapping depends on depth through 1/(S_o + z), which a cubic in z misses by ±0.2
microlenses of depth over ±20 mm (Table 1 camera), while K = 3, Z = 5 (66 terms) fits it
as well as K = 4 without the 60 extra lateral terms that noisy dot data cannot pin down. Each
coordinate is mapped to [-1, 1] by the span of the fitting data before the basis is formed,
which keeps the design matrix well conditioned; the fit is linear least squares (SVD,
float64). (x, y, z) in mm, (u, v) in pixels from the microimage centre, (s, t) continuous
lenslet coordinates (perspective-view pixels at native resolution).
"""

from __future__ import annotations

import itertools
from typing import NamedTuple

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import ArrayLike, Float

from lffsi_jax._types import FloatLike, NumArray

N_VARS = 5
VARIABLES = ("x", "y", "z", "u", "v")


def exponents(order: int, z_order: int = 0) -> np.ndarray:
    """All exponent tuples (x, y, z, u, v) of total degree ≤ ``order``, graded order, then (if
    ``z_order`` > ``order``) the depth terms z^j·m, m ∈ {1, x, y, u, v}, of total degree
    ``order`` < d ≤ ``z_order``; shape (n_terms, 5)."""
    if int(order) < 1:
        raise ValueError(f"DLFC order must be at least 1, got {order}")
    if int(z_order) not in (0,) and int(z_order) <= int(order):
        raise ValueError(f"DLFC z_order must be 0 (none) or above order = {order}, got {z_order}")
    rows = [
        e
        for d in range(int(order) + 1)
        for e in itertools.product(range(d + 1), repeat=N_VARS)
        if sum(e) == d
    ]
    base = sorted(rows, key=lambda e: (sum(e), tuple(-v for v in e)))
    extra = []
    for d in range(int(order) + 1, int(z_order) + 1):
        extra.append((0, 0, d, 0, 0))
        for k in (0, 1, 3, 4):  # x, y, u, v
            e = [0, 0, d - 1, 0, 0]
            e[k] = 1
            extra.append(tuple(e))
    return np.array(base + extra, dtype=np.int32)


def powers(q: Float[ArrayLike, "... d"], order: int) -> Float[ArrayLike, "... d p"]:
    """q**0 … q**order by repeated products (exact derivatives at q = 0, unlike ``q ** k``)."""
    reps = jnp.broadcast_to(q[..., None], (*q.shape, order))
    return jnp.cumprod(jnp.concatenate([jnp.ones_like(q)[..., None], reps], axis=-1), axis=-1)


def _basis(q: Float[ArrayLike, "5"], exps: NumArray, order: int) -> Float[ArrayLike, " n_terms"]:
    """Monomials of normalised coordinates ``q`` for the exponent table ``exps``."""
    pw = powers(q, order)  # (5, K+1)
    return jnp.prod(pw[jnp.arange(N_VARS)[None, :], exps], axis=1)


def default_z_order(order: int, n_depths: int) -> int:
    """Depth-term degree used when none is given: 5 for a cubic DLFC calibrated at ≥ 7 depths
    (a degree-5 depth dependence needs 6 depths, one more keeps it determined), else 0."""
    return 5 if int(order) == 3 and int(n_depths) >= 7 else 0


class DLFC(eqx.Module):
    """A fitted DLFC polynomial.

    Attributes:
        coeffs: polynomial coefficients, shape (n_terms, 2) (columns s, t; lenslets).
        center, half_range: normalisation q = (p − center)/half_range of p = (x, y, z, u, v).
        order: total polynomial order K (static).
        z_order: highest degree of the extra depth terms (0: none; see module doc) (static).
    """

    coeffs: Float[ArrayLike, "n_terms 2"]
    center: Float[ArrayLike, "5"]
    half_range: Float[ArrayLike, "5"]
    order: int = eqx.field(static=True)
    z_order: int = eqx.field(static=True, default=0)

    @property
    def exponents(self) -> np.ndarray:
        return exponents(self.order, self.z_order)

    @property
    def degree(self) -> int:
        """Highest total degree of any term."""
        return max(self.order, self.z_order)

    def normalise(
        self, xyz: Float[ArrayLike, "... 3"], uv: Float[ArrayLike, "... 2"]
    ) -> Float[ArrayLike, "... 5"]:
        p = jnp.concatenate(_split(xyz, uv), axis=-1)
        lead = (1,) * (p.ndim - 1)
        return (p - self.center.reshape(*lead, 5)) / self.half_range.reshape(*lead, 5)

    def __call__(
        self, xyz: Float[ArrayLike, "3"], uv: Float[ArrayLike, "2"]
    ) -> Float[ArrayLike, "2"]:
        """(s, t) (lenslets) of one world point ``xyz`` (mm) in perspective ``uv`` (px)."""
        q = self.normalise(xyz, uv)
        return _basis(q, self.exponents, self.degree) @ self.coeffs


def _split(xyz, uv):
    xyz, uv = jnp.asarray(xyz), jnp.asarray(uv)
    if xyz.shape[-1:] != (3,) or uv.shape[-1:] != (2,):
        raise ValueError(f"need xyz (..., 3) and uv (..., 2), got {xyz.shape} and {uv.shape}")
    shape = jnp.broadcast_shapes(xyz.shape[:-1], uv.shape[:-1])
    return jnp.broadcast_to(xyz, (*shape, 3)), jnp.broadcast_to(uv, (*shape, 2))


@eqx.filter_jit
def dlfc_map(
    dlfc: DLFC, xyz: Float[ArrayLike, "... 3"], uv: Float[ArrayLike, "... 2"]
) -> Float[ArrayLike, "... 2"]:
    """DLFC forward map over any batch shape (broadcast): world mm, view px → (s, t) lenslets."""
    xyz, uv = _split(xyz, uv)
    shape = xyz.shape[:-1]
    out = jax.vmap(dlfc)(
        xyz.reshape(-1, 3).astype(dlfc.coeffs.dtype), uv.reshape(-1, 2).astype(dlfc.coeffs.dtype)
    )
    return out.reshape(*shape, 2)


class FitReport(NamedTuple):
    """Reprojection errors of a DLFC fit: RMS of the 2D error as a length in lenslet pitches,
    |(Δs, aspect·Δt)| (``aspect`` = row spacing / pitch: 1 rectangular, √3/2 hexagonal, where
    t counts lenslet rows). ``residuals`` stay in view units (s, t)."""

    rms: float
    max_error: float
    condition_number: float
    depths: NumArray  # (n_depths,) mm
    rms_per_depth: NumArray  # (n_depths,)
    points_per_depth: NumArray  # (n_depths,)
    views: NumArray  # (n_views, 2) px
    rms_per_view: NumArray  # (n_views,)
    residuals: NumArray  # (n, 2) fitted − measured, (s, t) view units
    aspect: float = 1.0

    def errors(self) -> NumArray:
        """(n,) length of each residual, lenslet pitches."""
        return np.hypot(self.residuals[:, 0], self.aspect * self.residuals[:, 1])


class IllConditionedFit(ValueError):
    """The correspondences cannot determine the polynomial (too few depths or views)."""


def _solve(a, b):
    """Column-equilibrated SVD least squares in float64; returns (coefficients, singular values)."""
    norms = jnp.sqrt(jnp.sum(a**2, axis=0))
    norms = jnp.where(norms > 0, norms, 1.0)
    u, sv, vt = jnp.linalg.svd(a / norms[None, :], full_matrices=False)
    cut = sv > sv[0] * 1e-13
    coef = vt.T @ (jnp.where(cut, 1.0 / jnp.where(cut, sv, 1.0), 0.0)[:, None] * (u.T @ b))
    return coef / norms[:, None], sv


@jax.jit
def _fit_kernel(q, st, weight, exps_onehot):
    """Design matrix + SVD solve (jitted; ``exps_onehot`` carries the static exponent table;
    rows of ``weight`` 0 are padding, so that a power-of-two row count compiles once)."""
    order = exps_onehot.shape[2] - 1
    a = jnp.prod(jnp.einsum("nvk,tvk->ntv", powers(q, order), exps_onehot), axis=2)
    a = a * weight[:, None]
    coef, sv = _solve(a, st * weight[:, None])
    return coef, sv, a @ coef - st * weight[:, None]


def _padded(n: int) -> int:
    return max(256, 1 << (int(n) - 1).bit_length())


def fit_dlfc(
    xyz: Float[ArrayLike, "n _3"],  # shape validated below, with a message
    uv: Float[ArrayLike, "n 2"],
    st: Float[ArrayLike, "n 2"],
    *,
    order: int = 3,
    z_order: int = 0,
    max_condition: FloatLike = 1e8,
    aspect: float = 1.0,
) -> tuple[DLFC, FitReport]:
    """Fit the DLFC polynomial to correspondences (x, y, z; u, v) → (s, t).

    Args:
        xyz: world points, mm. uv: perspective of each observation, px. st: measured image
            positions, lenslets.
        order: total polynomial order K (the paper: 3 or 4).
        z_order: extra depth terms up to this degree (0: none; e.g. 5 with K = 3).
        max_condition: largest accepted condition number of the column-scaled design matrix.
        aspect: row spacing / pitch of the lenslet array (√3/2 hexagonal): the report's errors
            are lengths in pitches, Δt scaled by it (the fit is the same: s and t have separate
            coefficients).

    Returns:
        the model (float32 coefficients unless x64 is on) and a :class:`FitReport`.

    Raises:
        IllConditionedFit (a ValueError) when the data cannot determine a K-th order
        polynomial (e.g. all positions at one depth, fewer than K + 1 depths or views).
    """
    xyz, uv, st = (np.asarray(a, dtype=np.float64) for a in (xyz, uv, st))
    if (
        xyz.ndim != 2
        or xyz.shape[1] != 3
        or uv.shape != (xyz.shape[0], 2)
        or st.shape != (xyz.shape[0], 2)
    ):
        raise ValueError(
            f"need xyz (n, 3), uv (n, 2), st (n, 2); got {xyz.shape}, {uv.shape}, {st.shape}"
        )
    exps = exponents(order, z_order)
    degree = max(int(order), int(z_order))
    p = np.concatenate([xyz, uv], axis=1)
    lo, hi = p.min(axis=0), p.max(axis=0)
    for k, name in sorted(enumerate(VARIABLES), key=lambda kv: kv[1] != "z"):  # depth first
        n_distinct = np.unique(np.round(p[:, k], 9)).size
        need = degree if name == "z" else order
        if n_distinct <= need:
            what = "depths (calibration positions)" if name == "z" else f"distinct {name} values"
            raise IllConditionedFit(
                f"ill-conditioned DLFC fit: {name} takes {n_distinct} distinct value(s); "
                f"a degree-{need} polynomial needs at least {need + 1} {what} (add "
                "positions or lower --order/--z-order)"
            )
    if xyz.shape[0] < exps.shape[0]:
        raise IllConditionedFit(
            f"ill-conditioned DLFC fit: {xyz.shape[0]} correspondences for "
            f"{exps.shape[0]} coefficients"
        )
    center, half = 0.5 * (lo + hi), 0.5 * (hi - lo)
    onehot = (exps[:, :, None] == np.arange(degree + 1)[None, None, :]).astype(np.float64)
    with jax.enable_x64(True):
        n, pad = xyz.shape[0], _padded(xyz.shape[0]) - xyz.shape[0]
        q = np.pad((p - center) / half, ((0, pad), (0, 0)))
        w = np.pad(np.ones(n), (0, pad))
        st_pad = np.pad(st, ((0, pad), (0, 0)))
        coef, sv, res = _fit_kernel(
            jnp.asarray(q), jnp.asarray(st_pad), jnp.asarray(w), jnp.asarray(onehot)
        )
        coef, sv, res = np.asarray(coef), np.asarray(sv), np.asarray(res)[:n]
    cond = float(sv[0] / sv[-1]) if sv[-1] > 0 else float("inf")
    if not cond < max_condition:
        raise IllConditionedFit(
            f"ill-conditioned DLFC fit: condition number {cond:.3g} > {max_condition:.3g} "
            "(the positions/views do not span x, y, z, u, v; lower --order or add positions)"
        )
    model = DLFC(
        jnp.asarray(coef), jnp.asarray(center), jnp.asarray(half), int(order), int(z_order)
    )
    return model, _report(xyz, uv, res, cond, float(aspect))


def _report(xyz, uv, res, cond, aspect) -> FitReport:
    err2 = res[:, 0] ** 2 + (aspect * res[:, 1]) ** 2
    depths, di = np.unique(np.round(xyz[:, 2], 6), return_inverse=True)
    views, vi = np.unique(np.round(uv, 6), axis=0, return_inverse=True)
    vi = vi.reshape(-1)
    per = lambda idx, n: np.sqrt(  # noqa: E731
        np.bincount(idx, err2, n) / np.maximum(np.bincount(idx, None, n), 1)
    )
    return FitReport(
        rms=float(np.sqrt(err2.mean())),
        max_error=float(np.sqrt(err2.max())),
        condition_number=cond,
        depths=depths,
        rms_per_depth=per(di, depths.size),
        points_per_depth=np.bincount(di, None, depths.size).astype(int),
        views=views,
        rms_per_view=per(vi, views.shape[0]),
        residuals=res,
        aspect=aspect,
    )
