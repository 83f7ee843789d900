"""``calib.calibrate`` on cameras and targets it was not tuned to: a black level of 0,
dark-subtracted
images (negatives), hot/dead/clipped pixels, dark dots, a card smaller than the field of view;
the errors and the report of a hopeless case; corrupted inputs through ``lffsi calibrate``.

The reference is the camera model itself: the rendering camera is the nominal one, so the fitted
DLFC must reproduce ``optics.project`` of the world points (independent of the dot detection);
the measured-dot RMS is checked too. Scene: 30×24 (hexagonal 30×28) lenslets, 0.75 mm dot pitch,
5 depths in
±10 mm, 16 rays per pixel (Monte-Carlo noise ≈ 0.03 lenslets RMS per dot).
"""

from __future__ import annotations

import contextlib
import io
import json
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import tifffile
import tomli_w
from _helpers import capture_calibrate_files
from hypothesis import given, settings
from hypothesis import strategies as st

from lffsi_jax import optics as o
from lffsi_jax import synth
from lffsi_jax.calib import CalibrationError, Target, calibrate, dlfc_map
from lffsi_jax.cli import main as cli
from lffsi_jax.io.camera_file import save_camera
from lffsi_jax.lightfield import footprint_uv

CROPS, PITCH, DIAM = {"rectangular": (30, 24), "hexagonal": (30, 28)}, 0.75, 0.4
DEPTHS = (-10.0, -5.0, 0.0, 5.0, 10.0)
PX_PER_LENSLET = 10.5
SPP = 16


def _render(cam, texture, key, **plate):
    return [
        np.asarray(
            2500.0
            * o.render_surface(
                cam,
                synth.Plate(z, texture, **plate),
                jax.random.fold_in(key, i),
                samples_per_pixel=SPP,
            )
        )
        for i, z in enumerate(DEPTHS)
    ]


@pytest.fixture(scope="module")
def scenes():
    """Noise-free renders (counts): per lattice the camera, white image and bright dots on a
    black card (background exactly 0); for the rectangular one also dark dots on a white card
    and a finite card (7 × 7 dots, black beyond)."""
    key = jax.random.key(7)
    out = {}
    for kind in ("rectangular", "hexagonal"):
        full = o.imperx_b6620(
            kind
        )  # 10.5 px per lenslet (Table 1: 14.03): half the pixels, 49 views
        full = full.replace(
            pixel_pitch=full.lattice.pitch * full.microimage_scale * full.relay / PX_PER_LENSLET
        )
        cam = o.crop(full, *CROPS[kind])
        white = np.asarray(
            3000.0
            * o.render_surface(
                cam, synth.Plate(0.0, synth.UniformTexture()), key, samples_per_pixel=SPP
            )
        )
        out[kind] = {
            "camera": cam,
            "white": white,
            "bright": _render(cam, synth.DotGridTexture(PITCH, DIAM, background=0.0), key),
        }
    rect = out["rectangular"]
    rect["dark"] = _render(
        rect["camera"], synth.DotGridTexture(PITCH, DIAM, background=1.0, foreground=0.05), key
    )
    rect["finite"] = _render(
        rect["camera"],
        synth.DotGridTexture(PITCH, DIAM, background=0.0, half_size=1.5),
        key,
        half_size=1.5 + PITCH / 2,
    )
    return out


def _readout(images, mode: str, seed: int = 0, **sensor):
    """Sensor readout of noise-free images: black level 0 (``zero``), or raw − a dark frame as
    float32 / int16 (``float32``, ``int16``); returns (images, dark frame or None)."""
    rng = np.random.default_rng(seed)
    kw = {"read_noise": 2.0, "electrons_per_count": 1.0, **sensor}
    if mode == "zero":
        return [synth.sensor_readout(im, rng, offset=0.0, **kw) for im in images], None
    master = synth.sensor_readout(np.zeros_like(images[0]), rng, offset=64.0, **kw)
    raw = [synth.sensor_readout(im, rng, offset=64.0, **kw) for im in images]
    return [synth.dark_subtracted(r, master, mode) for r in raw], np.zeros(master.shape, np.float32)


def _target(dark_dots=False, n=None):
    n = len(DEPTHS) if n is None else n
    return Target(
        PITCH,
        DIAM,
        dark_dots,
        tuple(Path(f"calib/z{z:+.3f}.tif") for z in DEPTHS[:n]),
        DEPTHS[:n],
        Path("target.toml"),
    )


def _check(res, cam, min_points: int):
    """The fit reproduces the camera model (≤ 0.03 lenslets RMS over the observed points: the
    MC noise of 16 rays/px averaged by the polynomial) and the dots (< 0.05 lenslets)."""
    c = res.correspondences
    pred = np.asarray(dlfc_map(res.dlfc, c.xyz, c.uv))
    true = np.asarray(
        jax.vmap(o.project, (None, 0, 0))(
            cam, jnp.asarray(c.xyz, jnp.float32), jnp.asarray(c.uv, jnp.float32)
        )
    )
    # the fitted grid may number the lenslets from a partial edge lenslet: a whole-lenslet shift
    shift = np.rint(np.mean(pred - true, axis=0))
    model_rms = float(np.sqrt(np.mean(np.sum((pred - true - shift) ** 2, -1))))
    print(res.summary(), f"\nDLFC − project RMS {model_rms:.4f} lenslets")
    assert res.report.rms < 0.05 and model_rms < 0.03
    assert res.report.depths.tolist() == list(DEPTHS) and np.all(
        res.report.points_per_depth >= min_points
    )
    _check_view_positions(res)


def _check_view_positions(res):
    """Where the Gaussian views look from, measured on the dots (``_view_positions``), against
    the independent footprint model of the white's disk (``lightfield.footprint_uv``): the
    outer views' radial shrink agrees to 1.5 % of their radius, and both stay within 1.5 % of
    nominal: the kernel's window is symmetric about each sample, so the views look from where
    they are sampled (measured −0.4 … +0.4 %, model −0.5 … +1.2 %; the one-sided window before it
    shrank them 2–6 %: RESULTS.md, "Symmetric view footprints"). That the measurement finds a
    shrink where there is one: ``tests/test_calib_view_positions.py``."""
    views = np.asarray(res.report.views)
    pos = dict(res.view_positions)["gaussian"]
    assert np.isfinite(pos).all(axis=1).mean() > 0.9
    r = np.hypot(*views.T)
    outer = (r > 0.85 * r.max()) & np.isfinite(pos).all(axis=1)
    model = np.asarray(footprint_uv(views, "gaussian", res.aperture_radius_px, res.grid))
    shrink = {
        k: 1 - np.hypot(*p[outer].T) / r[outer] for k, p in (("measured", pos), ("model", model))
    }
    print({k: np.round(v, 4).tolist() for k, v in shrink.items()})
    assert np.abs(shrink["measured"] - shrink["model"]).max() < 0.015
    assert np.abs(shrink["model"]).max() < 0.015 and np.abs(shrink["measured"]).max() < 0.015


@pytest.mark.parametrize(
    ("kind", "mode", "with_dark"),
    [
        ("rectangular", "zero", False),
        ("rectangular", "int16", True),
        ("hexagonal", "zero", True),
    ],
)
def test_zero_background_calibrates(scenes, kind, mode, with_dark):
    """Black card, black level 0 (gaps and background both read 0) or dark-subtracted (the
    background scatters around 0); the rectangular zero case also has hot, dead and clipped
    pixels."""
    s = scenes[kind]
    extra = {"saturation": 2200} if mode == "zero" and kind == "rectangular" else {}
    images, dark = _readout(s["bright"], mode, **extra)
    if extra:
        pat = synth.sensor_pattern(images[0].shape, 3, hot_fraction=5e-4, dead_fraction=5e-4)
        images = [
            np.where(pat.hot, 2200, np.where(pat.dead, 0, im)).astype(np.uint16) for im in images
        ]
        assert (
            sum(int((im == 2200).sum()) for im in images) > 5 * pat.hot.sum()
        )  # dots are clipped too
    white, _ = _readout([s["white"]], mode, seed=1)
    res = calibrate(white[0], images, _target(), s["camera"], dark=dark if with_dark else None)
    _check(res, s["camera"], min_points=20 * 25)  # ≥ 20 dots in ≥ 25 of 49 views at every depth


def test_dark_dots(scenes):
    s = scenes["rectangular"]
    images, _ = _readout(s["dark"], "zero")
    white, _ = _readout([s["white"]], "zero", seed=1)
    res = calibrate(white[0], images, _target(dark_dots=True), s["camera"])
    _check(res, s["camera"], min_points=20 * 25)
    with pytest.raises(CalibrationError, match="dots = "):  # told bright: the card is one big blob
        calibrate(white[0], images[:1], _target(dark_dots=False, n=1), s["camera"])


def test_finite_card(scenes):
    """7 × 7 dots: only part of each view shows dots."""
    s = scenes["rectangular"]
    images, _ = _readout(s["finite"], "zero")
    white, _ = _readout([s["white"]], "zero", seed=1)
    res = calibrate(white[0], images, _target(), s["camera"])
    _check(res, s["camera"], min_points=10 * 25)
    assert np.all(res.report.points_per_depth <= 49 * 49)  # no dot beyond the card


def _files(tmp_path, scenes, images):
    s = scenes["rectangular"]
    save_camera(s["camera"], tmp_path / "camera.toml")
    tifffile.imwrite(tmp_path / "white.tif", _readout([s["white"]], "zero", seed=1)[0][0])
    (tmp_path / "calib").mkdir(exist_ok=True)
    pos = []
    for z, im in zip(DEPTHS, images, strict=True):
        tifffile.imwrite(tmp_path / f"calib/z{z:+.3f}.tif", im)
        pos.append({"file": f"calib/z{z:+.3f}.tif", "z_mm": z})
    doc = {
        "target": {"kind": "dot_grid", "pitch_mm": PITCH, "dot_diameter_mm": DIAM},
        "positions": pos,
    }
    (tmp_path / "target.toml").write_text(tomli_w.dumps(doc))
    return [
        "calibrate",
        "--white",
        str(tmp_path / "white.tif"),
        "--target",
        str(tmp_path / "target.toml"),
        "--camera",
        str(tmp_path / "camera.toml"),
        "--out",
        str(tmp_path / "cal.npz"),
    ]


def _cli(argv) -> tuple[int, str]:
    err = io.StringIO()
    with contextlib.redirect_stderr(err), contextlib.redirect_stdout(io.StringIO()):
        rc = cli.main(argv)
    return rc, err.getvalue()


def test_hopeless_case_names_file_view_depth_and_writes_the_report(scenes, tmp_path):
    rng = np.random.default_rng(0)
    uniform = [
        synth.sensor_readout(np.full_like(scenes["rectangular"]["white"], 500.0), rng)
        for _ in DEPTHS
    ]
    rc, err = _cli(_files(tmp_path, scenes, uniform))
    msg = err.strip()
    assert (
        rc == 1
        and len(msg.splitlines()) == 1
        and "Traceback" not in msg
        and "unexpected" not in msg
    )
    assert "calib/z-10.000.tif" in msg and "view (0, 0)" in msg and "z = -10.000 mm" in msg, msg
    assert "no dots" in msg and 'dots = "dark"' in msg and "cal.report" in msg, msg
    doc = json.loads((tmp_path / "cal.report/report.json").read_text())
    assert (
        doc["status"] == "failed"
        and doc["message"]
        and doc["grid"]["n_s"] == CROPS["rectangular"][0]
    )
    assert all(
        d["status"] == "dropped" and d["reason"].startswith("no usable view") for d in doc["depths"]
    )
    assert {v["reason"][:8] for d in doc["depths"] for v in d["views"]} == {"no dots:"}
    assert (tmp_path / "cal.report/grid_fit.png").stat().st_size > 1000
    assert not (tmp_path / "cal.npz").exists()


def test_cli_writes_the_report(scenes, tmp_path):
    images, _ = _readout(scenes["rectangular"]["bright"], "zero")
    rc, err = _cli(_files(tmp_path, scenes, images))
    assert rc == 0, err
    doc = json.loads((tmp_path / "cal.report/report.json").read_text())
    assert doc["status"] == "ok" and 0 < doc["dlfc"]["rms"] < 0.05
    assert [d["z_mm"] for d in doc["depths"]] == list(DEPTHS)
    used = [v for d in doc["depths"] for v in d["views"] if not v["reason"]]
    assert len(used) >= 5 * 25 and all(v["used"] >= 5 and v["rms"] < 0.1 for v in used)
    for name in ("grid_fit.png", "dots_per_view.png", "residuals.png"):
        assert (tmp_path / "cal.report" / name).stat().st_size > 1000


@pytest.mark.parametrize(
    "flag, want", [(None, "auto"), ("lattice", "lattice"), ("per-lens", "per lens")]
)
def test_cli_centres_flag(flag, want, monkeypatch, tmp_path):
    """``lffsi calibrate --centres`` reaches ``calibrate(centres=...)`` (default auto); a bad
    value is a named argparse error (exit 2) listing the choices, not a traceback."""
    seen = capture_calibrate_files(monkeypatch)
    argv = ["calibrate", "--white", "w.tif", "--target", "t.toml", "--camera", "c.toml"]
    argv += ["--out", str(tmp_path / "cal.npz")] + ([] if flag is None else ["--centres", flag])
    with contextlib.redirect_stdout(io.StringIO()):
        assert cli.main(argv) == 0
    assert seen["centres"] == want
    err = io.StringIO()
    with contextlib.redirect_stderr(err), pytest.raises(SystemExit) as exc:
        cli.main([*argv, "--centres", "own"])
    msg = err.getvalue()
    assert exc.value.code == 2 and "--centres" in msg and "invalid choice" in msg, msg
    assert "per-lens" in msg and "Traceback" not in msg


IMAGE_DAMAGE = ("truncate", "garbage", "nan", "wrong_shape", "empty", "uniform", "zeros", "noise")
FILE_DAMAGE = (
    "no_key",
    "bad_kind",
    "pitch_0",
    "missing_image",
    "not_toml",
    "dots_typo",
    "one_depth",
)


def _damage_image(path, how, rng, shape):
    if how == "truncate":
        path.write_bytes(path.read_bytes()[: int(rng.integers(8, 200))])
    elif how == "garbage":
        path.write_bytes(rng.integers(0, 256, 2048, dtype=np.uint8).tobytes())
    elif how == "nan":
        tifffile.imwrite(path, np.full(shape, np.nan, np.float32))
    elif how == "wrong_shape":
        tifffile.imwrite(path, np.zeros((shape[0] // 2, shape[1]), np.uint16))
    elif how == "empty":
        path.write_bytes(b"")
    elif how == "noise":
        tifffile.imwrite(path, rng.integers(0, 4000, shape).astype(np.uint16))
    else:
        tifffile.imwrite(path, np.full(shape, 300 if how == "uniform" else 0, np.uint16))


def _damage_file(path, how):
    doc = {
        "target": {"kind": "dot_grid", "pitch_mm": PITCH, "dot_diameter_mm": DIAM},
        "positions": [{"file": f"calib/z{z:+.3f}.tif", "z_mm": z} for z in DEPTHS],
    }
    if how == "no_key":
        del doc["target"]["pitch_mm"]
    elif how == "bad_kind":
        doc["target"]["kind"] = "checkerboard"
    elif how == "pitch_0":
        doc["target"]["pitch_mm"] = 0.0
    elif how == "missing_image":
        doc["positions"][2]["file"] = "calib/nope.tif"
    elif how == "dots_typo":
        doc["target"]["dots"] = "white"
    elif how == "one_depth":
        doc["positions"] = doc["positions"][:1]
    path.write_text("[target\nkind = " if how == "not_toml" else tomli_w.dumps(doc))


@settings(max_examples=8)
@given(
    what=st.sampled_from(("image",) * 8 + FILE_DAMAGE),
    how=st.sampled_from(IMAGE_DAMAGE),
    depth=st.integers(0, len(DEPTHS) - 1),
    seed=st.integers(0, 2**16),
)
def test_corrupted_target_gives_one_line(scenes, tmp_path_factory, what, how, depth, seed):
    d = tmp_path_factory.mktemp("fuzz")
    images, _ = _readout(scenes["rectangular"]["bright"], "zero")
    argv = _files(d, scenes, images)
    rng = np.random.default_rng(seed)
    if what == "image":
        bad = d / f"calib/z{DEPTHS[depth]:+.3f}.tif"
        if how in ("uniform", "zeros", "noise"):  # no dots anywhere: every depth
            for z in DEPTHS:
                _damage_image(d / f"calib/z{z:+.3f}.tif", how, rng, images[0].shape)
            bad = d / "calib/z-10.000.tif"
        else:
            _damage_image(bad, how, rng, images[0].shape)
        name = bad.name
    else:
        _damage_file(d / "target.toml", what)
        name = {"missing_image": "nope.tif"}.get(what, "target.toml")
    rc, err = _cli(argv)
    msg = err.strip()
    assert rc == 1 and len(msg.splitlines()) == 1 and "Traceback" not in msg, (what, how, err)
    assert msg.startswith("lffsi calibrate: error: ") and "unexpected failure" not in msg, msg
    assert name in msg, msg
    assert not (d / "cal.npz").exists()
