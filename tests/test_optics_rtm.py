"""Ray-transfer matrices: composition, inverses, determinants and the imaging condition."""

import jax.numpy as jnp
import numpy as np
from hypothesis import given
from hypothesis import strategies as st

from lffsi_jax.optics import rtm

lengths = st.floats(-500, 500, allow_nan=False)
focals = st.one_of(st.floats(5, 500), st.floats(-500, -5))
indices = st.floats(1.0, 2.0)


@given(lengths, lengths)
def test_free_space_composes_additively(a, b):
    np.testing.assert_allclose(
        rtm.compose(rtm.free_space(a), rtm.free_space(b)),
        rtm.free_space(a + b),
        rtol=1e-5,
        atol=1e-3,
    )


@given(focals, focals)
def test_thin_lenses_in_contact_add_powers(f1, f2):
    if abs(1 / f1 + 1 / f2) < 1e-3:
        return
    combo = rtm.compose(rtm.thin_lens(f1), rtm.thin_lens(f2))
    np.testing.assert_allclose(combo, rtm.thin_lens(1 / (1 / f1 + 1 / f2)), rtol=1e-4, atol=1e-6)


@given(lengths, focals, indices, indices)
def test_inverses_and_determinants(d, f, n1, n2):
    # free space and thin lenses preserve étendue (det 1); refraction scales slopes by n1/n2
    for m, det in (
        (rtm.free_space(d), 1.0),
        (rtm.thin_lens(f), 1.0),
        (rtm.flat_interface(n1, n2), n1 / n2),
    ):
        np.testing.assert_allclose(jnp.linalg.det(m), det, rtol=1e-5)
    np.testing.assert_allclose(
        rtm.compose(rtm.free_space(d), rtm.free_space(-d)), jnp.eye(2), atol=1e-4
    )
    np.testing.assert_allclose(
        rtm.compose(rtm.flat_interface(n1, n2), rtm.flat_interface(n2, n1)), jnp.eye(2), atol=1e-6
    )


@given(st.floats(20, 200), st.floats(-2.0, -0.1))
def test_imaging_condition(f, mag):
    # object at s_o, image at s_i: the B element vanishes and A is the magnification
    s_i, s_o = f * (1 - mag), f * (1 - 1 / mag)
    m = rtm.compose(rtm.free_space(s_o), rtm.thin_lens(f), rtm.free_space(s_i))
    assert abs(float(m[0, 1])) < 1e-3 * s_o
    np.testing.assert_allclose(m[0, 0], mag, rtol=1e-4)


def test_slab_equals_reduced_free_space():
    # paraxially a slab of thickness t and index n acts like free space t/n between air gaps
    t, n = 12.0, 1.5
    slab = rtm.compose(rtm.flat_interface(1.0, n), rtm.free_space(t), rtm.flat_interface(n, 1.0))
    np.testing.assert_allclose(slab, rtm.free_space(t / n), rtol=1e-6)
