"""Ray tracing through the plenoptic camera (paraxial ray-transfer matrices).

A world ray is ``(x0, y0, tx, ty)``: its position on the plane z = 0 (mm) and its
slopes dx/dz, dy/dz in the object medium. The ``*_xy`` functions take and return
separate components (they vectorise well when vmapped over rays, as the renderers do);
the others are the same maps on packed vectors.

The camera's optional imperfections enter here: main-lens distortion moves where a ray
meets the microlens array (from the same aperture point), and ``ray_weight_xy`` gives the
radiometric weight of a ray (cos⁴ natural vignetting, lenslet transmission) that the
renderers multiply in.
"""

from __future__ import annotations

import jax.numpy as jnp
from jaxtyping import ArrayLike, Bool, Float

from lffsi_jax.optics._camera import Camera


def _apply(m, x, th):
    return m[0, 0] * x + m[0, 1] * th, m[1, 0] * x + m[1, 1] * th


def ray_through_xy(camera: Camera, px, py, pz, ax, ay):
    """World ray (x0, y0, tx, ty) from the point (px, py, pz) meeting the main lens at (ax, ay)."""
    # object_to_lens(pz) = object_to_lens(0) · free_space(pz): one 2×2 product per camera, not
    # per point (a batched matrix product per particle is slow inside XLA:CPU loops)
    m = camera.object_to_lens(0.0)
    m00, m01 = m[0, 0], m[0, 0] * pz + m[0, 1]
    tx, ty = -(ax - m00 * px) / m01, -(ay - m00 * py) / m01
    return px - tx * pz, py - ty * pz, tx, ty


def _to_mla(camera: Camera, x0, y0, tx, ty):
    """World ray → (aperture position, MLA position, slope after the main lens), per component."""
    m = camera.object_to_lens(0.0)
    ax, thx = _apply(m, x0, -tx)
    ay, thy = _apply(m, y0, -ty)
    thx, thy = thx - ax / camera.main_focal, thy - ay / camera.main_focal
    s_i = camera.image_distance
    mx, my = ax + s_i * thx, ay + s_i * thy
    if camera.distortion is not None:  # same aperture point, distorted landing point
        mx, my = camera.distort_xy(mx, my)
        thx, thy = (mx - ax) / s_i, (my - ay) / s_i
    return ax, ay, mx, my, thx, thy


def _in_stops(camera: Camera, ax, ay, thx, thy):
    ok = ax**2 + ay**2 <= (0.5 * camera.aperture) ** 2
    sx, sy = ax + camera.stop_distance * thx, ay + camera.stop_distance * thy
    return ok & (sx**2 + sy**2 <= (0.5 * camera.stop_diameter) ** 2)


def ray_weight_xy(camera: Camera, s, t, thx, thy):
    """Radiometric weight of rays through lenslet (s, t) with slopes (thx, thy) behind the main
    lens: cos⁴θ (if ``camera.natural_vignetting``) × the lenslet's transmission; ``None`` when
    the camera has neither (weight 1, nothing computed)."""
    w = None
    if camera.natural_vignetting:
        w = 1.0 / (1.0 + thx * thx + thy * thy) ** 2  # cos⁴θ with tan²θ = thx² + thy²
    if camera.lattice.transmission is not None:
        tr = camera.lattice.lenslet_value(camera.lattice.transmission, s, t)
        w = tr if w is None else w * tr
    return w


def trace_weighted_xy(camera: Camera, x0, y0, tx, ty):
    """``trace_xy`` plus the rays' ``ray_weight_xy`` (``None`` for a perfect camera):
    (column, row, ok, weight)."""
    ax, ay, mx, my, thx, thy = _to_mla(camera, x0, y0, tx, ty)
    ok = _in_stops(camera, ax, ay, thx, thy)
    s, t, cx, cy, inside = camera.lattice.nearest_xy(mx, my)
    weight = ray_weight_xy(camera, s, t, thx, thy)
    thx, thy = (
        thx - (mx - cx) / camera.mla_focal,
        thy - (my - cy) / camera.mla_focal,
    )  # thin lenslet
    col, row = camera.sensor_to_pixel_xy(mx + camera.sensor_gap * thx, my + camera.sensor_gap * thy)
    on = (
        (col > -0.5) & (col < camera.width_px - 0.5) & (row > -0.5) & (row < camera.height_px - 0.5)
    )
    return col, row, ok & inside & on, weight


def trace_xy(camera: Camera, x0, y0, tx, ty):
    """Trace world rays to the sensor: (column, row, ok); see ``trace``."""
    return trace_weighted_xy(camera, x0, y0, tx, ty)[:3]


def lenslet_candidates_xy(camera: Camera, col, row, margin_px=0.0):
    """For a jittered array: the lenslets whose microimage (the disc of the aperture's image
    about the lenslet's optical centre) may cover sensor positions (col, row) ± ``margin_px``:
    the nearest, and the second nearest where its disc reaches. Returns ``(first, second, both)``
    with ``first``/``second`` = (s, t, optical centre x, y)."""
    lat, scale = camera.lattice, camera.microimage_scale
    xs, ys = camera.pixel_to_sensor_xy(col, row)
    s1, t1, _, s2, t2, d2 = lat.nearest_two_xy(xs / scale, ys / scale)
    disc = camera.sensor_gap * camera.aperture / (2.0 * camera.image_distance * scale)
    margin = 0.01 * lat.pitch + margin_px * camera.pixel_pitch / (camera.relay * scale)
    return (
        (s1, t1, *lat.position_xy(s1, t1)),
        (s2, t2, *lat.position_xy(s2, t2)),
        d2 < disc + margin,
    )


def _pick_lenslet(candidates, u2):
    """One of the candidate lenslets by ``u2`` (reused, rescaled, where there are two):
    (s, t, centre x, centre y, u2', selection weight 1 or 2)."""
    first, second_one, both = candidates
    second = both & (u2 < 0.5)
    u2 = jnp.where(both, jnp.mod(2.0 * u2, 1.0), u2)
    s, t, cx, cy = (jnp.where(second, b, a) for a, b in zip(first, second_one, strict=True))
    return s, t, cx, cy, u2, jnp.where(both, 2.0, 1.0)


def pixel_ray_weighted_xy(camera: Camera, col, row, u0, u1, u2, candidates=None):
    """``pixel_ray_xy`` plus the ray's ``ray_weight_xy`` (``None`` for a perfect camera):
    (x0, y0, tx, ty, ok, weight).

    In a jittered array the ray goes through one of the ``lenslet_candidates_xy`` of (col, row)
    (chosen by ``u2``, weight 2 where there are two); a renderer may pass ``candidates`` found
    once per pixel (with a margin of the pixel's half diagonal) instead.
    """
    xs, ys = camera.pixel_to_sensor_xy(col, row)
    lat, scale = camera.lattice, camera.microimage_scale
    if lat.jitter is None:
        s, t, cx, cy, inside = lat.nearest_xy(xs / scale, ys / scale)
        dx, dy = lat.sample_cell_xy(u0, u1, u2)
        mx, my = cx + dx, cy + dy
    else:  # decentred lenslets: the cell stays on the lattice, the optical centre moves
        if candidates is None:
            candidates = lenslet_candidates_xy(camera, col, row)
        s, t, cx, cy, u2, pick = _pick_lenslet(candidates, u2)
        inside = (s >= 0) & (s <= lat.n_s - 1) & (t >= 0) & (t <= lat.n_t - 1)
        mx, my = lat.cell_center_xy(s, t)
        dx, dy = lat.sample_cell_xy(u0, u1, u2)
        mx, my, dx, dy = mx + dx, my + dy, mx + dx - cx, my + dy - cy
    # slope between lenslet and sensor, then undo the lenslet
    thx = (xs - cx - dx) / camera.sensor_gap + dx / camera.mla_focal
    thy = (ys - cy - dy) / camera.sensor_gap + dy / camera.mla_focal
    ax, ay = mx - camera.image_distance * thx, my - camera.image_distance * thy
    ok = _in_stops(camera, ax, ay, thx, thy) & inside
    weight = ray_weight_xy(camera, s, t, thx, thy)
    if lat.jitter is not None:
        weight = pick if weight is None else weight * pick
    if camera.distortion is not None:  # the undistorted ray from the same aperture point
        ux, uy = camera.undistort_xy(mx, my)
        thx, thy = (ux - ax) / camera.image_distance, (uy - ay) / camera.image_distance
    thx, thy = thx + ax / camera.main_focal, thy + ay / camera.main_focal  # undo the main lens
    m_inv = jnp.linalg.inv(camera.object_to_lens(0.0))
    x0, th0x = _apply(m_inv, ax, thx)
    y0, th0y = _apply(m_inv, ay, thy)
    return x0, y0, -th0x, -th0y, ok, weight


def pixel_ray_xy(camera: Camera, col, row, u0, u1, u2):
    """World ray leaving sensor position (col, row) backwards through the point of its lenslet's
    cell given by the uniform variates (u0, u1, u2): (x0, y0, tx, ty, ok); see ``pixel_ray``."""
    return pixel_ray_weighted_xy(camera, col, row, u0, u1, u2)[:5]


def project_xy(camera: Camera, px, py, pz, u, v):
    """Component form of ``project``: continuous lenslet coordinates (s, t)."""
    b = camera.baseline(jnp.stack([u, v], axis=-1))
    x0, y0, tx, ty = ray_through_xy(camera, px, py, pz, b[..., 0], b[..., 1])
    _, _, mx, my, _, _ = _to_mla(camera, x0, y0, tx, ty)
    return camera.lattice.fractional_xy(mx, my)


# ---- vector API --------------------------------------------------------------------------
def ray_through(
    camera: Camera, point: Float[ArrayLike, "3"], aperture_xy: Float[ArrayLike, "2"]
) -> Float[ArrayLike, "4"]:
    """World ray from ``point`` (x, y, z; mm) that reaches the main lens at ``aperture_xy`` (mm)."""
    return jnp.stack(
        ray_through_xy(camera, point[0], point[1], point[2], aperture_xy[0], aperture_xy[1])
    )


def trace(
    camera: Camera, ray: Float[ArrayLike, "4"]
) -> tuple[Float[ArrayLike, "2"], Bool[ArrayLike, ""]]:
    """Trace a world ray to the sensor.

    Returns the hit in sensor pixel coordinates (column, row) and whether the ray gets
    there: inside the main-lens aperture and the optional stop, through a lenslet of the
    array, and onto the sensor.
    """
    col, row, ok = trace_xy(camera, ray[0], ray[1], ray[2], ray[3])
    return jnp.stack([col, row]), ok


def pixel_ray(
    camera: Camera, pixel: Float[ArrayLike, "2"], cell_uv: Float[ArrayLike, "3"]
) -> tuple[Float[ArrayLike, "4"], Bool[ArrayLike, ""]]:
    """World ray that leaves sensor position ``pixel`` (column, row; fractional) backwards
    through the point of its lenslet's cell given by the uniform variates ``cell_uv``.

    The lenslet is the one whose microimage contains the pixel. Returns the world ray and
    whether it passes the main-lens aperture and the optional stop (vignetting).
    """
    *ray, ok = pixel_ray_xy(camera, pixel[0], pixel[1], cell_uv[0], cell_uv[1], cell_uv[2])
    return jnp.stack(ray), ok


def ray_at(ray: Float[ArrayLike, "4"], z) -> Float[ArrayLike, "2"]:
    """Transverse position (mm) of a world ray at depth ``z`` (mm)."""
    return ray[:2] + ray[2:] * z


def project(
    camera: Camera, point: Float[ArrayLike, "3"], uv: Float[ArrayLike, "2"]
) -> Float[ArrayLike, "2"]:
    """Where perspective view ``uv`` (pixels from the microimage centre) sees ``point`` (mm):
    continuous lenslet coordinates (s, t) of its chief ray on the microlens array.

    This is the exact (ray-model) counterpart of the DLFC mapping (s, t) = P(x, y, z, u, v).
    """
    return jnp.stack(project_xy(camera, point[0], point[1], point[2], uv[0], uv[1]))


__all__ = [
    "lenslet_candidates_xy",
    "pixel_ray",
    "pixel_ray_weighted_xy",
    "pixel_ray_xy",
    "project",
    "project_xy",
    "ray_at",
    "ray_through",
    "ray_through_xy",
    "ray_weight_xy",
    "trace",
    "trace_weighted_xy",
    "trace_xy",
]
