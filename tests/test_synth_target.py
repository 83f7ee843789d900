"""Calibration-target variants of ``lffsi synth`` ([target]): the dot grid's rotation, finite card
and missing dots against the analytic dot positions, the default grid unchanged to the bit, and
what target.toml says (misstated diameter and depths, dark dots)."""

import tomllib

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from lffsi_jax import synth
from lffsi_jax.calib import load_target
from lffsi_jax.synth._dataset import target_texture, write_target


def _nodes(n=20):
    i, j = np.meshgrid(np.arange(-n, n + 1), np.arange(-n, n + 1), indexing="ij")
    return i.ravel(), j.ravel()


def test_default_grid_is_unchanged_to_the_bit():
    """The classic formula (before the variants existed) on random points, both jitted as the
    renderer does: exactly equal (so the default data set stays byte-identical)."""
    xi, eta = jnp.asarray(np.random.default_rng(0).uniform(-30, 30, (2, 4000)), jnp.float32)
    tex = synth.DotGridTexture(1.0, 0.45)

    def classic(xi, eta):
        dx = xi - jnp.round(xi / tex.pitch) * tex.pitch
        dy = eta - jnp.round(eta / tex.pitch) * tex.pitch
        r = jnp.sqrt(dx**2 + dy**2 + 1e-12)
        return tex.background + (tex.foreground - tex.background) * jax.nn.sigmoid(
            (0.5 * tex.diameter - r) / tex.edge
        )

    new = jax.jit(lambda a, b: tex.value_xy(a, b))(xi, eta)
    assert np.array_equal(np.asarray(new), np.asarray(jax.jit(classic)(xi, eta)))
    assert np.ptp(np.asarray(new)) > 0.9  # dots and background both sampled


@given(deg=st.floats(-40, 40), pitch=st.sampled_from([0.75, 1.0]))
def test_rotated_grid_has_its_dots_at_the_rotated_nodes(deg, pitch):
    tex = synth.DotGridTexture(pitch, 0.4 * pitch, rotation=np.deg2rad(deg))
    i, j = _nodes(6)
    c, s = np.cos(np.deg2rad(deg)), np.sin(np.deg2rad(deg))
    x, y = pitch * (c * i - s * j), pitch * (s * i + c * j)  # node (i, j) turned by +deg
    on = np.asarray(tex.value_xy(jnp.asarray(x, jnp.float32), jnp.asarray(y, jnp.float32)))
    assert np.all(on > 0.99)
    half = (
        pitch * (c * (i + 0.5) - s * (j + 0.5)),
        pitch * (s * (i + 0.5) + c * (j + 0.5)),
    )  # cell corners
    off = np.asarray(
        tex.value_xy(jnp.asarray(half[0], jnp.float32), jnp.asarray(half[1], jnp.float32))
    )
    assert np.all(off < 0.06)


def test_missing_dots_and_finite_card():
    i, j = _nodes(20)
    tex = synth.DotGridTexture(1.0, 0.45, missing=0.2, seed=3)
    v = np.asarray(tex.value_xy(jnp.asarray(i, jnp.float32), jnp.asarray(j, jnp.float32)))
    present = v > 0.5
    assert present[(i == 0) & (j == 0)].all()  # the origin dot is never left out
    n = i.size - 1
    frac = 1 - present[(i != 0) | (j != 0)].mean()
    assert abs(frac - 0.2) < 5 * np.sqrt(0.2 * 0.8 / n)  # binomial 5σ
    assert np.all((v < 0.06) | (v > 0.99))
    card = synth.DotGridTexture(1.0, 0.45, half_size=3.0)
    v = np.asarray(card.value_xy(jnp.asarray(i, jnp.float32), jnp.asarray(j, jnp.float32)))
    assert np.array_equal(v > 0.5, np.maximum(np.abs(i), np.abs(j)) <= 3)


def test_target_file_states_what_the_config_says(tmp_path):
    cfg = synth.SynthConfig.model_validate(
        {
            "camera": {"crop": [8, 6]},
            "target": {
                "depths_mm": [-5.0, 5.0],
                "samples_per_pixel": 1,
                "dots": "dark",
                "background": 0.0,
                "diameter_error": 0.2,
                "z_errors_mm": [0.0, 0.1],
            },
        }
    )
    cam = synth.build_camera(cfg)
    write_target(cfg, cam, tmp_path, jax.random.key(0), np.random.default_rng(0), False)
    doc = tomllib.loads((tmp_path / "target.toml").read_text())
    assert doc["target"]["dots"] == "dark" and doc["target"]["dot_diameter_mm"] == pytest.approx(
        0.54
    )
    assert [p["z_mm"] for p in doc["positions"]] == [-5.0, pytest.approx(5.1)]
    tg = load_target(tmp_path / "target.toml")
    assert tg.dark_dots and tg.z_mm[1] == pytest.approx(5.1)
    tex = target_texture(cfg)  # dark dots: card 1, dots at the card level given (0)
    assert float(tex.value_xy(jnp.float32(0.0), jnp.float32(0.0))) < 0.01
    assert float(tex.value_xy(jnp.float32(0.5), jnp.float32(0.5))) > 0.99
    plain = synth.SynthConfig.model_validate(
        {"camera": {"crop": [8, 6]}, "target": {"depths_mm": [0.0], "samples_per_pixel": 1}}
    )
    write_target(plain, cam, tmp_path / "plain", jax.random.key(0), np.random.default_rng(0), False)
    doc = tomllib.loads((tmp_path / "plain/target.toml").read_text())
    assert set(doc["target"]) == {"kind", "pitch_mm", "dot_diameter_mm"}  # no new key by default


def test_z_errors_need_one_per_depth():
    with pytest.raises(ValueError, match="z_errors_mm needs one value per depth"):
        synth.SynthConfig.model_validate(
            {"target": {"depths_mm": [0.0, 1.0], "z_errors_mm": [0.1]}}
        )
    default = synth.SynthConfig().target
    assert default.dots == "bright" and default.half_size_mm is None and default.z_errors_mm == []
