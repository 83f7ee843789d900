"""Cost of the synth realism options: the renderers with each camera imperfection against the
perfect camera (what a user renders without them), and the sensor readout with the fixed
pattern against the plain readout — same process, same data, same timing method.

    python benchmarks/realism.py [--small]
"""

from __future__ import annotations

import argparse

import jax
import jax.numpy as jnp
import numpy as np
from _common import machine, measure, report

from lffsi_jax import optics as o
from lffsi_jax import synth


def cameras(base: o.Camera) -> dict[str, o.Camera]:
    lat = base.lattice
    rng = np.random.default_rng(0)
    jit = 0.03 * float(lat.pitch) * rng.standard_normal((lat.n_t, lat.n_s, 2))
    tr = np.where(rng.uniform(size=(lat.n_t, lat.n_s)) < 0.01, 0.0, 1.0)

    def lattice(**kw):
        return o.Lattice(lat.kind, lat.n_s, lat.n_t, lat.pitch, lat.rotation, lat.offset, **kw)

    return {
        "distortion": base.replace(distortion=(1e-4, -1e-7)),
        "cos4": base.replace(natural_vignetting=True),
        "transmission": base.replace(lattice=lattice(transmission=tr)),
        "jitter": base.replace(lattice=lattice(jitter=jit)),
        "all": base.replace(
            distortion=(1e-4, -1e-7),
            natural_vignetting=True,
            lattice=lattice(jitter=jit, transmission=tr),
        ),
    }


def bench_render(base: o.Camera, spp: int, n_particles: int, rays: int) -> None:
    key = jax.random.key(0)
    white = synth.Plate(0.0, synth.UniformTexture())
    rng = np.random.default_rng(1)
    half = np.array([base.width_px, base.height_px]) * float(base.pixel_pitch)
    pts = jnp.asarray(
        np.column_stack(
            [
                rng.uniform(-half[0], half[0], n_particles),
                rng.uniform(-half[1], half[1], n_particles),
                rng.uniform(-8, 8, n_particles),
            ]
        ),
        jnp.float32,
    )
    ones = jnp.ones(n_particles)

    def surface(cam):
        return o.render_surface(cam, white, key, samples_per_pixel=spp)

    def particles(cam):
        return o.render_particles(cam, pts, ones, key, rays_per_particle=rays)

    t_s, _ = measure(surface, base, warmup=1, repeat=3)
    t_p, _ = measure(particles, base, warmup=1, repeat=3)
    px = base.width_px * base.height_px * spp
    print(
        f"perfect camera {base.width_px}×{base.height_px} px: white {px / t_s.wall / 1e6:.2f} M "
        f"samples/s, particles {n_particles * rays / t_p.wall / 1e6:.2f} M rays/s"
    )
    for name, cam in cameras(base).items():
        t, _ = measure(surface, cam, warmup=1, repeat=3)
        report(f"render_surface white, {name}", t, t_s, peer_name="perfect camera")
        t, _ = measure(particles, cam, warmup=1, repeat=3)
        report(f"render_particles, {name}", t, t_p, peer_name="perfect camera")


def bench_readout(shape: tuple[int, int]) -> None:
    img = np.full(shape, 1500.0)
    pat = synth.sensor_pattern(
        shape, 0, prnu=0.01, dsnu=1.0, column=1.0, row=1.0, hot_fraction=1e-3, dead_fraction=1e-3
    )
    t_plain, _ = measure(lambda: synth.sensor_readout(img, np.random.default_rng(0)), repeat=3)
    t_pat, _ = measure(
        lambda: synth.sensor_readout(
            img, np.random.default_rng(0), gain=1.5, saturation=3000, pattern=pat
        ),
        repeat=3,
    )
    t_draw, _ = measure(
        lambda: synth.sensor_pattern(
            shape,
            0,
            prnu=0.01,
            dsnu=1.0,
            column=1.0,
            row=1.0,
            hot_fraction=1e-3,
            dead_fraction=1e-3,
        ),
        repeat=3,
    )
    report(
        f"sensor_readout {shape[1]}×{shape[0]} with gain, saturation and pattern",
        t_pat,
        t_plain,
        peer_name="plain readout",
    )
    report(f"sensor_pattern draw {shape[1]}×{shape[0]}", t_draw, t_plain, peer_name="plain readout")


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--small", action="store_true")
    args = ap.parse_args()
    print(machine())
    full = o.imperx_b6620()
    base = o.crop(full, 24, 16) if args.small else o.crop(full, 96, 64)
    bench_render(base, 16, 200 if args.small else 2000, 64)
    bench_readout((base.height_px, base.width_px))
    print(machine())


if __name__ == "__main__":
    main()
