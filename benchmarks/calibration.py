"""Calibration benchmarks: light-field decoding (this section); DLFC fit and triangulation
sections are added as further ``bench_*`` functions run by ``main()``.

    python benchmarks/calibration.py [--small]

Decoding: a full 6600×4400 (29 MP) Imperx-B6620 raw frame into 81 perspective views (u, v ∈ −4…4
px, sub-pixel lenslet centres, bilinear) in one jitted call, against the straightforward SciPy
implementation (``scipy.ndimage.map_coordinates`` order 1, one call per view) on the same data.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import machine, measure  # both sides timed the same way


def bench_decoding(small: bool = False) -> dict:
    from lffsi_jax import lightfield as lf
    from lffsi_jax import optics

    cam = optics.imperx_b6620("rectangular")
    if small:
        cam = optics.crop(cam, 120, 80)
    h, w = cam.height_px, cam.width_px
    rng = np.random.default_rng(0)
    raw = rng.uniform(0, 4095, (h, w)).astype(np.float32)
    with jax.numpy_rank_promotion("allow"):
        centres = cam.microimage_centers()
    grid = lf.LensletGrid(
        "rectangular", (h, w), centres[0, 0], np.diag([float(cam.pixels_per_lenslet)] * 2), centres
    )
    r = np.arange(-4, 5, dtype=np.float32)
    vv, uu = np.meshgrid(r, r, indexing="ij")
    uv = np.stack([uu.ravel(), vv.ravel()], -1) + np.float32(0.25)  # sub-pixel angular coordinates
    raw_j, uv_j = jnp.asarray(raw), jnp.asarray(uv)

    t_ours, views = measure(lambda: lf.perspective_views(raw_j, grid, uv_j)[0])
    first, ours = t_ours.first, t_ours.wall
    c_np = np.asarray(centres)
    t_peer, ref = measure(lambda: lf.views_numpy_reference(raw, c_np, uv))
    peer = t_peer.wall
    err = float(np.max(np.abs(np.asarray(views) - ref)))
    mp = h * w / 1e6
    samples = uv.shape[0] * grid.n_s * grid.n_t
    res = dict(
        size=f"{w}×{h} ({mp:.1f} MP) → {uv.shape[0]} views of {grid.n_s}×{grid.n_t}",
        compile_s=first - ours,
        ours_s=ours,
        peer_s=peer,
        ours_mp_s=mp / ours,
        peer_mp_s=mp / peer,
        ratio=peer / ours,
        samples_per_s=samples / ours,
        max_abs_diff=err,
    )
    print(f"[decoding] {res['size']}")
    print(
        f"  ours (jitted, one call): {ours * 1e3:8.1f} ms  {res['ours_mp_s']:8.1f} raw MP/s  "
        f"{res['samples_per_s'] / 1e6:.1f} M samples/s   (compile {res['compile_s']:.2f} s)"
    )
    print(
        f"  SciPy map_coordinates per view: {peer * 1e3:8.1f} ms  {res['peer_mp_s']:8.1f} raw MP/s"
    )
    print(
        f"  ratio SciPy/ours: {res['ratio']:.1f}×   max |ours − SciPy| = "
        f"{err:.2e} (raw counts ≤ 4095)"
    )
    # bound: each sample reads 4 pixels and writes 1 float32 (~20 B) → memory-bandwidth bound
    print(f"  traffic ≈ {samples * 20 / ours / 1e9:.2f} GB/s of gathered data")
    return res


def _dlfc_case(small: bool):
    """Exact ray-model correspondences of a Table-1 camera (full 470×313 array unless small)."""
    from lffsi_jax import optics
    from lffsi_jax.calib import view_grid

    cam = optics.imperx_b6620() if not small else optics.crop(optics.imperx_b6620(), 120, 80)
    half_x = 0.45 * cam.lattice.n_s * float(cam.object_pitch)
    half_y = 0.45 * cam.lattice.n_t * float(cam.object_pitch)
    uv = view_grid(5)
    g = np.stack(
        np.meshgrid(np.linspace(-half_x, half_x, 25), np.linspace(-half_y, half_y, 17)), -1
    ).reshape(-1, 2)
    pts = np.concatenate(
        [np.concatenate([g, np.full((len(g), 1), z)], 1) for z in np.linspace(-20, 20, 9)]
    )
    xyz, uvs = np.repeat(pts, len(uv), 0), np.tile(uv, (len(pts), 1))
    st = np.asarray(
        jax.vmap(optics.project, (None, 0, 0))(
            cam, jnp.asarray(xyz, jnp.float32), jnp.asarray(uvs, jnp.float32)
        )
    )
    return cam, uv, xyz, uvs, st


def bench_dlfc_fit(small: bool = False, case=None) -> dict:
    """DLFC fit (order 3 and 4, float64 SVD in JAX) vs NumPy:
    ``np.linalg.lstsq`` on the same design matrix."""
    from lffsi_jax.calib import exponents, fit_dlfc

    _, _, xyz, uvs, st = case or _dlfc_case(small)
    res = {}
    for order in (3, 4):
        t_ours, _ = measure(lambda o=order: fit_dlfc(xyz, uvs, st, order=o)[0].coeffs)
        first, ours = t_ours.first, t_ours.wall

        def peer(o=order):
            p = np.concatenate([xyz, uvs], 1)
            lo, hi = p.min(0), p.max(0)
            q = (p - 0.5 * (lo + hi)) / (0.5 * (hi - lo))
            a = np.prod(q[:, None, :] ** exponents(o)[None], axis=2)
            return np.linalg.lstsq(a, st, rcond=None)[0]

        t_peer = measure(peer)[0].wall
        res[order] = (first, ours, t_peer)
        print(
            f"[dlfc fit] order {order}, {len(xyz)} correspondences, {exponents(order).shape[0]} "
            f"terms: ours {ours * 1e3:.1f} ms (first call incl. compile {first:.2f} s), NumPy "
            f"lstsq {t_peer * 1e3:.1f} ms, ratio NumPy/ours {t_peer / ours:.2f}×"
        )
    return res


def bench_triangulation(small: bool = False, case=None) -> dict:
    """Points per second: one jitted vmapped call vs scipy.optimize.least_squares per point."""
    from scipy.optimize import least_squares

    from lffsi_jax.calib import dlfc_map, fit_dlfc, triangulate

    _, uv, xyz, uvs, st = case or _dlfc_case(small)
    model, _ = fit_dlfc(xyz, uvs, st, order=4)
    n = 2000 if small else 20000
    rng = np.random.default_rng(0)
    lo, hi = xyz.min(0), xyz.max(0)
    pts = rng.uniform(lo * 0.9, hi * 0.9, (n, 3))
    pts[:, 2] = np.where(np.abs(pts[:, 2]) < 2, 2.0, pts[:, 2])
    obs = np.asarray(dlfc_map(model, pts[:, None, :], uv[None])) + rng.normal(
        0, 0.02, (n, len(uv), 2)
    )
    obs_j = jnp.asarray(obs, jnp.float32)
    t_ours, out = measure(lambda: triangulate(model, obs_j, uv))
    first, ours = t_ours.first, t_ours.wall
    err_ours = np.sqrt(np.mean((np.asarray(out.xyz) - pts) ** 2, axis=0))

    e = model.exponents
    c, cen, half = (
        np.asarray(a, np.float64) for a in (model.coeffs, model.center, model.half_range)
    )

    def resid(p, s):  # straightforward NumPy DLFC evaluation in all views
        q = (np.concatenate([np.broadcast_to(p, (len(uv), 3)), uv], 1) - cen) / half
        return (np.prod(q[:, None, :] ** e[None], axis=2) @ c - s).ravel()

    m = 100 if small else 200
    timing, sol = measure(
        lambda: [
            least_squares(resid, np.zeros(3) + cen[:3], args=(obs[i],), method="lm").x
            for i in range(m)
        ]
    )
    t_peer = timing.wall / m
    err_peer = np.sqrt(np.mean((np.array(sol) - pts[:m]) ** 2, axis=0))
    rate, rate_peer = n / ours, 1 / t_peer
    print(
        f"[triangulation] {n} points × {len(uv)} views, DLFC order 4, 0.02-lenslet "
        f"noise: ours {ours * 1e3:.1f} ms = {rate:,.0f} points/s (first call incl. "
        f"compile {first:.2f} s, {float(jnp.mean(out.converged)):.1%} converged); SciPy "
        f"least_squares per point {t_peer * 1e3:.2f} ms = {rate_peer:,.0f} points/s "
        f"(timed on {m}); ratio {rate / rate_peer:,.0f}×"
    )
    print(f"  rms error x,y,z: ours {err_ours} mm, SciPy {err_peer} mm")
    return {"n": n, "ours_s": ours, "first_s": first, "rate": rate, "peer_rate": rate_peer}


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument(
        "--small", action="store_true", help="a 120×80-lenslet crop instead of the full frame"
    )
    args = ap.parse_args(argv)
    print(machine())
    bench_decoding(args.small)
    case = _dlfc_case(args.small)
    bench_dlfc_fit(args.small, case)
    bench_triangulation(args.small, case)


if __name__ == "__main__":
    main()
