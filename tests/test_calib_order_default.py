"""The DLFC order is chosen by held-out dots by default, on every road to ``calib.calibrate``
(``benchmarks/order_matrix.py``: auto keeps the cubic on every undistorted matrix row and picks
the quartic where the main lens distorts); 3 and 4 are still accepted."""

from __future__ import annotations

import contextlib
import inspect
import io

import pytest
from _helpers import capture_calibrate_files

from lffsi_jax.calib import calibrate
from lffsi_jax.cli.main import build_parser, main
from lffsi_jax.pipeline import calibrate_files
from lffsi_jax.pipeline._config import CalibrationCfg

ARGV = ["calibrate", "--white", "w.tif", "--target", "t.toml", "--camera", "c.toml"]


def test_every_road_defaults_to_auto(monkeypatch, tmp_path):
    for fn in (calibrate, calibrate_files):
        assert inspect.signature(fn).parameters["order"].default == "auto", fn.__name__
    assert CalibrationCfg().order == "auto"
    seen = capture_calibrate_files(monkeypatch)  # what `lffsi calibrate` passes on
    with contextlib.redirect_stdout(io.StringIO()):
        assert main([*ARGV, "--out", str(tmp_path / "cal.npz")]) == 0
    assert seen["order"] == "auto"


@pytest.mark.parametrize("value", [3, 4, "auto"])
def test_explicit_orders_are_still_accepted(value):
    assert CalibrationCfg(order=value).order == value
    args = build_parser().parse_args([*ARGV, "--out", "o.npz", "--order", str(value)])
    assert args.order == value


def test_a_bad_order_is_named(capsys):
    with pytest.raises(ValueError, match="order"):
        CalibrationCfg(order=5)
    with pytest.raises(SystemExit):
        build_parser().parse_args([*ARGV, "--out", "o.npz", "--order", "five"])
    assert "--order" in capsys.readouterr().err
