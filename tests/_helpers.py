"""Shared test fixtures that are not pytest fixtures: small analytic scene objects, the lattice
model grid of a camera and a rendered hexagonal speckle plate."""

from __future__ import annotations

from functools import cache, partial

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from lffsi_jax.calib import view_grid
from lffsi_jax.lightfield import LensletGrid, perspective_views
from lffsi_jax.optics import crop, imperx_b6620, phantom_veo4k, render_surface
from lffsi_jax.synth import Plate, SpeckleTexture


class Blob(eqx.Module):
    """Gaussian spot texture (radiance 1 at the centre), mm."""

    centre: jax.Array
    sigma: float

    def __call__(self, xi):
        d = xi - jnp.reshape(self.centre, (1,) * (xi.ndim - 1) + (2,))
        return jnp.exp(-0.5 * jnp.sum(d * d, axis=-1) / self.sigma**2)


def model_grid(cam) -> LensletGrid:
    """The lattice-model lenslet grid of ``cam`` (``fit_grid``'s result on an ideal white image)."""
    c = np.asarray(cam.microimage_centers(), np.float64)
    e_s = c[0, 1] - c[0, 0]
    hexagonal = cam.lattice.kind == "hexagonal"
    e_t = c[1, 0] - c[0, 0] - (0.5 * e_s if hexagonal else 0.0)  # rows 0 / 1 sit at s − ¼ / s + ¼
    origin = c[0, 0] + (0.25 * e_s if hexagonal else 0.0)
    return LensletGrid(
        cam.lattice.kind, (cam.height_px, cam.width_px), origin, np.stack([e_s, e_t]), c
    )


def hex_camera(n_s: int, n_t: int):
    """A Phantom-like hexagonal camera with 11.5 px per lenslet, ``n_s × n_t`` lenslets."""
    cam = phantom_veo4k(-0.5)
    return crop(
        cam.replace(pixel_pitch=cam.lattice.pitch * cam.microimage_scale * cam.relay / 11.5),
        n_s,
        n_t,
    )


def hex_plate(z0: float, key, rays: int, *, lenslets=(32, 48), seed: int = 1, radius=4.6):
    """A 0° speckle plate (dots of 5–9 microlenses, fill 0.6) at ``z0`` mm seen by
    ``hex_camera(*lenslets)``: ``rays`` rays per px (``key``), Poisson noise at 2000 counts plus
    2 counts read noise (NumPy ``seed``), decoded into Gaussian views (|uv| ≤ ``radius`` px, 69
    at 4.6). Returns (camera, its ``model_grid``, views as ``perspective_views`` gives them)."""
    cam = hex_camera(*lenslets)
    grid = model_grid(cam)
    ml = float(cam.object_pitch)
    tex = SpeckleTexture(5 * ml, 9 * ml, fill=0.6, seed=11)
    with jax.numpy_rank_promotion("allow"):
        img = 2000.0 * render_surface(cam, Plate(z0, tex), key, samples_per_pixel=rays)
    rng = np.random.default_rng(seed)
    raw = rng.poisson(np.asarray(img)).astype(np.float32)
    raw = raw + rng.normal(0, 2.0, raw.shape).astype(np.float32)
    return cam, grid, perspective_views(raw, grid, view_grid(radius), kernel="gaussian")[0]


# `lffsi flow` flags of the tiny two-frame CLI cases (3.2 × 3.2 × 2.4 mm at 0.1 mm, 16³ windows)
FLOW_ARGS = [
    "--volume",
    "-1.6",
    "1.6",
    "-1.6",
    "1.6",
    "-1.2",
    "1.2",
    "--voxel",
    "0.1",
    "--windows",
    "16",
    "--overlaps",
    "8",
    "--iterations",
    "4",
    "--quiet",
]


# the particle-fit scene of test_track_fit / test_track_cover: a 32² crop of the Table-1 camera
# (0.154 mm lenslets in object space: views span ±2.5 mm), 25 views, six particles ≥ 4 lenslets
# apart laterally over ±2.8 mm in depth
TRACK_CAM = crop(imperx_b6620(), 32, 32)
_U = np.arange(-4.0, 5.0, 2.0, dtype=np.float32)
TRACK_UV = np.stack(np.meshgrid(_U, _U, indexing="xy"), -1).reshape(-1, 2)
TRACK_XYZ = np.array(
    [
        [-1.213, -0.587, -2.468],
        [0.041, -0.622, 1.037],
        [1.187, -0.574, 2.812],
        [-1.226, 0.618, 0.429],
        [0.033, 0.652, -1.276],
        [1.219, 0.583, -0.161],
    ],
    np.float32,
)
TRACK_INTENSITY = np.array([2.0, 1.5, 2.5, 1.8, 2.2, 3.0], np.float32)


def capture_calibrate_files(monkeypatch) -> dict:
    """Replace ``pipeline.calibrate_files`` (what ``lffsi calibrate`` calls) by a stub whose
    keyword arguments land in the returned dict; the stub's result prints "ok"."""
    import lffsi_jax.pipeline as pipeline

    seen = {}

    class _Result:
        def summary(self):
            return "ok"

    def fake(*args, **kw):
        seen.update(kw)
        return _Result()

    monkeypatch.setattr(pipeline, "calibrate_files", fake)
    return seen


# ``measure_disparities``' final-pass defaults (``structure._disparity._final_pass`` keywords)
FINAL_PASS = dict(
    order=3,
    weighting="blackman",
    subpixel="gauss9",
    exclusion=4,
    unbias=True,
    mask_outside=True,
    min_inside=0.5,
)


@cache
def final_pass(shape: tuple, window, overlap, predictor: str):
    """``structure._disparity._final_pass`` with ``measure_disparities``' defaults on the window
    grid ``window_grid(shape, window, overlap)``, jitted once per grid and predictor mode."""
    from lffsi_jax.correlate import window_grid
    from lffsi_jax.structure._disparity import _final_pass

    return jax.jit(
        partial(
            _final_pass,
            grid=window_grid(shape, window, overlap),
            predictor=predictor,
            **FINAL_PASS,
        )
    )
