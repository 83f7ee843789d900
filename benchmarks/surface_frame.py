"""Time to reconstruct one Table-1 frame end to end: raw 6600×4400 → 81 perspective views of
470×313 (decode) → disparity bundling (multigrid correlation of 80 view pairs, final pass,
optional IC-GN, RANSAC, inverse-DLFC triangulation) → smoothness-regularised surface fit.

    python benchmarks/surface_frame.py [--small] [--icgn]
    python benchmarks/surface_frame.py --profile [--tiny]

``--profile`` times ``structure.reconstruct_frame`` on ``benchmarks/gpu.py``'s surface case
(:func:`table1_case`: a random 29 MP raw, the calibration's default settings) stage by stage,
wall and CPU, each stage waited for, with the decode's gather kernel beside the matrix-product
one in the same rounds, the host↔device transfers of one frame (``jax.transfer_guard``), and
the bounds: the frame's bytes at the copy rate and the correlation FLOPs at the FFT rate, both
measured in the same run.

The views' content is a speckle image shifted by the thin-lens disparity of a plate at
z = 10 mm (Fourier shift), so the timing reflects real correlation work; the DLFC is fitted to
``optics.project`` correspondences (timing only). The decode is timed on a raw frame of the
same size. No peer runs this chain; the paper gives no timing (its workflow: MATLAB, 81 views of
942×628).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import machine, measure, measure_interleaved


def _speckle_views(cam, uv, z, rng):
    from scipy import ndimage

    n_t, n_s = cam.lattice.n_t, cam.lattice.n_s
    yy, xx = np.mgrid[:n_t, :n_s]
    img = np.zeros((n_t, n_s))
    for _ in range(int(n_t * n_s / 80)):
        cy, cx, r = rng.uniform(0, n_t), rng.uniform(0, n_s), rng.uniform(2.5, 4.5)
        sl = (slice(max(0, int(cy) - 6), int(cy) + 7), slice(max(0, int(cx) - 6), int(cx) + 7))
        img[sl] = np.maximum(
            img[sl], 1 / (1 + np.exp((np.hypot(yy[sl] - cy, xx[sl] - cx) - r) / 0.5))
        )
    d = np.asarray(cam.disparity(z, jnp.asarray(uv, jnp.float32)))  # (k, 2) (Δs, Δt)
    f = np.fft.fft2(img)
    return np.stack(
        [np.real(np.fft.ifft2(ndimage.fourier_shift(f, (dt, ds)))) for ds, dt in d]
    ).astype(np.float32)


def _exact_dlfc(cam, uv, n: int):
    """DLFC (order 3, depth terms) fitted to ``optics.project`` of an ``n × n`` point grid over
    the field at 9 depths in ``uv`` (timing only)."""
    from lffsi_jax import optics
    from lffsi_jax.calib import default_z_order, fit_dlfc

    g = np.linspace(-0.45, 0.45, n)
    w, h = cam.lattice.n_s * float(cam.object_pitch), cam.lattice.n_t * float(cam.object_pitch)
    pts = np.array([(x * w, y * h, z) for z in np.linspace(-20, 20, 9) for x in g for y in g])
    xyz, uvv = np.repeat(pts, len(uv), 0), np.tile(uv, (len(pts), 1))
    st = jax.vmap(optics.project, (None, 0, 0))(
        cam, jnp.asarray(xyz, jnp.float32), jnp.asarray(uvv, jnp.float32)
    )
    return fit_dlfc(xyz, uvv, np.asarray(st), order=3, z_order=default_z_order(3, 9))[0]


def _exact_grid(cam):
    """Rectangular lenslet grid at the camera's true microimage centres."""
    from lffsi_jax import lightfield as lf

    with jax.numpy_rank_promotion("allow"):
        centres = cam.microimage_centers()
    return lf.LensletGrid(
        "rectangular",
        (cam.height_px, cam.width_px),
        centres[0, 0],
        np.diag([float(cam.pixels_per_lenslet)] * 2),
        centres,
    )


def table1_case(tiny: bool = False):
    """(camera, calibration, settings, raw) of one Table-1 surface frame: rectangular grid of
    the true microimage centres, the DLFC fitted to ``optics.project`` (timing only), the
    calibration's default settings, a random float32 raw of 6600×4400 px (``tiny``: a 48×32
    lenslet crop, 13 views and one 16-px pass)."""
    from lffsi_jax import optics
    from lffsi_jax.calib import Calibration, view_grid
    from lffsi_jax.structure import surface_settings

    cam = optics.imperx_b6620()
    if tiny:
        cam = optics.crop(cam, 48, 32)
    uv = view_grid(2 if tiny else 5)
    cal = Calibration(_exact_grid(cam), _exact_dlfc(cam, uv, 5), {"views": uv}, "", {})
    settings = surface_settings(
        cal, **(dict(windows=(16,), overlaps=(8,), n_hypotheses=8) if tiny else {})
    )
    raw = (
        np.random.default_rng(0).uniform(0, 4095, (cam.height_px, cam.width_px)).astype(np.float32)
    )
    return cam, cal, settings, raw


def _transfers(fn) -> str:
    """Host↔device transfers of one call of ``fn``, from ``jax.transfer_guard("log")``'s
    lines on stderr: their counts."""
    import os
    import tempfile

    with tempfile.TemporaryFile(mode="w+") as f:
        saved = os.dup(2)
        os.dup2(f.fileno(), 2)
        try:
            with jax.transfer_guard("log"):
                jax.block_until_ready(fn())
        finally:
            os.dup2(saved, 2)
            os.close(saved)
        f.seek(0)
        text = f.read()
    h2d, d2h = text.count("host-to-device transfer"), text.count("device-to-host transfer")
    return f"{h2d} host-to-device and {d2h} device-to-host transfers"


def profile(tiny: bool = False) -> dict:
    """Stage table of one warm frame on the library road (module doc); returns {stage: Timing}."""
    import equinox as eqx
    from _common import bandwidth

    from lffsi_jax.lightfield import _decode
    from lffsi_jax.structure import _bundle, _frames, reconstruct_frame
    from lffsi_jax.structure._disparity import measure_disparities

    _, cal, settings, raw = table1_case(tiny)
    cfg, grid = settings.bundle, cal.grid
    key = jax.random.key(0)
    uv = jnp.asarray(settings.uv, jnp.float32)
    raw_dev = jnp.asarray(raw)
    views = _frames.frame_views(raw, cal, settings)
    ref_idx, others = _bundle.split_reference(views, settings.bundle_uv)
    uv_o = jnp.asarray(np.asarray(settings.bundle_uv, np.float32)[others])
    kw = dict(kind=grid.kind, resample=cfg.resample_s, chunk=_decode._chunk_for(grid, len(uv)))
    kw.update(kernel=settings.view_kernel, status=grid.status)

    def decode(reach):
        return _decode._views_kernel(
            raw_dev, jnp.zeros(()), None, grid.centers, uv, **kw, reach=reach
        )[0]

    def disparities(v):
        return measure_disparities(
            v[ref_idx],
            v[others],
            windows=cfg.windows,
            overlaps=cfg.overlaps,
            resample_s=cfg.resample_s,
            snr_exclusion=cfg.snr_exclusion,
            batch_size=cfg.batch_size,
            unbias=cfg.unbias,
            locate=cfg.locate,
            aspect=cfg.aspect,
        )

    def multigrid(v):
        from lffsi_jax.correlate import piv_stack

        return piv_stack(
            v[ref_idx],
            v[others],
            tuple(cfg.windows),
            tuple(cfg.overlaps),
            batch_size=cfg.batch_size,
            weighting="blackman",
            subpixel="gauss9",
            exclusion=cfg.snr_exclusion,
            unbias=cfg.unbias,
        ).displacement

    md, mg = eqx.filter_jit(disparities), eqx.filter_jit(multigrid)
    dis = md(views)
    bp = eqx.filter_jit(_bundle.bundle_points)
    reach = _decode._reach(grid, settings.view_kernel)

    def whole_gather():
        """The whole frame with the decode's gather kernel (before)."""
        saved = _decode._reach
        _decode._reach = lambda *_: None
        try:
            return reconstruct_frame(raw, cal, settings, key).xyz
        finally:
            _decode._reach = saved

    stages = {
        "host checks (shape, finite)": lambda: bool(np.all(np.isfinite(np.asarray(raw)))),
        "host → device (raw frame)": lambda: jnp.asarray(raw),
        "zero dark frame materialised (before)": lambda: jnp.broadcast_to(0.0, raw.shape),
        "decode, gather kernel (before)": lambda: decode(None),
        "decode, matrix products (after)": lambda: decode(reach),
        "multigrid correlation (3 passes)": lambda: mg(views),
        "disparities (multigrid + final pass)": lambda: md(views),
        "RANSAC + triangulation + outlier test": lambda: bp(dis, uv_o, cal.dlfc, key, cfg).xyz,
        "reconstruct_frame, gather decode (before)": whole_gather,
        "reconstruct_frame (after)": lambda: reconstruct_frame(raw, cal, settings, key).xyz,
    }
    res = measure_interleaved(*((f,) for f in stages.values()), repeat=1 if not tiny else 3)
    out = dict(zip(stages, (t for t, _ in res), strict=True))
    print(machine())
    print(f"{'stage':40s} {'wall s':>8s} {'CPU s':>8s} {'first s':>8s}")
    for name, t in out.items():
        print(f"{name:40s} {t.wall:8.3f} {t.cpu:8.3f} {t.first:8.2f}")
    dd = np.abs(np.asarray(res[3][1]) - np.asarray(res[4][1]))
    print(
        f"decode after − before: max |Δ| {dd.max():.3g} counts (of {np.abs(res[3][1]).max():.0f})"
    )
    a, b = (np.asarray(res[k][1]) for k in (-2, -1))
    print(
        f"points after − before: {np.isfinite(b).all(-1).sum()} vs {np.isfinite(a).all(-1).sum()} "
        f"valid, same validity {(np.isfinite(a) == np.isfinite(b)).all()}, "
        f"max |Δxyz| {np.nanmax(np.abs(a - b), initial=0.0):.3g} mm"
    )
    for where, frame in (("host", raw), ("device", raw_dev)):
        t = _transfers(lambda frame=frame: reconstruct_frame(frame, cal, settings, key).xyz)
        print(f"reconstruct_frame of a {where} frame: {t}")
    rate = bandwidth(1 << (24 if tiny else 28))
    n_bytes = raw.nbytes + views.size * 4
    fft_rate, flops = _fft_rate(cfg, views.shape)
    print(
        f"bounds: frame + views {n_bytes / 1e6:.0f} MB at {rate / 1e9:.1f} GB/s = "
        f"{n_bytes / rate:.3f} s; correlation {flops / 1e9:.1f} GFLOP at {fft_rate / 1e9:.1f} "
        f"GFLOP/s (batched rfft2 of the window stacks, measured) = {flops / fft_rate:.3f} s"
    )
    return out


def _fft_rate(cfg, view_shape) -> tuple[float, float]:
    """(FLOP/s of a batched 2D FFT pair of the first pass's windows, FLOPs of every pass's
    correlations: 3 FFTs of 5 n log2 n per window, all view pairs, plus the final pass)."""
    from lffsi_jax.correlate import window_grid

    k = view_shape[0] - 1
    passes = list(zip(cfg.windows, cfg.overlaps, strict=True))
    passes.append(passes[-1])  # the final pass
    flops = 0.0
    for w, o in passes:
        g = window_grid(view_shape[1:], w, o)
        n = int(np.prod(g.window))
        flops += k * g.n_windows * 3 * 5 * n * np.log2(n)
    g = window_grid(view_shape[1:], cfg.windows[0], cfg.overlaps[0])
    x = jnp.ones((g.n_windows * 8, *g.window), jnp.float32)
    f = jax.jit(lambda a: jnp.fft.irfft2(jnp.fft.rfft2(a) * 1.0001, s=a.shape[-2:]))
    t, _ = measure(f, x, repeat=3)
    n = int(np.prod(g.window))
    return 2 * x.shape[0] * 5 * n * np.log2(n) / t.wall, flops


def main(argv=None):
    ap = argparse.ArgumentParser()
    ap.add_argument(
        "--small", action="store_true", help="a 160×120-lenslet crop instead of the full 470×313"
    )
    ap.add_argument("--icgn", action="store_true", help="also time the IC-GN option")
    ap.add_argument("--profile", action="store_true", help="stage table of gpu.py's frame")
    ap.add_argument("--tiny", action="store_true", help="with --profile: a tiny crop (seconds)")
    args = ap.parse_args(argv)
    if args.profile:
        profile(args.tiny)
        return
    from lffsi_jax import lightfield as lf
    from lffsi_jax import optics
    from lffsi_jax.calib import view_grid
    from lffsi_jax.structure import BundleConfig, fit_smooth_surface, reconstruct

    print(machine())
    cam = optics.imperx_b6620()
    if args.small:
        cam = optics.crop(cam, 160, 120)
    uv = view_grid(5)
    rng = np.random.default_rng(0)
    views = jnp.asarray(_speckle_views(cam, uv, 10.0, rng))
    dlfc, grid = _exact_dlfc(cam, uv, 7), _exact_grid(cam)  # the exact model (timing only)
    raw = jnp.asarray(rng.uniform(0, 4095, (cam.height_px, cam.width_px)).astype(np.float32))
    uv_j = jnp.asarray(uv, jnp.float32)

    def timed(fn, repeat=2):
        """(compile s, median warm s, result) through the one timing helper."""
        t, out = measure(fn, repeat=repeat)
        return t.first - t.wall, t.wall, out

    c_dec, t_dec, _ = timed(lambda: lf.perspective_views(raw, grid, uv_j)[0])
    print(
        f"sizes: raw {cam.width_px}×{cam.height_px}, {len(uv)} views of "
        f"{cam.lattice.n_s}×{cam.lattice.n_t}, windows 32/16/16 overlaps 16/8/8"
    )
    print(f"decode raw → 81 views:         {t_dec:8.2f} s   (compile {c_dec:.1f} s)")
    total = {"plain": t_dec}
    for name in ["plain"] + (["icgn"] if args.icgn else []):
        cfg = BundleConfig(
            windows=(32, 16, 16), overlaps=(16, 8, 8), icgn=name == "icgn", batch_size=8
        )
        c, t, pc = timed(
            lambda cfg=cfg: reconstruct(views, uv, dlfc, jax.random.key(0), cfg), repeat=1
        )
        v = np.asarray(pc.valid)
        err = np.asarray(pc.xyz)[v, 2] - 10.0
        print(
            f"bundling ({name:5s}):              {t:8.2f} s   (compile {c:.1f} "
            f"s); {v.sum()}/{v.size} valid points, z error mean "
            f"{err.mean():+.3f} mm std {err.std():.3f} mm"
        )
        xyz = jnp.where(pc.valid[:, None], pc.xyz, jnp.nan)
        cs, ts, _ = timed(
            lambda xyz=xyz, pc=pc: fit_smooth_surface(
                xyz, jnp.where(pc.valid, pc.confidence + 1e-3, 0.0), (32, 32), jnp.asarray(1.0)
            ),
            repeat=1,
        )
        print(f"surface fit 32×32 ({name:5s}):     {ts:8.2f} s   (compile {cs:.1f} s)")
        total[name] = t_dec + t + ts
        print(f"end to end ({name:5s}):            {total[name]:8.2f} s per frame")


if __name__ == "__main__":
    main()
