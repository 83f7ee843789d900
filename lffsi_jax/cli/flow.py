"""``lffsi flow PARTICLE_FRAMES --camera camera.toml | --calibration CAL --out DIR``: MART volumes
and 3D PIV vector fields from particle perspective views.

PARTICLE_FRAMES holds the particle images (e.g. after POD separation), either

* raw frames: a (multi-page) TIFF or a folder of TIFFs, such as ``lffsi separate``'s
  ``particles.tif``; they are decoded into the perspectives u² + v² ≤ ``--uv-radius``² with the
  lenslet grid of ``--calibration`` (after ``--dark`` / ``--white``; a hexagonal grid gives views
  resampled at half pitch along s, which the lines of sight follow); or perspective views:
* a NetCDF file with variable ``views`` ``(frame, view, t, s)`` and coordinates ``u``, ``v``
  ``(view,)`` (px from the microimage centre);
* a ``.npy`` file ``(n_frames, n_views, n_t, n_s)``, or a folder of ``.npy`` files, one
  ``(n_views, n_t, n_s)`` per frame (sorted by name); the perspectives are then a square
  ``√n_views × √n_views`` grid with u, v from −``--uv-radius`` to +``--uv-radius`` px.

A static background left in the frames (e.g. a plate in raw frames) is removed by
``--background min|median`` (per view pixel over all frames), a noise floor by ``--threshold``.
A volume outside the range the calibration was fitted on is refused.

Writes ``DIR/flow.nc`` (coordinates x, y, z in mm; u, v, w in mm/frame, and in mm/s with
``--frame-rate``; vorticity; valid; snr; one entry per consecutive frame pair),
``DIR/flow_pair_NNNN.vti`` (VTK image data for ParaView) and, with ``--save-volumes``,
``DIR/volumes.nc``. Files are written under a temporary name and renamed.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

from lffsi_jax.io._atomic import atomic_write


def add_parser(sub) -> None:
    p = sub.add_parser("flow", help="MART reconstruction + 3D PIV of particle perspective views",
                       description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("frames", type=Path, metavar="PARTICLE_FRAMES", help=".nc, .npy or folder of .npy")
    src = p.add_mutually_exclusive_group(required=True)
    src.add_argument("--calibration", type=Path, help="calibration file (DLFC) from lffsi calibrate")
    src.add_argument("--camera", type=Path, help="camera.toml: exact ray-model lines of sight")
    p.add_argument("--out", type=Path, required=True, help="output folder (created)")
    p.add_argument("--volume", type=float, nargs=6, metavar=("X0", "X1", "Y0", "Y1", "Z0", "Z1"),
                   help="reconstruction volume, mm (default: 90 %% of the field of view, depth ±30 %%)")
    p.add_argument("--voxel", type=float, default=0.1, help="voxel size, mm (paper: 0.1)")
    p.add_argument("--iterations", type=int, default=8, help="MART iterations (paper: 8)")
    p.add_argument("--relaxation", type=float, default=0.8, help="MART relaxation μ (paper: 0.8)")
    p.add_argument("--views-per-block", type=int, default=None, help="views per MART update (default √K)")
    p.add_argument("--windows", type=int, nargs="+", default=[64, 48, 32, 32], help="PIV windows per pass, voxels")
    p.add_argument("--overlaps", type=int, nargs="+", default=[32, 24, 16, 16], help="PIV overlaps per pass")
    p.add_argument("--uv-radius", type=float, default=4.0,
                   help="raw frames: perspectives u² + v² ≤ r²; .npy input: outermost u, v; px")
    p.add_argument("--dark", type=Path, default=None, help="raw frames: dark image subtracted first (TIFF)")
    p.add_argument("--white", type=Path, default=None, help="raw frames: white image for devignetting (TIFF)")
    p.add_argument("--background", choices=("none", "min", "median"), default="none",
                   help="subtract each view pixel's minimum or median over the frames first (removes a static "
                        "background such as a plate left in raw frames; median needs ≥ 3 frames)")
    p.add_argument("--threshold", type=float, default=0.0,
                   help="intensity subtracted from every view pixel before MART (noise floor), view units")
    p.add_argument("--view-blur", type=float, default=0.0, metavar="LENSLETS",
                   help="Gaussian σ (lenslets) applied to every view before MART (0: none); about 0.8 for "
                        "views decoded from raw plenoptic frames, whose particles light one lenslet per view")
    p.add_argument("--geometry-tol", type=float, default=0.05,
                   help="allowed deviation of the per-slice affine line-of-sight model from the calibration, px")
    p.add_argument("--save-volumes", action="store_true", help="also write the MART volumes")
    p.add_argument("--frame-rate", type=float, default=None, help="frame rate, Hz (velocities in mm/s too)")
    p.add_argument("--quiet", action="store_true", help="no progress bar")


def _raw_frames(path: Path, calibration: Path | None, uv_radius: float, dark: Path | None = None,
                white: Path | None = None):
    """Raw particle frames (a TIFF stack or a folder of TIFFs, e.g. `lffsi separate`'s
    particles.tif) decoded into perspective views with the calibration's lenslet grid (after
    subtracting ``dark`` and devignetting by ``white``, when given)."""
    from lffsi_jax.calib import load_calibration, view_grid
    from lffsi_jax.io.stacks import open_stack
    from lffsi_jax.lightfield import perspective_views

    if calibration is None:
        raise ValueError(f"{path}: raw frames need --calibration (its lenslet grid decodes them into views)")
    grid = load_calibration(calibration).grid
    stack = open_stack(path)
    if tuple(stack.shape[1:]) != tuple(grid.image_shape):
        raise ValueError(f"{path}: frames are {stack.shape[2]}×{stack.shape[1]} px but the calibration "
                         f"{calibration} is for {grid.image_shape[1]}×{grid.image_shape[0]} px")
    uv = view_grid(uv_radius).astype(np.float32)
    extra = {name: _image(f, grid.image_shape, name) for name, f in (("dark", dark), ("white", white)) if f is not None}

    def read(i):
        views, _ = perspective_views(np.asarray(stack.read_frames(i, i + 1)[0], np.float32), grid, uv, **extra)
        return np.asarray(views)

    return read, stack.shape[0], tuple(read(0).shape), uv


def _image(path: Path, shape, name: str) -> np.ndarray:
    from lffsi_jax.io.tiff import read_tiff

    if not path.exists():
        raise FileNotFoundError(f"--{name} {path}: no such file")
    img = np.asarray(read_tiff(path), np.float32)
    if img.shape != tuple(shape):
        raise ValueError(f"--{name} {path}: image is {img.shape[1]}×{img.shape[0]} px but the frames are "
                         f"{shape[1]}×{shape[0]} px")
    return img


def _load_frames(path: Path, uv_radius: float, calibration: Path | None = None, dark: Path | None = None,
                 white: Path | None = None):
    """Returns a per-frame reader, the number of frames, (K, n_t, n_s) and the uv list."""
    if not path.exists():
        raise FileNotFoundError(f"{path}: no such file or folder")
    raw = path.suffix.lower() in (".tif", ".tiff") or (path.is_dir() and any(path.glob("*.tif*")))
    if not raw and (dark is not None or white is not None):
        raise ValueError(f"{path}: --dark/--white apply to raw TIFF frames only (these are perspective views)")
    if raw:
        read, n, shape, uv = _raw_frames(path, calibration, uv_radius, dark, white)
    elif path.is_dir():
        files = sorted(path.glob("*.npy"))
        if not files:
            raise ValueError(f"{path}: folder holds no .npy frame files")
        shape = np.load(files[0], mmap_mode="r").shape
        for f in files[1:]:
            s = np.load(f, mmap_mode="r").shape
            if s != shape:
                raise ValueError(f"{f}: frame shape {s} differs from {files[0].name}'s {shape}; all frames "
                                 "must have the same (n_views, n_t, n_s)")
        read, n, uv = (lambda i: np.load(files[i])), len(files), None
    elif path.suffix == ".npy":
        arr = np.load(path, mmap_mode="r")
        if arr.ndim != 4:
            raise ValueError(f"{path}: expected (n_frames, n_views, n_t, n_s), got shape {arr.shape}")
        read, n, shape, uv = (lambda i: np.asarray(arr[i])), arr.shape[0], arr.shape[1:], None
    elif path.suffix in (".nc", ".h5", ".netcdf"):
        import xarray as xr

        ds = xr.open_dataset(path)
        if "views" not in ds or ds["views"].ndim != 4:
            raise ValueError(f"{path}: needs a variable 'views' with dims (frame, view, t, s)")
        if "u" not in ds or "v" not in ds:
            raise ValueError(f"{path}: needs coordinates 'u' and 'v' along 'view' (px)")
        da = ds["views"]
        uv = np.stack([ds["u"].values, ds["v"].values], axis=1).astype(np.float32)
        read, n, shape = (lambda i: da[i].values), da.shape[0], da.shape[1:]
    else:
        raise ValueError(f"{path}: PARTICLE_FRAMES must be raw TIFF frames, a .nc or .npy file or a folder of .npy files")
    if len(shape) != 3:
        raise ValueError(f"{path}: each frame must be (n_views, n_t, n_s), got {shape}")
    if n < 2:
        raise ValueError(f"{path}: needs at least two frames for PIV, got {n}")
    if uv is None:
        m = round(np.sqrt(shape[0]))
        if m * m != shape[0]:
            raise ValueError(f"{path}: {shape[0]} views are not a square grid; give a NetCDF file with u, v")
        u = np.linspace(-uv_radius, uv_radius, m, dtype=np.float32)
        uv = np.stack(np.meshgrid(u, u, indexing="xy"), -1).reshape(-1, 2)
    if uv.shape[0] != shape[0]:
        raise ValueError(f"{path}: {uv.shape[0]} (u, v) pairs for {shape[0]} views")
    return read, n, tuple(shape), uv


def _projector(args, view_shape):
    from lffsi_jax.flow import CallableProjector, RayProjector

    if args.camera is not None:
        from lffsi_jax.io.camera_file import load_camera

        cam = load_camera(args.camera)
        lat = (cam.lattice.n_t, cam.lattice.n_s)
        r = _resample(cam.lattice.kind, lat, view_shape)
        if r is None:
            raise ValueError(f"{args.camera}: the camera has {lat[1]}×{lat[0]} lenslets but the views are "
                             f"{view_shape[1]}×{view_shape[0]}; use the camera the views were decoded with")
        half = 0.45 * float(cam.object_pitch) * np.array([lat[1], lat[0]])
        return RayProjector(cam), half, None, r
    from lffsi_jax.calib import load_calibration

    cal = load_calibration(args.calibration)
    dlfc = getattr(cal, "dlfc", cal)
    half = 0.9 * np.asarray(dlfc.half_range[:2], float)
    lat = (cal.grid.n_t, cal.grid.n_s)
    r = _resample(cal.grid.kind, lat, view_shape)
    if r is None:
        raise ValueError(f"{args.calibration}: the calibration's lenslet grid is {lat[1]}×{lat[0]} ({cal.grid.kind}) "
                         f"but the views are {view_shape[1]}×{view_shape[0]}; use the calibration of this camera")
    return CallableProjector(dlfc, pointwise=True), half, dlfc, r


def _resample(kind: str, lattice: tuple[int, int], view_shape) -> int | None:
    """View samples per lenslet along s (1; or 2 for the resampled views of a hexagonal lattice),
    None when the views do not fit the lattice."""
    n_t, n_s = (int(v) for v in view_shape)
    if n_t == lattice[0] and n_s == lattice[1]:
        return 1
    if kind == "hexagonal" and n_t == lattice[0] and n_s == 2 * lattice[1]:
        return 2
    return None


# how far a volume may reach beyond the box of calibration points, as a fraction of its size: the
# DLFC polynomial extrapolates smoothly a little sideways (fit_geometry then checks the field of
# view), but not in depth, where a cubic in z diverges quickly outside the target positions
_LATERAL_MARGIN, _DEPTH_MARGIN = 0.25, 0.05


def check_calibrated_range(dlfc, bounds, calibration: Path) -> None:
    """ValueError naming ``--volume`` and the file when ``bounds`` (x0, x1, y0, y1, z0, z1, mm)
    leave the range the calibration was fitted on."""
    c, h = np.asarray(dlfc.center[:3], float), np.asarray(dlfc.half_range[:3], float)
    b = np.asarray(bounds, float).reshape(3, 2)
    for k, (name, margin) in enumerate((("x", _LATERAL_MARGIN), ("y", _LATERAL_MARGIN), ("z", _DEPTH_MARGIN))):
        lo, hi = c[k] - h[k] * (1 + 2 * margin), c[k] + h[k] * (1 + 2 * margin)
        if b[k, 0] < lo - 1e-9 or b[k, 1] > hi + 1e-9:
            raise ValueError(
                f"--volume {name} ∈ [{b[k, 0]:g}, {b[k, 1]:g}] mm is not covered by the calibration {calibration}: "
                f"it was fitted on {name} ∈ [{c[k] - h[k]:g}, {c[k] + h[k]:g}] mm (usable to [{lo:g}, {hi:g}]); "
                "shrink --volume or calibrate with target positions spanning it")


_atomic = atomic_write


def _background(read, n: int, mode: str, path: Path):
    """Per-view-pixel minimum or median over all ``n`` frames (0 for ``none``)."""
    if mode == "none":
        return np.float32(0.0)
    if mode == "min":
        bg = np.asarray(read(0), np.float32)
        for i in range(1, n):
            bg = np.minimum(bg, np.asarray(read(i), np.float32))
        return bg
    if n < 3:
        raise ValueError(f"{path}: --background median needs at least 3 frames, got {n}")
    return np.median(np.stack([np.asarray(read(i), np.float32) for i in range(n)]), axis=0)


def run(args: argparse.Namespace) -> int:
    import jax.numpy as jnp
    import xarray as xr
    from tqdm import tqdm

    from lffsi_jax.flow import VolumeGrid, fit_geometry, mart, to_physical, volume_piv, vorticity

    if args.iterations < 1 or not 0 < args.relaxation <= 2 or args.voxel <= 0:
        raise ValueError("--iterations must be ≥ 1, --relaxation in (0, 2], --voxel > 0")
    if len(args.windows) != len(args.overlaps):
        raise ValueError("--windows and --overlaps need one value per pass each")
    read, n, (k, nt, ns), uv = _load_frames(args.frames, args.uv_radius, args.calibration, args.dark, args.white)
    proj, half, dlfc, resample = _projector(args, (nt, ns))
    bounds = args.volume or (-half[0], half[0], -half[1], half[1], -0.6 * half.min(), 0.6 * half.min())
    if dlfc is not None:
        check_calibrated_range(dlfc, bounds, args.calibration)
    grid = VolumeGrid.from_bounds(bounds, args.voxel)
    if min(grid.shape) < max(args.windows):
        raise ValueError(f"volume {grid.shape[::-1]} voxels (x, y, z) is smaller than the largest PIV window "
                         f"{max(args.windows)}; enlarge --volume, reduce --voxel or --windows")
    geom = fit_geometry(proj, grid, uv, (nt, ns), resample=resample, tol=args.geometry_tol)
    block = args.views_per_block or max(d for d in range(1, round(np.sqrt(k)) + 1) if k % d == 0)
    if args.threshold < 0:
        raise ValueError(f"--threshold must be ≥ 0, got {args.threshold}")
    if args.view_blur < 0:
        raise ValueError(f"--view-blur must be ≥ 0 lenslets, got {args.view_blur}")
    background = _background(read, n, args.background, args.frames)

    def volume_of(i):
        views = np.asarray(read(i), np.float32)
        if not np.all(np.isfinite(views)):
            raise ValueError(f"{args.frames}: frame {i} holds NaN or inf values")
        if not views.max() > 0:
            raise ValueError(f"{args.frames}: frame {i} is an empty particle image (all views ≤ 0)")
        views = np.maximum(views - background - args.threshold, 0)
        if not views.max() > 0:
            raise ValueError(f"{args.frames}: frame {i} is empty after --background {args.background} and "
                             f"--threshold {args.threshold} (nothing above the background)")
        return mart(geom, jnp.asarray(views), iterations=args.iterations, relaxation=args.relaxation,
                    views_per_block=block, view_blur=args.view_blur).volume

    args.out.mkdir(parents=True, exist_ok=True)
    vols, fields = [], []
    prev = volume_of(0)
    if args.save_volumes:
        vols.append(np.asarray(prev))
    for i in tqdm(range(n - 1), desc="frame pairs", disable=args.quiet):
        cur = volume_of(i + 1)
        fields.append(volume_piv(prev, cur, grid, tuple(args.windows), tuple(args.overlaps)))
        if args.save_volumes:
            vols.append(np.asarray(cur))
        prev = cur
    f0 = fields[0]
    vel = np.stack([np.asarray(f.velocity) for f in fields])  # (pair, z, y, x, 3)
    vort = np.stack([np.asarray(vorticity(f.velocity, f.spacing)) for f in fields])
    dims = ("pair", "z", "y", "x")
    data = {c: (dims, vel[..., i], {"units": "mm/frame"}) for i, c in enumerate("uvw")}
    data["vorticity"] = ((*dims, "component"), vort, {"units": "1/frame", "components": "x y z"})
    data["valid"] = (dims, np.stack([np.asarray(f.valid) for f in fields]).astype(np.int8))
    data["snr"] = (dims, np.stack([np.asarray(f.snr) for f in fields]))
    if args.frame_rate is not None:
        for i, c in enumerate("uvw"):
            data[f"{c}_physical"] = (dims, np.asarray(to_physical(vel[..., i], args.frame_rate)), {"units": "mm/s"})
        data["vorticity_physical"] = ((*dims, "component"), np.asarray(to_physical(vort, args.frame_rate)),
                                      {"units": "1/s"})
    coords = {"x": ("x", np.asarray(f0.x), {"units": "mm"}), "y": ("y", np.asarray(f0.y), {"units": "mm"}),
              "z": ("z", np.asarray(f0.z), {"units": "mm"}), "pair": np.arange(n - 1),
              "frame_a": ("pair", np.arange(n - 1))}
    attrs = {"background": args.background, "threshold": args.threshold, "view_blur_lenslets": args.view_blur,
             "voxel_mm": args.voxel, "volume_mm": list(map(float, bounds)), "iterations": args.iterations,
             "relaxation": args.relaxation, "views_per_block": block, "windows": list(args.windows),
             "overlaps": list(args.overlaps), "geometry_residual_px": float(geom.residual),
             "view_resample": resample}
    if args.frame_rate is not None:
        attrs["frame_rate_hz"] = args.frame_rate
    ds = xr.Dataset(data, coords=coords, attrs=attrs)
    _atomic(args.out / "flow.nc", lambda p: ds.to_netcdf(p, engine="h5netcdf"))
    _write_vtk(args.out, fields, vel, vort)
    if args.save_volumes:
        vds = xr.Dataset({"intensity": (("frame", "z", "y", "x"), np.stack(vols))},
                         coords={"x": ("x", np.asarray(grid.axis(0)), {"units": "mm"}),
                                 "y": ("y", np.asarray(grid.axis(1)), {"units": "mm"}),
                                 "z": ("z", np.asarray(grid.axis(2)), {"units": "mm"})})
        _atomic(args.out / "volumes.nc", lambda p: vds.to_netcdf(p, engine="h5netcdf"))
    print(f"wrote {n - 1} vector fields ({vel.shape[1:4][::-1]} vectors x, y, z) to {args.out}")
    return 0


def _write_vtk(out: Path, fields, vel, vort) -> None:
    import pyvista as pv

    for p, f in enumerate(fields):
        sp = np.asarray(f.spacing, float)
        img = pv.ImageData(dimensions=(f.x.shape[0], f.y.shape[0], f.z.shape[0]), spacing=tuple(sp),
                           origin=(float(f.x[0]), float(f.y[0]), float(f.z[0])))
        img.point_data["velocity"] = vel[p].reshape(-1, 3)  # C order (z, y, x): x fastest, as VTK
        img.point_data["vorticity"] = vort[p].reshape(-1, 3)
        img.point_data["valid"] = np.asarray(f.valid).reshape(-1).astype(np.uint8)
        _atomic(out / f"flow_pair_{p:04d}.vti", lambda t, img=img: img.save(t))
