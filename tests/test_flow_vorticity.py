"""Velocity gradients and vorticity vs analytic derivatives; vector-field conversion of PIV."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from lffsi_jax.flow import VolumeGrid, field_from_piv, to_physical, velocity_gradient, vorticity
from lffsi_jax.synth import VortexRing


def _grid(h, n=(20, 22, 24)):
    z, y, x = (h * jnp.arange(k, dtype=jnp.float32) for k in n)
    return jnp.meshgrid(z, y, x, indexing="ij")


def test_curl_of_linear_field_is_exact():
    # u = A·x: central and one-sided differences are exact for linear fields
    a = jnp.array([[0.1, -0.7, 0.2], [0.5, 0.0, -0.3], [0.4, 0.9, -0.1]])
    z, y, x = _grid(0.3)
    p = jnp.stack([x, y, z], axis=-1)
    u = jnp.einsum("ab,...b->...a", a, p)
    g = velocity_gradient(u, 0.3)
    np.testing.assert_allclose(g, jnp.broadcast_to(a, g.shape), atol=1e-5)
    w = vorticity(u, 0.3)
    want = jnp.array([a[2, 1] - a[1, 2], a[0, 2] - a[2, 0], a[1, 0] - a[0, 1]])
    np.testing.assert_allclose(w, jnp.broadcast_to(want, w.shape), atol=1e-5)


def test_vortex_ring_vorticity_vs_autodiff_curl():
    # centre off the grid lines:
    # the analytic formula's autodiff is singular exactly on the ring axis
    ring = VortexRing((1.3123, 1.4071, 1.5), (0.0, 0.6, 0.8), 1.0, 0.4, 1.0)
    h = 0.06
    z, y, x = _grid(h, (52, 48, 44))
    p = jnp.stack([x, y, z], axis=-1)
    u = jax.jit(lambda q: ring.velocity(q))(p)
    jac = jax.jit(jax.vmap(jax.jacfwd(lambda q: ring.velocity(q[None])[0])))(p.reshape(-1, 3))
    jac = jac.reshape(*p.shape[:3], 3, 3)
    want = jnp.stack(
        [
            jac[..., 2, 1] - jac[..., 1, 2],
            jac[..., 0, 2] - jac[..., 2, 0],
            jac[..., 1, 0] - jac[..., 0, 1],
        ],
        axis=-1,
    )
    got = vorticity(u, h)
    # the model's meridional swirl has v_ρ ≠ 0 on the ring axis (direction singular there): compare
    # away from the axis (ρ > 0.3 mm) and off the faces
    d = p - jnp.asarray(ring.center)[None, None, None, :]
    rho = jnp.linalg.norm(
        d
        - jnp.sum(d * ring.axis[None, None, None, :], -1, keepdims=True)
        * ring.axis[None, None, None, :],
        axis=-1,
    )
    inner = (rho > 0.3).at[0].set(False).at[-1].set(False).at[:, 0].set(False).at[:, -1].set(False)
    inner = inner.at[:, :, 0].set(False).at[:, :, -1].set(False)
    # central differences: error h²/6·|∂³u| ≲ h²/6 · Γ/σ⁴·O(10) ≈ 0.05²/6·40·10 ≈ 0.07 of a peak
    # vorticity Γ/(πσ²) ≈ 2; measure relative to the peak and demand < 2 %
    err = jnp.max(jnp.abs(got[inner] - want[inner])) / jnp.max(jnp.abs(want[inner]))
    assert float(err) < 0.02, float(err)


def test_to_physical_and_errors():
    np.testing.assert_allclose(to_physical(jnp.array([0.2]), 100.0), [20.0])
    assert to_physical(1.5, None) == 1.5
    with pytest.raises(ValueError, match="positive"):
        to_physical(1.0, 0.0)
    with pytest.raises(ValueError, match=r"\(nz, ny, nx, 3\)"):
        vorticity(jnp.zeros((4, 4, 3)), 1.0)


def test_field_from_piv_units_and_axes():
    # PIV works in voxels with array axes (z, y, x); the field is in mm with components (u, v, w)
    from lffsi_jax.correlate import PIVResult

    grid = VolumeGrid((1.0, 2.0, 3.0), 0.1, (32, 32, 32))
    c = jnp.arange(3, dtype=jnp.float32) * 8 + 7.5
    pos = jnp.stack(jnp.meshgrid(c, c + 1, c + 2, indexing="ij"), -1)
    disp = jnp.broadcast_to(jnp.array([1.0, 2.0, 3.0]), pos.shape)  # (dz, dy, dx) voxels
    ones = jnp.ones(pos.shape[:3])
    f = field_from_piv(PIVResult(pos, disp, ones, ones, ones > 0, ones < 0), grid)
    np.testing.assert_allclose(
        f.velocity, jnp.broadcast_to(jnp.array([0.3, 0.2, 0.1]), pos.shape), atol=1e-6
    )
    np.testing.assert_allclose(f.x, 1.0 + 0.1 * (c + 2), atol=1e-5)
    np.testing.assert_allclose(f.y, 2.0 + 0.1 * (c + 1), atol=1e-5)
    np.testing.assert_allclose(f.z, 3.0 + 0.1 * c, atol=1e-5)
    np.testing.assert_allclose(f.spacing, [0.8, 0.8, 0.8], atol=1e-5)
