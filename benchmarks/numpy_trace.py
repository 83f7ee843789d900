"""A plain NumPy implementation of the plenoptic ray trace (the peer for benchmarks/forward.py
and an independent reference for the tests): explicit thin-lens / similar-triangle formulas,
no ray-transfer matrices, no JAX. Air only (no refracting layers), rectangular or hexagonal
lattice without rotation; ``offset`` (lattice) and ``sensor_offset`` (mm) place a cropped array."""

from __future__ import annotations

import numpy as np


def nearest_lenslet(x, y, kind, pitch, n_s, n_t, offset=(0.0, 0.0)):
    """Centre (mm) of the lenslet nearest to each (x, y), and an inside flag."""
    x = x - offset[0]
    y = y - offset[1]
    if kind == "rectangular":
        s = np.rint(x / pitch + (n_s - 1) / 2)
        t = np.rint(y / pitch + (n_t - 1) / 2)
        cx = (s - (n_s - 1) / 2) * pitch
        cy = (t - (n_t - 1) / 2) * pitch
    else:
        row = pitch * np.sqrt(3) / 2
        best = None
        for dt in (0.0, 1.0):
            t_c = np.floor(y / row + (n_t - 1) / 2) + dt
            shift = 0.5 * np.mod(t_c, 2) - 0.25
            s_c = np.rint(x / pitch + (n_s - 1) / 2 - shift)
            cx_c = (s_c - (n_s - 1) / 2 + shift) * pitch
            cy_c = (t_c - (n_t - 1) / 2) * row
            d = (cx_c - x) ** 2 + (cy_c - y) ** 2
            if best is None:
                best = [s_c, t_c, cx_c, cy_c, d]
            else:
                take = d < best[4]
                for i, v in enumerate((s_c, t_c, cx_c, cy_c, d)):
                    best[i] = np.where(take, v, best[i])
        s, t, cx, cy, _ = best
    inside = (s >= 0) & (s <= n_s - 1) & (t >= 0) & (t <= n_t - 1)
    return cx + offset[0], cy + offset[1], inside


def trace_points(
    points,
    aperture_xy,
    *,
    F,
    M,
    D,
    pitch,
    f_ml,
    pixel,
    width,
    height,
    kind,
    n_s,
    n_t,
    offset=(0.0, 0.0),
    sensor_offset=(0.0, 0.0),
):
    """Sensor pixel hits (column, row) of rays from ``points`` (n, 3) via ``aperture_xy`` (n, r, 2).

    Returns (px, py, ok) each of shape (n, r).
    """
    s_i = F * (1 - M)
    s_o = F * (1 - 1 / M)
    X, Y, Z = (points[:, i : i + 1] for i in range(3))
    ax, ay = aperture_xy[..., 0], aperture_xy[..., 1]
    dist = s_o + Z  # object distance from the lens
    # image of the point by the thin lens
    s_img = 1.0 / (1.0 / F - 1.0 / dist)
    ix, iy = -X * s_img / dist, -Y * s_img / dist
    # ray from the aperture point towards the image point, evaluated at the MLA plane
    frac = s_i / s_img
    mx, my = ax + (ix - ax) * frac, ay + (iy - ay) * frac
    slope_x, slope_y = (ix - ax) / s_img, (iy - ay) / s_img
    cx, cy, inside = nearest_lenslet(mx, my, kind, pitch, n_s, n_t, offset)
    # lenslet: the ray bends towards the image of its direction at the focal plane
    sx = mx + f_ml * (slope_x - (mx - cx) / f_ml)
    sy = my + f_ml * (slope_y - (my - cy) / f_ml)
    px = (sx - sensor_offset[0]) / pixel + (width - 1) / 2
    py = (sy - sensor_offset[1]) / pixel + (height - 1) / 2
    ok = (ax**2 + ay**2 <= (D / 2) ** 2) & inside
    ok &= (px > -0.5) & (px < width - 0.5) & (py > -0.5) & (py < height - 0.5)
    return px, py, ok


def render_plate_numpy(
    samples,
    *,
    F,
    M,
    D,
    pitch,
    f_ml,
    pixel,
    width,
    height,
    n_s,
    n_t,
    z0,
    tilt,
    texture,
    offset=(0.0, 0.0),
    sensor_offset=(0.0, 0.0),
):
    """Backward render of a tilted plate (rectangular lattice): ``samples`` (k, 5) uniforms shared
    by all pixels (pixel offset 2, lenslet cell 2, unused 1); ``texture(xi, eta)`` in mm."""
    s_i = F * (1 - M)
    s_o = F * (1 - 1 / M)
    scale = (s_i + f_ml) / s_i
    rows, cols = np.mgrid[0:height, 0:width]
    img = np.zeros((height, width))
    tan = np.tan(tilt)
    for u in samples:
        xs = (cols + u[0] - 0.5 - (width - 1) / 2) * pixel + sensor_offset[0]
        ys = (rows + u[1] - 0.5 - (height - 1) / 2) * pixel + sensor_offset[1]
        cx, cy, inside = nearest_lenslet(
            xs / scale, ys / scale, "rectangular", pitch, n_s, n_t, offset
        )
        lx, ly = cx + (u[2] - 0.5) * pitch, cy + (u[3] - 0.5) * pitch
        # slope between lenslet and sensor, undo the lenslet, back to the main lens
        tx = (xs - lx) / f_ml + (lx - cx) / f_ml
        ty = (ys - ly) / f_ml + (ly - cy) / f_ml
        ax, ay = lx - s_i * tx, ly - s_i * ty
        ok = inside & (ax**2 + ay**2 <= (D / 2) ** 2)
        # undo the main lens: object-side slope, then the line x(z) = x0 + kx·z in the world frame
        ox, oy = tx + ax / F, ty + ay / F
        x0, y0 = ax - s_o * ox, ay - s_o * oy
        kx, ky = -ox, -oy  # world slopes dx/dz: z grows away from the camera
        z = (z0 + x0 * tan) / (1 - kx * tan)
        xw, yw = x0 + kx * z, y0 + ky * z
        img += np.where(ok, texture(xw / np.cos(tilt), yw), 0.0)
    return img / len(samples)
