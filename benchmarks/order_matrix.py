"""The DLFC order ``calibrate(order="auto")`` chooses on every robustness-matrix condition
(issue 13, AUTO): the calibrate stage of ``benchmarks/robustness.py`` on its own data and
settings (56×42 crop of the Table-1 camera, seed 3, 7-depth dot target, dark frame).

    python benchmarks/order_matrix.py [--lattice rect hex] [--conditions NAME ...]

Per row: the order auto picks, the 5-fold held-out-dot RMS of orders 3 and 4 (lenslet
pitches), the fit RMS and the dots' depth-error std (triangulated back through the DLFC,
microlenses) at the chosen order and at order 3, and the calibrate seconds of order 3 and of
auto. ``calibrate(order="auto")`` is ``calibrate(order=3)`` followed by
``calib.select_order`` (called here so that one order-3 calibration serves both columns):
auto's seconds are order 3's plus the selection's (10 cross-validation fits and the refit at 4
where chosen). Wall seconds of one call each (the first row's include compilation).
Conditions that only change ``calibrate``'s keywords (the ``--order 4`` row) are
the same data as another row and are skipped.
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import machine
from robustness import CONDITIONS, LATTICES, _config, _merge, _write, dots_z

DEPTHS = [-15.0, -10.0, -5.0, 0.0, 5.0, 10.0, 15.0]  # the matrix's calibration target, mm


def order_row(lattice: str, name: str, crop, tmp: Path) -> dict:
    """Synthesise one condition's target set, calibrate at order 3, then select as auto does."""
    from lffsi_jax import calib
    from lffsi_jax.io import load_camera, read_tiff

    cond = dict(CONDITIONS[name])
    for key in ("stages", "calibrate"):
        cond.pop(key, None)
    target_cond = cond.pop("target", {})
    target = {"enabled": True, "depths_mm": DEPTHS, "samples_per_pixel": 8}
    ds = _write(_config(lattice, crop, cond, target=_merge(target, target_cond)), tmp / "calib")
    tgt = calib.load_target(ds / "target.toml")
    images = [read_tiff(f) for f in tgt.files]
    args = (read_tiff(ds / "white.tif"), images, tgt, load_camera(ds / "camera.toml"))
    t0 = time.perf_counter()
    res3 = calib.calibrate(
        *args, dark=read_tiff(ds / "dark.tif"), name=str(ds / "white.tif"), order=3
    )
    t3 = time.perf_counter() - t0
    t0 = time.perf_counter()
    auto = calib.select_order(res3, tgt)
    t_sel = time.perf_counter() - t0
    z3 = dots_z(res3)
    picked = auto.order
    return {
        "order": picked,
        "cv": dict(auto.order_cv),
        "rms": (float(auto.report.rms), float(res3.report.rms)),
        "dz": (z3 if picked == 3 else dots_z(auto), z3),
        "seconds": (t3, t3 + t_sel),
    }


def _line(lat: str, name: str, r: dict) -> str:
    cv, (ra, r3), (za, z3), (t3, ta) = r["cv"], r["rms"], r["dz"], r["seconds"]
    return (
        f"| {lat} | {name} | {r['order']} | {cv[3]:.5f} / {cv[4]:.5f} | {ra:.4f} / {r3:.4f} | "
        f"{za:.2f} / {z3:.2f} | {t3:.0f} / {ta:.0f} |"
    )


def _distinct_data() -> list:
    """The conditions whose data differ: a row that only changes the ``calibrate`` keywords of
    another (e.g. "radial distortion, calibrate --order 4") is the same data set."""
    seen, names = set(), []
    for name, cond in CONDITIONS.items():
        key = repr(sorted((k, repr(v)) for k, v in cond.items() if k != "calibrate"))
        if key not in seen:
            seen.add(key)
            names.append(name)
    return names


def main(argv=None) -> list:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--lattice", nargs="+", choices=sorted(LATTICES), default=["rect", "hex"])
    ap.add_argument("--conditions", nargs="+", default=None, help="condition names (default: all)")
    ap.add_argument("--crop", type=int, nargs=2, default=(56, 42), help="lenslets (n_s, n_t)")
    args = ap.parse_args(argv)
    names = args.conditions or _distinct_data()
    unknown = set(names) - set(CONDITIONS)
    if unknown:
        ap.error(f"unknown conditions {sorted(unknown)}; choose from {list(CONDITIONS)}")
    print(machine())
    print(
        "| lattice | condition | auto picks | held-out RMS 3 / 4 | fit RMS auto / 3 | "
        "dots z auto / 3, ml | calibrate s 3 / auto |"
    )
    rows = []
    for lat in args.lattice:
        for name in names:
            with tempfile.TemporaryDirectory() as tmp:
                try:
                    r = order_row(LATTICES[lat], name, args.crop, Path(tmp))
                except ValueError as err:  # a named stop: reported, the matrix goes on
                    print(f"| {lat} | {name} | stop: {str(err).splitlines()[0][:120]} |")
                    continue
            rows.append((lat, name, r))
            print(_line(lat, name, r), flush=True)
    return rows


if __name__ == "__main__":
    main()
