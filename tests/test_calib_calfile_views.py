"""The calibration file's view keys: the target views' kernel, the lit microimage radius and
the measured positions of the other kernel's views (``views/uv/KERNEL``)."""

from __future__ import annotations

import numpy as np
import pytest

from lffsi_jax.calib import fit_dlfc, load_calibration, save_calibration
from lffsi_jax.lightfield import LensletGrid


def _save(path, **kw):
    rng = np.random.default_rng(0)
    xyz = rng.uniform(-1, 1, (200, 3))
    uv = rng.integers(-3, 4, (200, 2)).astype(float)
    st = np.stack(
        [xyz[:, 0] + 0.1 * uv[:, 0] * xyz[:, 2], xyz[:, 1] + 0.1 * uv[:, 1] * xyz[:, 2]], -1
    )
    model, report = fit_dlfc(xyz, uv, st, order=2)
    grid = LensletGrid("hexagonal", (40, 60), (5.0, 5.0), [[11.5, 0.0], [0.0, 9.96]], n_s=4, n_t=3)
    return save_calibration(
        path, grid=grid, dlfc=model, report=report, camera_toml="", inputs={}, **kw
    )


def test_view_keys_round_trip_and_old_files_read_as_bilinear(tmp_path):
    cal = load_calibration(
        _save(tmp_path / "a.npz", view_kernel="gaussian", aperture_radius_px=5.7)
    )
    assert cal.view_kernel == "gaussian" and abs(cal.aperture_radius_px - 5.7) < 1e-12
    old = dict(np.load(_save(tmp_path / "b.npz")))
    del old["views/kernel"]
    np.savez(tmp_path / "old.npz", **old)  # a file from before the keys existed
    cal = load_calibration(tmp_path / "old.npz")
    assert cal.view_kernel == "bilinear" and cal.aperture_radius_px is None
    assert not cal.view_positions  # old files: none measured (the surface models them)


def test_files_of_the_earlier_gaussian_window_drop_its_measured_positions(tmp_path):
    """Files without ``views/window`` were written with the one-sided Gaussian window: their
    measured Gaussian positions (0.98 of nominal at the edge on the Table-1 crop) describe a
    kernel the decoder no longer has, so they are dropped and the footprint model of today's
    window places the views; a file calibrated on Gaussian views themselves says so."""
    from lffsi_jax.calib import view_grid
    from lffsi_jax.structure import bundle_uv

    views = np.asarray(load_calibration(_save(tmp_path / "v.npz")).report["views"])
    new = _save(tmp_path / "new.npz", view_positions={"gaussian": views * 0.97})
    assert str(np.load(new)["views/window"]) == "symmetric"
    assert "gaussian" in load_calibration(new).view_positions
    old = dict(np.load(new))
    del old["views/window"]
    np.savez(tmp_path / "old.npz", **old)
    cal = load_calibration(tmp_path / "old.npz")
    assert "gaussian" not in cal.view_positions
    uv = view_grid(3)
    np.testing.assert_allclose(
        bundle_uv(cal, uv, "gaussian", "measured"), bundle_uv(cal, uv, "gaussian", "model")
    )
    old = dict(np.load(_save(tmp_path / "g.npz", view_kernel="gaussian")))
    del old["views/window"]
    np.savez(tmp_path / "old_gaussian.npz", **old)
    with pytest.warns(UserWarning, match="one-sided Gaussian window.*Rerun `lffsi calibrate`"):
        load_calibration(tmp_path / "old_gaussian.npz")


def test_measured_view_positions_round_trip_and_place_the_surface_views(tmp_path):
    from lffsi_jax.calib import view_grid
    from lffsi_jax.structure import bundle_uv

    views = np.asarray(load_calibration(_save(tmp_path / "v.npz")).report["views"])
    pos = views * 0.97
    pos[np.all(views == 0, axis=1)] = 0.0
    cal = load_calibration(_save(tmp_path / "a.npz", view_positions={"gaussian": pos}))
    np.testing.assert_array_equal(cal.view_positions["gaussian"], pos)
    uv = view_grid(3)  # all among the file's views
    got = bundle_uv(cal, uv, "gaussian", "measured")
    want = pos[[int(np.argmin(np.abs(views - q).sum(1))) for q in uv]]
    np.testing.assert_allclose(got, want, rtol=1e-6)
    assert np.abs(got - uv).max() > 0.05  # not the nominal positions
    np.testing.assert_array_equal(bundle_uv(cal, uv, "bilinear"), uv)  # the file's own kernel
    # this grid is hexagonal: by default the footprint model places the views (_frames)
    model = bundle_uv(cal, uv, "gaussian")
    assert np.abs(model - got).max() > 1e-3 and np.abs(model - uv).max() > 1e-3
    with pytest.raises(ValueError, match="view positions"):
        bundle_uv(cal, uv, "gaussian", "guess")


@pytest.mark.parametrize(
    "key, value, match",
    [
        ("views/kernel", "box", "views/kernel"),
        ("views/aperture_radius_px", -1.0, "aperture_radius_px"),
        ("views/uv/gaussian", np.zeros((3, 2)), "views/uv/gaussian"),
        ("views/uv/box", None, "views/uv/box"),
    ],
)
def test_bad_view_keys_name_the_file_and_key(tmp_path, key, value, match):
    z = dict(np.load(_save(tmp_path / "a.npz", aperture_radius_px=5.0)))
    z[key] = z["report/views"] if value is None else np.array(value)
    np.savez(tmp_path / "bad.npz", **z)
    with pytest.raises(ValueError, match=f"bad.npz.*{match}"):
        load_calibration(tmp_path / "bad.npz")
