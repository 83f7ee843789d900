"""Camera refinement through the differentiable ray model."""

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from lffsi_jax.calib import PARAMETERS, refine_camera, view_grid
from lffsi_jax.optics import crop, imperx_b6620, project


def _to64(tree):
    return jax.tree.map(
        lambda a: jnp.asarray(a, jnp.float64) if eqx.is_inexact_array(a) else a, tree
    )


@pytest.fixture(scope="module")
def case():
    cam = crop(imperx_b6620(), 48, 32)
    cam = eqx.tree_at(
        lambda c: (c.lattice.rotation, c.lattice.offset),
        cam,
        (jnp.asarray(0.002), jnp.asarray([0.01, -0.005])),
    )
    uv = view_grid(5)[::6]
    g = np.arange(-3.0, 4.0, 2.0)
    pts = np.array([(x, y, z) for z in (-20, -10, 0, 10, 20) for x in g for y in g])
    xyz, uvs = np.repeat(pts, len(uv), 0), np.tile(uv, (len(pts), 1))
    with jax.enable_x64(True):
        st = np.asarray(
            jax.vmap(project, (None, 0, 0))(_to64(cam), jnp.asarray(xyz), jnp.asarray(uvs))
        )
    return cam, xyz, uvs, st


@pytest.mark.parametrize("name", list(PARAMETERS))
def test_project_gradient_matches_finite_differences(case, name):
    cam, xyz, uvs, _ = case
    getter = PARAMETERS[name][0]
    with jax.enable_x64(True):
        c64 = _to64(cam)
        p0 = getter(c64)
        pt, uv = jnp.asarray(xyz[7] + [0.3, -0.2, 0.0]), jnp.asarray(uvs[7])

        def f(p):
            return project(eqx.tree_at(getter, c64, p), pt, uv)

        jac = jax.jacfwd(f)(p0).reshape(2, -1)
        h = 1e-6 * max(1.0, float(jnp.max(jnp.abs(p0))))
        for i in range(jac.shape[1]):
            e = jnp.zeros(p0.size).at[i].set(h).reshape(p0.shape)
            fd = (f(p0 + e) - f(p0 - e)) / (2 * h)  # central difference: O(h²) ≈ 1e-12 relative
            np.testing.assert_allclose(np.asarray(jac[:, i]), np.asarray(fd), rtol=1e-6, atol=1e-6)


def test_refinement_recovers_perturbed_camera(case):
    cam, xyz, uvs, st = case
    true = {p: np.asarray(PARAMETERS[p][0](cam)) for p in PARAMETERS}
    pert = eqx.tree_at(
        lambda c: (
            c.main_focal,
            c.magnification,
            c.sensor_gap,
            c.lattice.rotation,
            c.lattice.offset,
        ),
        cam,
        (
            cam.main_focal * 1.03,
            cam.magnification * 0.96,
            cam.sensor_gap * 1.05,
            jnp.asarray(0.0),
            jnp.asarray([0.0, 0.0]),
        ),
    )
    r = refine_camera(pert, xyz, uvs, st)
    assert (
        r.converged and r.rms_before > 0.3 and r.rms_after < 1e-8
    )  # exact data → float64 round-off
    for name, v in r.values.items():
        np.testing.assert_allclose(v, true[name], rtol=1e-7, atol=1e-9)
    # with 0.02-lenslet noise the parameters come back within 0.2 % (and rotation/offset to µrad/µm)
    rng = np.random.default_rng(0)
    r = refine_camera(pert, xyz, uvs, st + rng.normal(0, 0.02, st.shape))
    for name in ("main_focal", "magnification", "sensor_gap"):
        np.testing.assert_allclose(r.values[name], true[name], rtol=2e-3)
    assert abs(r.values["rotation"] - true["rotation"]) < 2e-4
    np.testing.assert_allclose(r.values["offset"], true["offset"], atol=2e-3)


def test_unknown_parameter():
    with pytest.raises(ValueError, match="subset"):
        refine_camera(
            crop(imperx_b6620(), 8, 8),
            np.zeros((1, 3)),
            np.zeros((1, 2)),
            np.zeros((1, 2)),
            params=("focal",),
        )
