"""The robustness matrix (issue 13): every stage on cameras, sensors and targets our renderer
does not make by default, each cell passing a stated accuracy or stopping with a named message.

    python benchmarks/robustness.py [--lattice rect hex] [--conditions NAME ...] [--stages ...]
        [--noise-seeds N]

Rows are conditions (synth config overrides: black level, dark subtraction, clipping, hot and
dead pixels, fixed pattern, vignetting, distortion, microlens-array imperfections, ray sampling,
target variants), columns the stages:

- ``calibrate``: ``calib.calibrate`` (the driver ``lffsi calibrate`` runs; its CLI turns a
  ``CalibrationError`` into one line and exit code 1, tested in tests/test_calib_robust.py);
  reprojection RMS in lenslets (bar 0.05) and the target dots triangulated back through the
  fitted DLFC: their depth-error std in microlenses (reported).
- ``surface``: tilted plates (0° at −8 mm, 30° at +6 mm) through ``structure.reconstruct_frame``
  and ``structure.fit_surface`` (what ``lffsi surface`` writes) with that calibration;
  depth-error std in microlenses of the points and of the fitted surface at the points, per
  plate; the cell's value is the points' worst std / the paper's Fig. 4 value at that tilt
  (bar: ≤ 1; the fitted surface's 32×32 nodes over the ~12 points of a 56×42 crop vary by
  ±50 % between runs, so it is printed, not judged). The truth is in the calibration's frame,
  the target's (``plate_truth``: with the grid rotated in its plane or the card tilted, the
  world axes follow the card). ``--noise-seeds n`` repeats each plate with n draws of its
  readout noise and rays (``sequence.noise_seed``): mean ± half the range.
- ``flow``: a uniform shift (0.30, −0.15, 0.15) mm/frame and a vortex ring, two frames each,
  through ``flow.reconstruct_pairs``; error std per component in microlenses (bar 0.5).

A cell reads ``pass <number>``, ``FAIL <number>`` (ran, missed the bar) or ``stop: <message>``
(a clear error from the library: acceptable only where the condition is hopeless); an exception
that is not a ``ValueError`` is printed as ``RAW <type>`` — a bug. A surface FAIL names why:
``unresolved`` (over the bar by less than the noise draws resolve, ``plate_verdict``) or its
measured cause (``CAUSES``, each asserted by tests/test_robust_causes.py).
"""

from __future__ import annotations

import argparse
import functools
import sys
import tempfile
import time
import traceback
from pathlib import Path

import jax
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import machine

FIG4 = {0.0: 0.123, 15.0: 0.238, 30.0: 0.270, 45.0: 0.347}  # paper, microlenses
BARS = {"calibrate": 0.05, "flow": 0.5}
PLATES = ((-8.0, 0.0), (6.0, 30.0))  # (z0 mm, tilt °)
SHIFT = (0.30, -0.15, 0.15)  # mm/frame

CONDITIONS: dict[str, dict] = {
    "default (black level 10)": {},
    "black level 0": {"sensor": {"dark_offset_counts": 0.0}},
    "dark-subtracted float32": {"sensor": {"dark_subtraction": "float32"}},
    "dark-subtracted int16": {"sensor": {"dark_subtraction": "int16"}},
    "clipping (saturation 2600)": {"sensor": {"saturation_counts": 2600}},
    "hot + dead pixels 0.1 %": {
        "sensor": {"hot_pixel_fraction": 1e-3, "dead_pixel_fraction": 1e-3}
    },
    "PRNU 2 % + row/column pattern": {
        "sensor": {
            "prnu_percent": 2.0,
            "dsnu_counts": 2.0,
            "column_offset_counts": 2.0,
            "row_offset_counts": 1.0,
        }
    },
    "cos⁴ vignetting": {"camera": {"natural_vignetting": True}},
    "gain 1.5 (white clipped)": {"sensor": {"gain": 1.5}},
    # the order-3 failure the cause names (the default `order="auto"` picks 4 here)
    "radial distortion": {"camera": {"distortion_k1": 2e-3}, "calibrate": {"order": 3}},
    "radial distortion, calibrate --order 4": {
        "camera": {"distortion_k1": 2e-3},
        "calibrate": {"order": 4},
    },
    "MLA rotation 0.4°": {"camera": {"mla_rotation_deg": 0.4}},
    "13.7 px per lenslet": {"camera": {"pixels_per_lenslet": 13.7}},
    "lenslet jitter 2 %": {"camera": {"lenslet_jitter": 0.02}},
    "missing + dim lenslets": {"camera": {"missing_lenslets": 6, "dim_lenslets": 12}},
    "per-lens gain 5 %": {"camera": {"lenslet_gain_std": 0.05}},
    "random ray sampling": {"surface": {"sampling": "random"}, "particles": {"sampling": "random"}},
    # target variants: only the calibration sees them (the surface shows what a bad fit costs)
    "black card, black level 0": {
        "sensor": {"dark_offset_counts": 0.0},
        "target": {"background": 0.0},
        "stages": ("calibrate", "surface"),
    },
    "dark dots on a bright card": {"target": {"dots": "dark"}, "stages": ("calibrate", "surface")},
    "card smaller than the view": {
        "target": {"half_size_mm": 2.0},
        "stages": ("calibrate", "surface"),
    },
    "dot diameter 15 % off the file": {
        "target": {"diameter_error": 0.15},
        "stages": ("calibrate", "surface"),
    },
    "10 % of the dots missing": {
        "target": {"missing_fraction": 0.1},
        "stages": ("calibrate", "surface"),
    },
    "grid rotated 10° in its plane": {
        "target": {"rotation_deg": 10.0},
        "stages": ("calibrate", "surface"),
    },
    "card tilted 2°": {"target": {"tilt_deg": 2.0}, "stages": ("calibrate", "surface")},
    "z of +5 mm stated as +5.1 mm": {
        "target": {"z_errors_mm": [0.0, 0.0, 0.0, 0.0, 0.1, 0.0, 0.0]},
        "stages": ("calibrate", "surface"),
    },
}
LATTICES = {"rect": "rectangular", "hex": "hexagonal"}


def _merge(a: dict, b: dict) -> dict:
    out = {k: (dict(v) if isinstance(v, dict) else v) for k, v in a.items()}
    for k, v in b.items():
        out[k] = (
            _merge(out.get(k, {}), v) if isinstance(v, dict) and isinstance(out.get(k), dict) else v
        )
    return out


def _config(lattice: str, crop, condition: dict, **parts) -> dict:
    base = {
        "camera": {"preset": "imperx_b6620", "lattice": lattice, "crop": list(crop)},
        "sequence": {"n_frames": 1, "seed": 3},
        "particles": None,
        "flow": {"kind": "none"},
        "surface": {"kind": "none"},
        "target": {"enabled": False},
        "output": {"components": False},
    }
    return _merge(_merge(base, parts), condition)


def _write(cfg: dict, out: Path) -> Path:
    from lffsi_jax.synth import SynthConfig, write_dataset

    with jax.numpy_rank_promotion("allow"):
        write_dataset(SynthConfig.model_validate(cfg), out, progress=False)
    return out


class Stop(Exception):
    """A stage ended with a clear, user-facing message (what a cell reports as ``stop``)."""


def _guard(fn):
    """Run one stage: ``(status, value, message)``; ValueError → stop, anything else → RAW."""
    try:
        return fn()
    except (Stop, ValueError) as err:
        return "stop", np.nan, str(err).splitlines()[0][:160]
    except Exception as err:  # a raw exception is what this benchmark looks for
        tb = traceback.format_exception_only(type(err), err)[-1].strip()
        return "RAW", np.nan, f"{type(err).__name__}: {tb[:160]}"


def dots_z(res) -> float:
    """Depth-error std (microlenses) of the inlier dots of a calibration result ``res``
    triangulated back through its fitted DLFC."""
    import jax.numpy as jnp

    from lffsi_jax import calib
    from lffsi_jax.flow import object_lenslet_mm

    keep, c = ~res.outliers, res.correspondences
    xyz, st, valid = calib.group_by_point(
        calib.Correspondences(c.xyz[keep], c.uv[keep], c.st[keep]), res.uv
    )
    tri = calib.triangulate(
        res.dlfc,
        jnp.asarray(np.nan_to_num(st), jnp.float32),
        jnp.asarray(res.uv, jnp.float32),
        jnp.asarray(valid),
    )
    ok = np.asarray(tri.converged) & (valid.sum(1) >= 3)
    dz = (np.asarray(tri.xyz)[ok, 2] - xyz[ok, 2]) / object_lenslet_mm(res.calibration())
    return float(np.std(dz))


def calibrate_stage(ds: Path, **options) -> tuple:
    """``calib.calibrate`` + ``save_calibration`` (what ``lffsi calibrate`` runs; ``options``: a
    condition's ``calibrate`` keywords, e.g. ``order=4``, the README's remedy for a distorting
    lens), then the dots triangulated back through the fitted DLFC: reprojection RMS (lenslets)
    and the dots' depth error std (microlenses)."""

    from lffsi_jax import calib
    from lffsi_jax.io import load_camera, read_tiff

    target = calib.load_target(ds / "target.toml")
    dark = read_tiff(ds / "dark.tif")
    res = calib.calibrate(
        read_tiff(ds / "white.tif"),
        [read_tiff(f) for f in target.files],
        target,
        load_camera(ds / "camera.toml"),
        dark=dark,
        name=str(ds / "white.tif"),
        **options,
    )
    calib.save_calibration(
        ds / "cal.npz",
        grid=res.grid,
        dlfc=res.dlfc,
        report=res.report,
        camera_toml=(ds / "camera.toml").read_text(),
        inputs={},
        view_kernel=res.view_kernel,
        aperture_radius_px=res.aperture_radius_px,
    )
    dz = dots_z(res)
    rms = float(res.report.rms)
    return ("pass" if rms < BARS["calibrate"] else "FAIL"), rms, f"dots z {dz:.2f} ml"


def plate_truth(p: np.ndarray, z0: float, tilt: float, target: dict) -> np.ndarray:
    """The true depth Z (mm) of a plate (camera frame: z = z0 + x tan(tilt)) at the world
    points ``p`` (m, 3), in the calibration's frame: the target's (X, Y along its grid, which
    ``target.rotation_deg`` turns in the card plane; Z = the card's stated depth, the card tilted
    by ``target.tilt_deg`` about y). Camera x of a world point: card coordinates (ξ, η) = the
    grid axes turned back, x = ξ cos θ; the target's Z is z − x tan θ."""
    phi = np.deg2rad(target.get("rotation_deg", 0.0))
    theta = np.deg2rad(target.get("tilt_deg", 0.0))
    xi = np.cos(phi) * p[:, 0] - np.sin(phi) * p[:, 1]
    x = xi * np.cos(theta)
    return z0 + x * (np.tan(np.deg2rad(tilt)) - np.tan(theta))


def _plate_std(cal, ml, z0, tilt, target, ds) -> tuple[float, float]:
    """(points, fitted) depth-error std (microlenses) of one plate data set."""
    from lffsi_jax.io.tiff import read_tiff
    from lffsi_jax.structure import fit_surface, reconstruct_frame, surface_settings

    raw = read_tiff(ds / "frames" / "frame_00000.tif").astype(np.float32)
    dark = read_tiff(ds / "dark.tif").astype(np.float32)
    white = read_tiff(ds / "white.tif").astype(np.float32)
    pc = reconstruct_frame(
        raw,
        cal,
        surface_settings(cal),
        jax.random.key(0),
        dark=dark,
        white=white,
        name=str(ds / "frames" / "frame_00000.tif"),
    )
    v = np.asarray(pc.valid)
    if v.sum() < 10:
        raise Stop(f"plate {tilt:.0f}° at {z0:+.0f} mm: only {int(v.sum())} valid points")
    p = np.asarray(pc.xyz)[v]
    plane = plate_truth(p, z0, tilt, target)
    points = float(np.std(p[:, 2] - plane)) / ml
    hg, _ = fit_surface(pc)  # the fitted surface ``lffsi surface`` writes (smoothness-regularised)
    fitted = float(np.std(np.asarray(hg(jax.numpy.asarray(p[:, :2]))) - plane)) / ml
    return points, fitted


def plate_verdict(draws, bar: float) -> tuple[str, str]:
    """Judge one plate's points std over noise draws (microlenses) against ``bar``: ``pass``
    when their mean is at or below it; ``FAIL`` when the mean is above the bar by more than two
    standard errors of the mean over the draws (a measured fail); else ``FAIL`` with the named
    message :data:`UNRESOLVED` (above the bar, but by less than the draws resolve: with 10–14
    points per plate one draw's std varies by ~20 %; the default's own 0° plate read 0.121 ±
    0.021 over 5 draws against the bar 0.123, 0.093 ± 0.026 since the affine final pass on
    rectangular views, RESULTS.md "Rect 0° plates")."""
    d = np.asarray(draws, float)
    if d.mean() <= bar:
        return "pass", ""
    sem = d.std(ddof=1) / np.sqrt(d.size) if d.size > 1 else np.inf
    return ("FAIL", "") if d.mean() - bar > 2.0 * sem else ("FAIL", UNRESOLVED)


UNRESOLVED = "unresolved: over the bar by < 2 standard errors of the draws"
# Cells that miss the bar for a measured cause (RESULTS.md, "Rect surface column, third pass");
# each is asserted by tests/test_robust_causes.py.
CAUSES = {
    ("rectangular", "radial distortion"): (
        "cause: the cubic DLFC does not follow the lens distortion (exact projections: model "
        "error 0.011 lenslets, order 4 0.001); calibrate --order 4 (next row)"
    ),
    ("hexagonal", "radial distortion"): (
        "cause: the cubic DLFC does not follow the lens distortion (exact projections: model "
        "error 0.012 lenslets, order 4 0.001); calibrate --order 4 (next row)"
    ),
    ("hexagonal", "card smaller than the view"): (
        "cause: the DLFC fitted to the ±2 mm card's dots extrapolates beyond it (the plate "
        "frames through the default's calibration: 0.078 / 0.073); calibrate on a card that "
        "fills the view"
    ),
    ("rectangular", "random ray sampling"): (
        "cause: the renderer's 16 random rays per pixel carry 1.5–1.8× the Monte-Carlo noise "
        "of its quasi-random pattern, 0.7–1.1× the sensor's: a noisier image, not a camera"
    ),
    ("hexagonal", "random ray sampling"): (
        "cause: the renderer's 16 random rays per pixel carry 1.4× the Monte-Carlo noise of "
        "its quasi-random pattern, 0.64× the sensor's: a noisier image, not a camera"
    ),
}


def surface_stage(
    lattice, crop, condition, cal_path: Path, tmp: Path, target=None, seeds=(None,), name=""
) -> tuple:
    """Both plates with each noise seed (None: the data set's own draw; an int: another draw of
    the readout noise and rays, ``sequence.noise_seed``): the cell is the worst plate's mean
    points std / paper, judged by :func:`plate_verdict` (a measured fail names its cause from
    :data:`CAUSES` where one is known); each plate prints mean ± half the range over seeds
    (points/fitted)."""
    from lffsi_jax.calib import load_calibration
    from lffsi_jax.flow import object_lenslet_mm

    cal = load_calibration(cal_path)
    ml = object_lenslet_mm(cal)
    worst, parts, status, notes = 0.0, [], "pass", set()
    for z0, tilt in PLATES:
        runs = []
        for seed in seeds:
            seq = {"n_frames": 1, "seed": 3} | ({} if seed is None else {"noise_seed": seed})
            plate = {"kind": "plate", "motion": "static", "z_mm": z0, "tilt_deg": tilt}
            ds = _write(
                _config(
                    lattice,
                    crop,
                    condition,
                    sequence=seq,
                    surface=plate | {"samples_per_pixel": 16},
                ),
                tmp / f"plate_{z0:+.0f}_{tilt:.0f}_{seed}",
            )
            runs.append(_plate_std(cal, ml, z0, tilt, target or {}, ds))
        pts, fit = np.asarray(runs).T
        worst = max(worst, float(pts.mean()) / FIG4[tilt])
        verdict, note = plate_verdict(pts, FIG4[tilt])
        if verdict == "FAIL":  # the measured cause where one is known, also beside UNRESOLVED
            status = "FAIL"
            named = [n for n in (note, CAUSES.get((lattice, name))) if n]
            notes.update(named or ["cause not named yet"])
        if len(runs) == 1:
            parts.append(f"{pts[0]:.3f}/{fit[0]:.3f}")
        else:
            half = lambda a: 0.5 * float(a.max() - a.min())  # noqa: E731
            parts.append(f"{pts.mean():.3f}±{half(pts):.3f}/{fit.mean():.3f}±{half(fit):.3f}")
    detail = ", ".join(parts) + "".join(f"; {n}" for n in sorted(notes) if n)
    return status, worst, detail


def _flow_error(lattice, crop, condition, cal, tmp: Path, flow: dict, name: str) -> np.ndarray:
    import xarray as xr
    from scipy.interpolate import RegularGridInterpolator

    from lffsi_jax.flow import flow_settings, raw_views, reconstruct_pairs
    from lffsi_jax.io.tiff import read_tiff

    s = flow_settings(cal, background="none")
    b = np.asarray(s.volume_mm, float).reshape(3, 2)
    vol = [
        [b[0, 0] - 0.6, b[0, 1] + 0.6],
        [b[1, 0] - 0.6, b[1, 1] + 0.6],
        [b[2, 0] - 0.8, b[2, 1] + 0.8],
    ]
    ds = _write(
        _config(
            lattice,
            crop,
            condition,
            sequence={"n_frames": 2, "seed": 3},
            flow=flow,
            particles={"density_ppm": 0.053, "volume_mm": vol, "rays": 256, "kernel": "gaussian"},
        ),
        tmp / name,
    )
    dark = read_tiff(ds / "dark.tif").astype(np.float32)
    white = read_tiff(ds / "white.tif").astype(np.float32)

    def views(i):
        raw = read_tiff(ds / "frames" / f"frame_{i:05d}.tif").astype(np.float32)
        return raw_views(raw, cal, s, dark=dark, white=white)

    series = reconstruct_pairs(views, 2, s.uv, cal, s, name=str(ds / "frames"))
    f = series.fields[0]
    vel = np.asarray(f.velocity)  # (z, y, x, 3)
    valid = np.asarray(f.valid).astype(bool)
    with xr.open_dataset(ds / "truth" / "truth.nc", engine="h5netcdf") as t:
        truth = t.displacement.load()
    zz, yy, xx = np.meshgrid(np.asarray(f.z), np.asarray(f.y), np.asarray(f.x), indexing="ij")
    pts = np.stack([xx, yy, zz], -1)
    ref = np.stack(
        [
            RegularGridInterpolator(
                (truth.x.values, truth.y.values, truth.z.values),
                truth.values[..., c],
                bounds_error=False,
            )(pts)
            for c in range(3)
        ],
        -1,
    )
    ok = valid & np.all(np.isfinite(ref), -1)
    if ok.sum() < 4:
        raise Stop(f"{name}: only {int(ok.sum())} valid vectors")
    return np.std(vel[ok] - ref[ok], axis=0)


def flow_stage(lattice, crop, condition, cal_path: Path, tmp: Path) -> tuple:
    from lffsi_jax.calib import load_calibration
    from lffsi_jax.flow import object_lenslet_mm

    cal = load_calibration(cal_path)
    ml = object_lenslet_mm(cal)
    shift = (
        _flow_error(
            lattice,
            crop,
            condition,
            cal,
            tmp,
            {"kind": "uniform", "displacement_mm": list(SHIFT)},
            "shift",
        )
        / ml
    )
    ring = (
        _flow_error(
            lattice,
            crop,
            condition,
            cal,
            tmp,
            {"kind": "vortex_ring", "radius_mm": 2.5, "core_mm": 1.2, "circulation_mm2": 1.2},
            "ring",
        )
        / ml
    )
    worst = float(max(shift.max(), ring.max()))
    detail = (
        "shift "
        + "/".join(f"{x:.2f}" for x in shift)
        + ", ring "
        + "/".join(f"{x:.2f}" for x in ring)
    )
    return ("pass" if worst < BARS["flow"] else "FAIL"), worst, detail


def run_cell(name: str, lattice: str, crop, stages, tmp: Path, seeds=(None,)) -> dict:
    cond = dict(CONDITIONS[name])
    only = cond.pop("stages", None)
    todo = [s for s in stages if only is None or s in only]
    target_cond = cond.pop("target", {})
    cal_options = cond.pop("calibrate", {})
    out = {}
    t0 = time.perf_counter()
    ds = tmp / "calib"
    target = {
        "enabled": True,
        "depths_mm": [-15.0, -10.0, -5.0, 0.0, 5.0, 10.0, 15.0],
        "samples_per_pixel": 8,
    }

    def synthesise():
        _write(_config(lattice, crop, cond, target=_merge(target, target_cond)), ds)
        return "pass", 0.0, ""

    made = _guard(synthesise)
    if made[0] != "pass":
        return {s: ("synth: " + made[0], np.nan, made[2]) for s in stages} | {"seconds": "0"}
    times = [time.perf_counter() - t0]
    out["calibrate"] = _guard(lambda: calibrate_stage(ds, **cal_options))
    times.append(time.perf_counter() - t0 - sum(times))
    have_cal = (ds / "cal.npz").exists() and out["calibrate"][0] in ("pass", "FAIL")
    surface = functools.partial(surface_stage, target=target_cond, seeds=seeds, name=name)
    for stage, fn in (("surface", surface), ("flow", flow_stage)):
        if stage not in todo:
            out[stage] = ("n/a", np.nan, "")
        elif stage in stages:
            out[stage] = (
                _guard(lambda fn=fn: fn(lattice, crop, cond, ds / "cal.npz", tmp))
                if have_cal
                else ("skip", np.nan, "no calibration")
            )
            times.append(time.perf_counter() - t0 - sum(times))
    out["seconds"] = "/".join(f"{t:.0f}" for t in times)
    return out


def _cell(r) -> str:
    status, value, msg = r
    if status == "n/a":
        return "—"
    if status in ("pass", "FAIL"):
        return f"{status} {value:.3f}" + (f" ({msg})" if msg else "")
    return f"{status}: {msg}"


def main(argv=None) -> list:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--lattice", nargs="+", choices=sorted(LATTICES), default=["rect", "hex"])
    ap.add_argument("--conditions", nargs="+", default=None, help="condition names (default: all)")
    ap.add_argument(
        "--stages",
        nargs="+",
        choices=("calibrate", "surface", "flow"),
        default=["calibrate", "surface", "flow"],
    )
    ap.add_argument("--crop", type=int, nargs=2, default=(56, 42), help="lenslets (n_s, n_t)")
    ap.add_argument(
        "--noise-seeds",
        type=int,
        default=1,
        help="surface: draws of the plates' readout noise and rays per plate (1: the data set's "
        "own; n: it and noise seeds 1 … n−1); the cell is the mean, ± half the range, judged by "
        "plate_verdict (5 draws: the default's 0° plate 0.093 ± 0.026, sem 0.010)",
    )
    args = ap.parse_args(argv)
    names = args.conditions or list(CONDITIONS)
    unknown = set(names) - set(CONDITIONS)
    if unknown:
        ap.error(f"unknown conditions {sorted(unknown)}; choose from {list(CONDITIONS)}")
    print(machine())
    print(
        "| lattice | condition | "
        + " | ".join(args.stages)
        + " | seconds (synth/"
        + "/".join(args.stages)
        + ") |"
    )
    print(
        f"crop {args.crop[0]}×{args.crop[1]} lenslets; bars: calibration RMS < {BARS['calibrate']} "
        "lenslets, plate std ≤ paper Fig. 4 (value: worst std / paper; per plate in microlenses), "
        f"flow error std < {BARS['flow']} microlenses per component (u/v/w)"
    )
    rows = []
    for lat in args.lattice:
        for name in names:
            with tempfile.TemporaryDirectory() as tmp:
                seeds = (None, *range(1, args.noise_seeds))
                r = run_cell(name, LATTICES[lat], args.crop, args.stages, Path(tmp), seeds)
            rows.append((lat, name, r))
            print(
                f"| {lat} | {name} | "
                + " | ".join(_cell(r[s]) for s in args.stages)
                + f" | {r['seconds']} s |",
                flush=True,
            )
    return rows


if __name__ == "__main__":
    main()
