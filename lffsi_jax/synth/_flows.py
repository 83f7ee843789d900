"""Particle fields and analytic flows with ground truth.

The Gaussian vortex ring (Fahringer & Thurow 2018 style): a ring of radius R about an
axis, each meridional cross-section carrying a Lamb–Oseen-type core,
u_θ(r) = Γ/(2πr)·(1 − exp(−r²/σ²)), r = distance from the core circle. Velocities are
displacements in mm per frame.
"""

from __future__ import annotations

from collections.abc import Sequence

import equinox as eqx
import jax
import jax.numpy as jnp
from jaxtyping import ArrayLike, Float, PRNGKeyArray

from lffsi_jax._types import FloatLike
from lffsi_jax.optics._lattice import along_last


def particle_count(density_ppm: FloatLike, n_lenslets: int) -> int:
    """Particles for a seeding density in particles per microlens (ppm) over the array."""
    return int(round(density_ppm * n_lenslets))


def random_particles(
    key: PRNGKeyArray, n: int, volume: Float[ArrayLike, "3 2"] | Sequence[tuple[float, float]]
) -> Float[ArrayLike, "n 3"]:
    """``n`` positions uniform in the box ``volume = [[x0, x1], [y0, y1], [z0, z1]]`` (mm)."""
    vol = jnp.asarray(volume, dtype=float)
    u = jax.random.uniform(key, (n, 3))
    return vol[None, :, 0] + u * (vol[None, :, 1] - vol[None, :, 0])


_EULER_GAMMA = 0.5772156649015329


@jax.custom_jvp
def _log_plus_e1(x):
    """ln x + E1(x) = Ein(x) − γ, smooth at 0; its derivative (1 − e^(−x))/x is elementary and
    exact (custom JVP). Value: the Ein series below 1, Abramowitz & Stegun 5.1.56 above
    (|error| < 5e-5·E1(x) ≤ 1e-5)."""
    k = jnp.arange(1, 12, dtype=jnp.result_type(x)).reshape((1,) * jnp.ndim(x) + (11,))
    xs = jnp.minimum(x, 1.0)[..., None]
    ein = jnp.sum(
        (-1.0) ** (k + 1) * xs**k / (k * jnp.exp(jax.scipy.special.gammaln(k + 1))), axis=-1
    )
    xl = jnp.maximum(x, 1.0)
    e1 = jnp.exp(-xl) / xl * (xl**2 + 2.334733 * xl + 0.250621) / (xl**2 + 3.330657 * xl + 1.681534)
    return jnp.where(x < 1.0, ein - _EULER_GAMMA, jnp.log(xl) + e1)


@_log_plus_e1.defjvp
def _log_plus_e1_jvp(primals, tangents):
    (x,), (dx,) = primals, tangents
    return _log_plus_e1(x), -jnp.expm1(-x) / x * dx


def _stokes_stream(rho, a, radius, core, circulation):
    """Stokes stream function ψ(ρ, a) of the ring: ρ times the 2D stream function of a pair of
    Gaussian (Lamb–Oseen) cores at ρ = ±R with opposite circulation,
    φ(r) = Γ/(4π)·(ln r² + E1(r²/σ²)) (+ const), which is smooth at r = 0 and odd in ρ."""
    r1 = ((rho - radius) ** 2 + a**2) / core**2 + 1e-12
    r2 = ((rho + radius) ** 2 + a**2) / core**2 + 1e-12
    return rho * circulation / (4 * jnp.pi) * (_log_plus_e1(r2) - _log_plus_e1(r1))


class VortexRing(eqx.Module):
    """Stationary Gaussian vortex ring, divergence-free by construction.

    The axisymmetric field derives from a Stokes stream function ψ(ρ, a) (ρ: distance from the
    axis, a: axial coordinate): u_ρ = −(1/ρ)∂ψ/∂a, u_a = (1/ρ)∂ψ/∂ρ, with ψ = ρ·φ and φ the
    stream function of two Gaussian cores of circulation ±Γ at ρ = ±R (each core's swirl is
    u_θ(r) = Γ/(2πr)·(1 − exp(−r²/σ²))). The flow through the ring runs along +axis.

    Attributes:
        center: ring centre (mm), shape (3,).
        axis: unit vector of the ring axis (the direction of the induced flow through the ring).
        radius: ring radius R, mm.
        core: core radius σ, mm.
        circulation: Γ, mm²/frame (peak swirl ≈ 0.32·Γ/σ mm/frame at r ≈ 1.12σ from the core).
    """

    center: Float[ArrayLike, "3"]
    axis: Float[ArrayLike, "3"]
    radius: Float[ArrayLike, ""]
    core: Float[ArrayLike, ""]
    circulation: Float[ArrayLike, ""]

    def __init__(
        self, center=(0.0, 0.0, 0.0), axis=(1.0, 0.0, 0.0), radius=8.0, core=2.5, circulation=20.0
    ):
        f = lambda v: jnp.asarray(v, dtype=float)  # noqa: E731
        a = f(axis)
        self.center, self.axis = f(center), a / jnp.linalg.norm(a)
        self.radius, self.core, self.circulation = f(radius), f(core), f(circulation)

    def velocity(self, p: Float[ArrayLike, "... 3"]) -> Float[ArrayLike, "... 3"]:
        """Displacement field (mm/frame) at points ``p`` (mm)."""
        axis = along_last(self.axis, p)
        d = p - along_last(self.center, p)
        a = jnp.sum(d * axis, axis=-1)  # axial coordinate
        radial = d - a[..., None] * axis
        # off the axis by ≥ 1e-3 R: ψ/ρ is a difference of nearly equal values there (float32)
        rho = jnp.maximum(jnp.sqrt(jnp.sum(radial**2, axis=-1)), 1e-3 * self.radius)
        e_rho = radial / rho[..., None]
        stream = lambda r, z: _stokes_stream(r, z, self.radius, self.core, self.circulation)  # noqa: E731
        d_rho, d_a = jax.vmap(jax.grad(stream, argnums=(0, 1)))(rho.reshape(-1), a.reshape(-1))
        u_rho = (-d_a / rho.reshape(-1)).reshape(rho.shape)
        u_a = (d_rho / rho.reshape(-1)).reshape(rho.shape)
        return u_rho[..., None] * e_rho + u_a[..., None] * axis


class UniformFlow(eqx.Module):
    """The same displacement everywhere (mm/frame), shape (3,): a uniform shift, the simplest
    flow whose truth needs no model (every PIV vector should read it)."""

    displacement: Float[ArrayLike, "3"]

    def __init__(self, displacement=(0.3, 0.0, 0.0)):
        self.displacement = jnp.asarray(displacement, dtype=float)

    def velocity(self, p: Float[ArrayLike, "... 3"]) -> Float[ArrayLike, "... 3"]:
        """Displacement field (mm/frame) at points ``p`` (mm)."""
        return jnp.broadcast_to(self.displacement, p.shape)


def advect(
    flow,
    points: Float[ArrayLike, "n 3"],
    dt: FloatLike | Float[ArrayLike, "n 1"] = 1.0,
    substeps: int = 4,
) -> Float[ArrayLike, "n 3"]:
    """Move ``points`` through the steady field ``flow.velocity`` over ``dt`` frames (RK4; one
    ``dt`` or one per point)."""
    h = dt / substeps

    def step(p, _):
        k1 = flow.velocity(p)
        k2 = flow.velocity(p + 0.5 * h * k1)
        k3 = flow.velocity(p + 0.5 * h * k2)
        k4 = flow.velocity(p + h * k3)
        return p + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4), None

    out, _ = jax.lax.scan(step, points, None, length=substeps)
    return out


def wrap_into(
    points: Float[ArrayLike, "n 3"], volume: Float[ArrayLike, "3 2"] | Sequence[tuple[float, float]]
) -> Float[ArrayLike, "n 3"]:
    """Periodically wrap points back into the seeding box (keeps the density constant)."""
    vol = jnp.asarray(volume, dtype=float)
    lo, size = vol[None, :, 0], vol[None, :, 1] - vol[None, :, 0]
    return lo + jnp.mod(points - lo, size)


def enter_through_inflow(
    flow,
    points: Float[ArrayLike, "n 3"],
    volume: Float[ArrayLike, "3 2"] | Sequence[tuple[float, float]],
    key: PRNGKeyArray,
    candidates: int = 64,
) -> Float[ArrayLike, "n 3"]:
    """Replace every point of ``points`` (already advected, mm) that has left the box by a
    particle that entered it during the frame.

    The entry point is drawn on the box surface with probability ∝ the inward flux ``u·n`` there
    (importance resampling of ``candidates`` area-uniform surface points), then advected inwards
    by a uniform fraction of one frame. With a divergence-free ``flow`` the seeding density stays
    uniform, and closed orbits inside the box keep their own particles. Periodic wrapping
    (:func:`wrap_into`) instead re-enters a particle on the opposite face, where a non-periodic
    flow may carry it onto a closed orbit it never leaves: over hundreds of frames a vortex ring's
    core collects the seeding. Points on a surface without inflow fall back to a uniform draw in
    the box.
    """
    vol = jnp.asarray(volume, dtype=jnp.result_type(float))
    p = jnp.asarray(points, vol.dtype)
    lo, hi = vol[None, :, 0], vol[None, :, 1]
    size = vol[:, 1] - vol[:, 0]
    n = p.shape[0]
    k_face, k_pos, k_pick, k_tau, k_box = jax.random.split(key, 5)
    area = jnp.stack([size[1] * size[2], size[0] * size[2], size[0] * size[1]])
    face = jax.random.categorical(k_face, jnp.log(jnp.repeat(area, 2)), shape=(n, candidates))
    axis, high = face // 2, (face % 2)[..., None]
    c = lo[None] + jax.random.uniform(k_pos, (n, candidates, 3), vol.dtype) * size[None, None]
    on_face = jax.nn.one_hot(axis, 3, dtype=vol.dtype)
    c = jnp.where(on_face > 0, jnp.where(high == 1, hi[None], lo[None]), c)
    inward = on_face * jnp.where(high == 1, -1.0, 1.0)
    flux = jnp.maximum(jnp.sum(flow.velocity(c) * inward, axis=-1), 0.0)
    pick = jax.random.categorical(k_pick, jnp.log(flux + 1e-30), axis=-1)
    entry = jnp.take_along_axis(c, pick[:, None, None], axis=1)[:, 0]
    tau = jax.random.uniform(k_tau, (n, 1), vol.dtype)
    entered = jnp.clip(advect(flow, entry, dt=tau), lo, hi)
    entered = jnp.where(
        jnp.any(flux > 0, axis=-1)[:, None], entered, random_particles(k_box, n, vol)
    )
    left = jnp.any((p < lo) | (p > hi), axis=-1)
    return jnp.where(left[:, None], entered, p)
