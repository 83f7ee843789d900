"""Analytic optics of the plenoptic camera: focus, defocus blur, disparity vs the thin-lens
relation (paper Eq. 2–3), layers, cropping, and an independent NumPy trace."""

import sys
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.ndimage import map_coordinates

from lffsi_jax import optics as o

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))
from numpy_trace import trace_points

LATTICES = ["rectangular", "hexagonal"]


def small_camera(kind):
    return o.crop(o.imperx_b6620(kind), 40, 30)


def lit_lenslets(cam, point, key, n_rays):
    """Lenslets (index, centre in mm) whose microimages receive rays from ``point``: each sensor
    hit is attributed to the nearest microimage centre."""
    ap = o.disc_samples(key, n_rays, 0.5 * cam.aperture, "random")
    rays = jax.vmap(o.ray_through, (None, None, 0))(cam, point, ap)
    px, ok = jax.vmap(o.trace, (None, 0))(cam, rays)
    xs = cam.pixel_to_sensor(px[np.asarray(ok)])
    idx, centre, _ = cam.lattice.nearest(xs / cam.microimage_scale)
    return (
        np.unique(np.asarray(idx), axis=0),
        np.unique(np.asarray(centre), axis=0),
        float(np.mean(ok)),
    )


@pytest.mark.parametrize("kind", LATTICES)
def test_focal_plane_point_lands_under_one_lenslet(kind, key):
    cam = small_camera(kind)
    centre = (
        cam.lattice.position(17, 12) / cam.magnification
    )  # object point imaged on lenslet (17, 12)
    pt = jnp.array([centre[0], centre[1], 0.0])
    idx, _, frac = lit_lenslets(cam, pt, key, 2048)
    assert idx.tolist() == [[17, 12]]
    assert frac == 1.0  # every ray reaches the sensor
    img = o.render_particles(cam, pt[None], jnp.ones(1), key, rays_per_particle=512)
    np.testing.assert_allclose(float(img.sum()), 1.0, rtol=1e-5)  # the splat conserves the energy


@pytest.mark.parametrize("kind", LATTICES)
@pytest.mark.parametrize("z", [-15.0, 10.0])
def test_defocused_point_spreads_over_predicted_lenslets(kind, z, key):
    cam = small_camera(kind)
    _, centres, _ = lit_lenslets(cam, jnp.array([0.0, 0.0, z]), key, 8192)
    s_img = 1 / (1 / cam.main_focal - 1 / cam.reduced_depth(z))
    blur = float(
        cam.aperture * jnp.abs(1 - cam.image_distance / s_img)
    )  # blur-spot diameter at the MLA
    predicted = np.pi * blur**2 / 4 / float(cam.lattice.cell_area())
    # lenslets touched by a disc of diameter b:
    # between the area count and the area count of a disc one pitch wider
    wider = np.pi * (blur + float(cam.lattice.pitch)) ** 2 / 4 / float(cam.lattice.cell_area())
    assert 0.8 * predicted <= len(centres) <= 1.1 * wider
    extent = np.ptp(centres[:, 0])
    assert abs(extent - blur) <= 1.2 * float(cam.lattice.pitch)


def perspective_centroid(cam, img, uv):
    """Centroid (mm, MLA plane) of a point in perspective view ``uv`` (bilinear pixel sampling at
    the true microimage centres + uv)."""
    mc = np.asarray(cam.microimage_centers()).reshape(-1, 2)
    pos = mc + np.asarray(uv)[None]
    vals = map_coordinates(np.asarray(img), [pos[:, 1], pos[:, 0]], order=1)
    centres = np.asarray(cam.lattice.centers()).reshape(-1, 2)
    return (vals[:, None] * centres).sum(0) / vals.sum()


@pytest.mark.parametrize("kind", LATTICES)
@pytest.mark.parametrize("z", [-12.0, 8.0])
def test_perspective_disparity_matches_thin_lens(kind, z, key, rng):
    # A point's image in one perspective view spans about one lenslet, so a single centroid is
    # locked to the lenslet grid; averaging over points at random sub-lenslet positions removes it.
    cam = small_camera(kind)
    uvs = [(4.0, 0.0), (-4.0, 0.0), (0.0, 4.0), (3.0, 3.0)]
    ratios = []
    for i, off in enumerate(rng.uniform(-0.08, 0.08, (6, 2))):
        pt = jnp.array([[off[0], off[1], z]])
        img = o.render_particles(
            cam,
            pt,
            jnp.ones(1),
            jax.random.fold_in(key, i),
            rays_per_particle=100000,
            diameter_mm=0.3,
        )
        ref = perspective_centroid(cam, img, (0.0, 0.0))
        for uv in uvs:
            d = (perspective_centroid(cam, img, uv) - ref) / float(cam.lattice.pitch)
            expect = np.asarray(cam.disparity(z, jnp.asarray(uv)))
            ratios.append(d[np.abs(expect) > 0.5] / expect[np.abs(expect) > 0.5])
    ratios = np.concatenate(ratios)
    np.testing.assert_allclose(ratios.mean(), 1.0, atol=0.02)  # the 2 %


def test_project_matches_thin_lens_disparity():
    cam = small_camera("rectangular")
    for z in (-20.0, -5.0, 5.0, 20.0):
        p = jnp.array([0.3, 0.2, z])
        d = o.project(cam, p, jnp.array([5.0, -3.0])) - o.project(cam, p, jnp.zeros(2))
        np.testing.assert_allclose(
            d, cam.disparity(z, jnp.array([5.0, -3.0])), rtol=1e-4, atol=1e-5
        )
        # Eq. 2 inverted gives the depth back
        b = cam.baseline(jnp.array([5.0, -3.0]))
        np.testing.assert_allclose(cam.depth_from_disparity(d[0], b[0]), z, rtol=1e-3, atol=2e-3)


@pytest.mark.parametrize("kind", LATTICES)
def test_trace_matches_independent_numpy_trace(kind, rng):
    cam = small_camera(kind)
    pts = np.column_stack(
        [rng.uniform(-2, 2, 50), rng.uniform(-1.5, 1.5, 50), rng.uniform(-20, 20, 50)]
    )
    ap = rng.uniform(-0.35, 0.35, (50, 16, 2)) * float(cam.aperture)
    rays = jax.vmap(jax.vmap(o.ray_through, (None, None, 0)), (None, 0, 0))(
        cam, jnp.asarray(pts, jnp.float32), jnp.asarray(ap, jnp.float32)
    )
    px, ok = jax.vmap(jax.vmap(o.trace, (None, 0)), (None, 0))(cam, rays)
    rx, ry, rok = trace_points(
        pts,
        ap,
        F=85.0,
        M=-0.5,
        D=float(cam.aperture),
        pitch=0.077,
        f_ml=0.308,
        pixel=0.0055,
        width=cam.width_px,
        height=cam.height_px,
        kind=kind,
        n_s=40,
        n_t=30,
        offset=np.asarray(cam.lattice.offset),
        sensor_offset=np.asarray(cam.sensor_offset),
    )
    both = np.asarray(ok) & rok
    assert (
        np.asarray(ok) == rok
    ).mean() > 0.99  # differ only for rays within float error of a lenslet edge
    np.testing.assert_allclose(np.asarray(px)[..., 0][both], rx[both], atol=2e-3)
    np.testing.assert_allclose(np.asarray(px)[..., 1][both], ry[both], atol=2e-3)


def test_microimage_centres_scaled_from_lenslet_centres():
    cam = small_camera("rectangular")
    mc = cam.pixel_to_sensor(cam.microimage_centers())
    ratio = np.asarray(mc[-1, -1] / cam.lattice.centers()[-1, -1])
    np.testing.assert_allclose(ratio, float((127.5 + 0.308) / 127.5), rtol=1e-6)
    # a focused point's microimage is centred on its microimage centre, not under its lenslet
    pt = jnp.array([[*(cam.lattice.position(39, 29) / cam.magnification), 0.0]])
    img = np.asarray(
        o.render_particles(cam, pt, jnp.ones(1), jax.random.key(1), rays_per_particle=4096)
    )
    rows, cols = np.indices(img.shape)
    centroid = np.array([(img * cols).sum(), (img * rows).sum()]) / img.sum()
    np.testing.assert_allclose(centroid, np.asarray(cam.microimage_centers()[29, 39]), atol=0.05)


def test_water_layer_reduces_apparent_depth():
    # a window + water: paraxially the disparity of world depth z equals that of z/n in air
    air = small_camera("rectangular")
    wet = o.Camera(
        85.0,
        -0.5,
        air.lattice,
        0.308,
        0.0055,
        air.width_px,
        air.height_px,
        layers=[(5.0, 1.52)],
        gap=60.0,
        n_object=1.333,
    )
    uv = jnp.array([5.0, 0.0])
    for z in (-10.0, 10.0):
        np.testing.assert_allclose(
            o.project(wet, jnp.array([0.0, 0.0, z]), uv) - o.project(wet, jnp.zeros(3), uv),
            air.disparity(z / 1.333, uv),
            rtol=1e-3,
            atol=1e-5,
        )
    # lateral magnification at the focal plane is unchanged
    np.testing.assert_allclose(
        o.project(wet, jnp.array([1.0, 0.0, 0.0]), uv)[0] - o.project(wet, jnp.zeros(3), uv)[0],
        -0.5 / 0.077,
        rtol=1e-4,
    )


@pytest.mark.parametrize("kind", LATTICES)
def test_crop_keeps_the_same_physical_lenslets(kind):
    full = o.imperx_b6620(kind)
    sub = o.crop(full, 10, 8, center=(6, -4))
    s0, t0 = o.crop_origin(full, 10, 8, center=(6, -4))
    np.testing.assert_allclose(
        sub.lattice.centers(), full.lattice.centers()[t0 : t0 + 8, s0 : s0 + 10], atol=1e-5
    )
    # microimage centres are the same sensor positions (mm), the pixel grid moves with the crop
    mm = lambda cam: cam.pixel_to_sensor(cam.microimage_centers())  # noqa: E731
    np.testing.assert_allclose(mm(sub), mm(full)[t0 : t0 + 8, s0 : s0 + 10], atol=1e-5)
    np.testing.assert_allclose(sub.pixels_per_lenslet, full.pixels_per_lenslet)
    mc = np.asarray(sub.microimage_centers())  # the sub-array's microimages lie on its sensor
    assert (
        mc.min() > 5
        and mc[..., 0].max() < sub.width_px - 5
        and mc[..., 1].max() < sub.height_px - 5
    )
    with pytest.raises(ValueError, match="within"):
        o.crop(full, 1000, 8)


def test_presets_match_the_paper():
    imp = o.imperx_b6620()
    assert (imp.width_px, imp.height_px) == (6600, 4400)
    np.testing.assert_allclose(
        [imp.image_distance, imp.object_distance, imp.object_pitch],
        [127.5, 255.0, 0.154],
        rtol=1e-6,
    )
    np.testing.assert_allclose(
        imp.f_number, 85 / (127.5 * 0.077 / 0.308), rtol=1e-6
    )  # matched f-number
    ph = o.phantom_veo4k(-0.62)
    assert (ph.lattice.kind, ph.lattice.n_s, ph.lattice.n_t) == ("hexagonal", 248, 151)
    # the 248 lenslets fill the 4096-px sensor through the 70/50 relay
    assert 0.9 < float(248 * ph.pixels_per_lenslet / 4096) < 1.0
