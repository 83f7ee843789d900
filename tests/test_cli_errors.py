"""No raw exception reaches a user: every failure of a command is one line on stderr with exit
code 1 (130 for Ctrl-C), never a traceback; corrupted inputs to every command say what is wrong."""

from __future__ import annotations

import json

import jax.numpy as jnp
import numpy as np
import pytest
import tifffile

from lffsi_jax.calib import fit_dlfc, save_calibration, view_grid
from lffsi_jax.cli import main as cli
from lffsi_jax.io.camera_file import save_camera
from lffsi_jax.lightfield import LensletGrid
from lffsi_jax.optics import crop, imperx_b6620, project

CAM = crop(imperx_b6620(), 24, 20)
SHAPE = (int(CAM.height_px), int(CAM.width_px))


@pytest.fixture(scope="module")
def calibrated(tmp_path_factory):
    """A valid calibration of a 24×20-lenslet crop (exact-model DLFC, model lenslet grid) and a
    valid raw frame, written as files."""
    import jax

    d = tmp_path_factory.mktemp("cli_errors")
    save_camera(CAM, d / "camera.toml")
    uv = view_grid(2.0)
    g = np.stack(
        np.meshgrid(
            np.linspace(-1.6, 1.6, 5),
            np.linspace(-1.3, 1.3, 5),
            np.linspace(-4, 4, 5),
            indexing="ij",
        ),
        -1,
    ).reshape(-1, 3)
    xyz = np.repeat(g, len(uv), 0)
    uvs = np.tile(uv, (len(g), 1))
    stv = np.asarray(
        jax.vmap(lambda p, q: project(CAM, p, q))(
            jnp.asarray(xyz, jnp.float32), jnp.asarray(uvs, jnp.float32)
        )
    )
    model, report = fit_dlfc(xyz, uvs, stv, order=3)
    c = np.asarray(CAM.microimage_centers())
    grid = LensletGrid(
        "rectangular",
        SHAPE,
        c[0, 0],
        np.stack([c[0, 1] - c[0, 0], c[1, 0] - c[0, 0]]),
        n_s=CAM.lattice.n_s,
        n_t=CAM.lattice.n_t,
    )
    save_calibration(
        d / "cal.npz",
        grid=grid,
        dlfc=model,
        report=report,
        camera_toml=(d / "camera.toml").read_text(),
        inputs={"camera": d / "camera.toml"},
        # the exact-model DLFC has no sampling kernel; naming the surface default skips the
        # footprint correction (``structure.bundle_uv``), ~10 s of eager JAX per command
        view_kernel="gaussian",
    )
    rng = np.random.default_rng(0)
    tifffile.imwrite(d / "raw.tif", rng.integers(0, 4000, SHAPE, dtype=np.uint16))
    return d


def _run(argv, capsys) -> tuple[int, str]:
    rc = cli.main(argv)
    err = capsys.readouterr().err
    return rc, err


@pytest.mark.parametrize(
    "exc",
    [
        lambda: np.linalg.inv(
            np.zeros((2, 2))
        ),  # numpy LinAlgError (a ValueError raised inside numpy)
        lambda: np.zeros(3)[5],  # IndexError
        lambda: jnp.zeros((2, 3)) @ jnp.zeros((2, 3)),  # a JAX shape error (TypeError)
    ],
)
def test_unexpected_library_errors_are_one_line(exc, monkeypatch, capsys):
    from lffsi_jax.cli import surface

    monkeypatch.setattr(surface, "run", lambda args: exc())
    rc, err = _run(["surface", "x.tif", "--calibration", "c.npz", "--out", "o"], capsys)
    assert rc == 1 and "Traceback" not in err and len(err.strip().splitlines()) == 1
    assert (
        err.startswith("lffsi surface: error: unexpected failure") and "report it" in err
    )  # says what to do


def test_ctrl_c_is_exit_130_without_traceback(monkeypatch, capsys):
    from lffsi_jax.cli import surface

    def interrupted(args):
        raise KeyboardInterrupt

    monkeypatch.setattr(surface, "run", interrupted)
    rc, err = _run(["surface", "x.tif", "--calibration", "c.npz", "--out", "o"], capsys)
    assert rc == 130 and "interrupted" in err and "Traceback" not in err


CORRUPTIONS = (
    "truncate",
    "garbage",
    "float_nan",
    "wrong_shape",
    "three_d",
    "empty_file",
    "json_as_tif",
)


def _corrupt(path, how: str, rng) -> None:
    raw = path.read_bytes()
    if how == "truncate":
        path.write_bytes(raw[: int(rng.integers(8, len(raw) // 2))])
    elif how == "garbage":
        path.write_bytes(rng.integers(0, 256, 4096, dtype=np.uint8).tobytes())
    elif how == "float_nan":
        a = np.full(SHAPE, np.nan, np.float32)
        tifffile.imwrite(path, a)
    elif how == "wrong_shape":
        tifffile.imwrite(path, np.zeros((SHAPE[0] // 2, SHAPE[1]), np.uint16))
    elif how == "three_d":
        tifffile.imwrite(path, np.zeros((2, 3, 4, 5), np.uint16), photometric="minisblack")
    elif how == "empty_file":
        path.write_bytes(b"")
    else:
        path.write_text(json.dumps({"not": "a tiff"}))


COMMANDS = ("surface", "flow", "separate", "perspectives", "track")


@pytest.mark.parametrize("how", CORRUPTIONS)
@pytest.mark.parametrize("command", COMMANDS)
def test_corrupted_frames_give_a_message_not_a_traceback(calibrated, tmp_path, command, how, rng):
    """Every command × every corruption (each fails before any heavy work: ≈ 0.1 s apiece)."""
    import contextlib
    import io

    d = tmp_path
    bad = d / "frame.tif"
    bad.write_bytes((calibrated / "raw.tif").read_bytes())
    _corrupt(bad, how, rng)
    cal = str(calibrated / "cal.npz")
    argv = {
        "surface": ["surface", str(bad), "--calibration", cal, "--out", str(d / "o")],
        "flow": [
            "flow",
            str(bad),
            "--calibration",
            cal,
            "--out",
            str(d / "o"),
            "--quiet",
            "--windows",
            "8",
            "--overlaps",
            "4",
        ],
        "separate": ["separate", str(bad), "--out", str(d / "o")],
        "perspectives": ["perspectives", str(bad), "--calibration", cal, "--out", str(d / "o")],
        "track": [
            *("track", str(bad), "--calibration", cal, "--out", str(d / "o"), "--quiet"),
            *("--windows", "8", "--overlaps", "4"),
        ],
    }[command]
    err = io.StringIO()
    with contextlib.redirect_stderr(err), contextlib.redirect_stdout(io.StringIO()):
        rc = cli.main(argv)
    text = err.getvalue()
    msg = (
        text.strip().splitlines()[-1] if text.strip() else ""
    )  # progress bars may precede it on stderr
    assert rc == 1, (command, how, text)
    assert "Traceback" not in text and msg.startswith(f"lffsi {command}: error: "), text
    assert "unexpected failure" not in msg, msg  # a named message, not the safety net
    assert "frame.tif" in msg, msg  # it names the file


@pytest.mark.parametrize("how", ["garbage", "truncate", "json"])
def test_corrupted_calibration_is_named(calibrated, tmp_path, capsys, how):
    bad = tmp_path / "cal.npz"
    raw = (calibrated / "cal.npz").read_bytes()
    bad.write_bytes({"garbage": b"\x00" * 64, "truncate": raw[: len(raw) // 3], "json": b"{}"}[how])
    rc, err = _run(
        [
            "surface",
            str(calibrated / "raw.tif"),
            "--calibration",
            str(bad),
            "--out",
            str(tmp_path / "o"),
        ],
        capsys,
    )
    assert (
        rc == 1 and "cal.npz" in err and "Traceback" not in err and "unexpected failure" not in err
    ), err
