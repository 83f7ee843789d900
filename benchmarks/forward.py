"""Forward-model throughput: rays traced per second (particle rendering) and pixel samples per
second (surface rendering), ours (JAX, jitted, vmapped, chunked) vs a plain NumPy implementation
of the same ray trace (benchmarks/numpy_trace.py) in the same process. Both sides are timed by
``_common.measure_interleaved`` (one warm-up each, then ours and NumPy alternately, median of 3
warm runs each).

    python benchmarks/forward.py [--small] [--large]   (--large: also the 3298×2190 surface)
"""

from __future__ import annotations

import argparse

import jax
import jax.numpy as jnp
import numpy as np
from _common import machine, measure_interleaved, report
from numpy_trace import render_plate_numpy, trace_points

from lffsi_jax import optics as o
from lffsi_jax import synth


def numpy_render(cam, pts, ap):
    """NumPy peer: trace + bilinear splat with np.add.at."""
    px, py, ok = trace_points(
        pts,
        ap,
        F=float(cam.main_focal),
        M=float(cam.magnification),
        D=float(cam.aperture),
        pitch=float(cam.lattice.pitch),
        f_ml=float(cam.mla_focal),
        pixel=float(cam.pixel_pitch),
        width=cam.width_px,
        height=cam.height_px,
        kind=cam.lattice.kind,
        n_s=cam.lattice.n_s,
        n_t=cam.lattice.n_t,
        offset=np.asarray(cam.lattice.offset),
        sensor_offset=np.asarray(cam.sensor_offset),
    )
    img = np.zeros((cam.height_px, cam.width_px))
    x0, y0 = np.floor(px[ok]).astype(int), np.floor(py[ok]).astype(int)
    fx, fy = px[ok] - x0, py[ok] - y0
    w = 1.0 / ap.shape[1]
    for dx, dy, wt in (
        (0, 0, (1 - fx) * (1 - fy)),
        (1, 0, fx * (1 - fy)),
        (0, 1, (1 - fx) * fy),
        (1, 1, fx * fy),
    ):
        xi, yi = x0 + dx, y0 + dy
        m = (xi >= 0) & (xi < cam.width_px) & (yi >= 0) & (yi < cam.height_px)
        np.add.at(img, (yi[m], xi[m]), w * wt[m])
    return img


def bench_particles(cam, n, rays):
    key = jax.random.key(0)
    rng = np.random.default_rng(0)
    half = np.array([cam.width_px, cam.height_px]) * float(cam.pixel_pitch) / 2 / 0.5
    pts = np.column_stack(
        [
            rng.uniform(-half[0], half[0], n),
            rng.uniform(-half[1], half[1], n),
            rng.uniform(-12, 12, n),
        ]
    )
    pj = jnp.asarray(pts, jnp.float32)
    fn = lambda: o.render_particles(cam, pj, jnp.ones(n), key, rays_per_particle=rays, chunk=1024)  # noqa: E731
    ap = np.asarray(
        jax.vmap(lambda k: o.disc_samples(k, rays, 0.5 * cam.aperture))(jax.random.split(key, n))
    )
    (ours, _), (peer, _) = measure_interleaved((fn,), (numpy_render, cam, pts, ap))
    total = n * rays
    report(
        f"particles {cam.width_px}×{cam.height_px}, {n} particles × {rays} rays",
        ours,
        peer,
        peer_name="NumPy",
        unit_count=total,
        unit="rays",
    )
    return total / ours.wall, total / peer.wall


def bench_surface(cam, spp):
    """Tilted dot-grid plate; the NumPy peer traces the same pixel rays in closed form."""
    key = jax.random.key(0)
    tex = synth.DotGridTexture(1.0, 0.45)
    plate = synth.Plate(10.0, tex, tilt_deg=15.0)
    fn = lambda: o.render_surface(cam, plate, key, samples_per_pixel=spp)  # noqa: E731

    def np_tex(xi, eta):
        d2 = (xi - np.rint(xi)) ** 2 + (eta - np.rint(eta)) ** 2
        return 0.05 + 0.95 / (1 + np.exp(-(0.225 - np.sqrt(d2 + 1e-12)) / 0.01))

    samples = np.asarray(o.quasi_random(spp, 5))

    def peer():
        return render_plate_numpy(
            samples,
            F=float(cam.main_focal),
            M=float(cam.magnification),
            D=float(cam.aperture),
            pitch=float(cam.lattice.pitch),
            f_ml=float(cam.mla_focal),
            pixel=float(cam.pixel_pitch),
            width=cam.width_px,
            height=cam.height_px,
            n_s=cam.lattice.n_s,
            n_t=cam.lattice.n_t,
            z0=10.0,
            tilt=np.radians(15.0),
            texture=np_tex,
            offset=np.asarray(cam.lattice.offset),
            sensor_offset=np.asarray(cam.sensor_offset),
        )

    (ours_t, ours), (peer_t, ref) = measure_interleaved((fn,), (peer,))
    total = cam.width_px * cam.height_px * spp
    agree = np.corrcoef(np.asarray(ours).ravel(), ref.ravel())[0, 1]
    report(
        f"surface {cam.width_px}×{cam.height_px} px × {spp} samples",
        ours_t,
        peer_t,
        peer_name="NumPy",
        unit_count=total,
        unit="samples",
    )
    print(f"(images agree: r = {agree:.3f}; ours jitters samples per pixel)")
    return total / ours_t.wall


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--small", action="store_true")
    ap.add_argument(
        "--large", action="store_true", help="also the 3298×2190 surface (NumPy: minutes per run)"
    )
    args = ap.parse_args()
    print(machine())
    full = o.imperx_b6620()
    small, big = o.crop(full, 64, 48), o.crop(full, 235, 156)
    for cam, n, rays in [(small, 2000, 64)] + ([] if args.small else [(big, 20000, 128)]):
        bench_particles(cam, n, rays)
    for cam in [small] + ([big] if args.large else []):
        bench_surface(cam, 16)


if __name__ == "__main__":
    main()
