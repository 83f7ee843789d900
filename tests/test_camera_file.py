"""camera.toml: round trip into the camera model and clear errors for bad files."""

import jax.numpy as jnp
import numpy as np
import pytest

from lffsi_jax import optics as o
from lffsi_jax.io.camera_file import camera_to_dict, load_camera, save_camera

GOOD = """
[sensor]
pixel_pitch_mm = 0.0055
width_px = 560
height_px = 420
bit_depth = 12

[microlens_array]
lattice = "hexagonal"
pitch_mm = 0.077
focal_length_mm = 0.308

[main_lens]
focal_length_mm = 85.0
magnification = -0.5
vendor = "extra keys are allowed"
"""


def test_minimal_file_loads_with_matched_f_number(tmp_path):
    path = tmp_path / "camera.toml"
    path.write_text(GOOD)
    cam = load_camera(path)
    assert cam.lattice.kind == "hexagonal" and (cam.width_px, cam.height_px, cam.bit_depth) == (
        560,
        420,
        12,
    )
    # f-number matched: image-side s_i/D equals the microlens f/p
    np.testing.assert_allclose(cam.image_distance / cam.aperture, 0.308 / 0.077, rtol=1e-6)
    # the lenslet count fills the sensor
    assert cam.lattice.n_s == int(560 * 0.0055 / (0.077 * float(cam.microimage_scale)) - 0.5)


@pytest.mark.parametrize(
    "preset",
    [lambda: o.crop(o.imperx_b6620(), 30, 20), lambda: o.crop(o.phantom_veo4k(-0.62), 30, 20)],
)
def test_round_trip(tmp_path, preset):
    cam = preset()
    save_camera(cam, tmp_path / "camera.toml")
    back = load_camera(tmp_path / "camera.toml")
    assert camera_to_dict(back)["microlens_array"] == camera_to_dict(cam)["microlens_array"]
    for name in (
        "main_focal",
        "magnification",
        "aperture",
        "mla_focal",
        "pixel_pitch",
        "relay",
        "sensor_gap",
    ):
        np.testing.assert_allclose(getattr(back, name), getattr(cam, name), rtol=1e-6)
    np.testing.assert_allclose(back.microimage_centers(), cam.microimage_centers(), atol=1e-4)
    np.testing.assert_allclose(
        o.project(back, jnp.array([0.3, 0.1, 7.0]), jnp.array([3.0, 1.0])),
        o.project(cam, jnp.array([0.3, 0.1, 7.0]), jnp.array([3.0, 1.0])),
        atol=1e-5,
    )


@pytest.mark.parametrize(
    ("edit", "message"),
    [
        (
            lambda s: s.replace("pitch_mm = 0.077", "pitch_mm = -0.077"),
            r"microlens_array\.pitch_mm: Input should be greater than 0",
        ),
        (
            lambda s: s.replace("focal_length_mm = 85.0\n", ""),
            r"main_lens\.focal_length_mm: missing required key",
        ),
        (
            lambda s: s.replace('"hexagonal"', '"hex"'),
            r"microlens_array\.lattice: Input should be 'rectangular' or 'hexagonal'",
        ),
        (
            lambda s: s.replace("magnification = -0.5", "magnification = 0.5"),
            r"main_lens\.magnification",
        ),
        (lambda s: s.replace("[sensor]", "[sensr]"), r"sensor: missing required key"),
        (lambda s: s + "\n[broken", r"not valid TOML"),
    ],
)
def test_bad_file_names_key_and_file(tmp_path, edit, message):
    path = tmp_path / "cam_bad.toml"
    path.write_text(edit(GOOD))
    with pytest.raises(ValueError, match=message) as err:
        load_camera(path)
    assert "cam_bad.toml" in str(err.value)


def test_missing_file(tmp_path):
    with pytest.raises(FileNotFoundError, match=r"nope\.toml"):
        load_camera(tmp_path / "nope.toml")
