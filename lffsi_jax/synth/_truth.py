"""The truth of a data set's realism options: the true camera and the sensor's fixed pattern,
as ``truth.nc`` variables and attributes."""

from __future__ import annotations

import math

import numpy as np
import tomli_w

from lffsi_jax.io.camera_file import camera_to_dict
from lffsi_jax.optics import Camera


def realism_truth(cfg, camera: Camera, pattern) -> tuple[dict, dict]:
    """``(data_vars, attrs)`` for ``truth.nc``: the true camera (attributes, always), and the
    per-lenslet and per-pixel truth when the data set has it (variables).

    Variables: ``lenslet_jitter`` (lenslet_t, lenslet_s, xy) mm, ``lenslet_transmission``
    (lenslet_t, lenslet_s), ``microimage_center`` (lenslet_t, lenslet_s, pixel) px — the true
    centres, when the array is rotated, jittered or has missing/dim lenslets; ``prnu_gain``,
    ``dark_offset_pattern`` (counts), ``hot_pixel``, ``dead_pixel`` (row, col), when present.
    """
    lat = camera.lattice
    attrs = {
        "camera_written": cfg.output.camera,
        "true_camera": tomli_w.dumps(camera_to_dict(camera)),
        "true_pixels_per_lenslet": float(camera.pixels_per_lenslet),
        "true_mla_rotation_deg": math.degrees(float(lat.rotation)),
        "true_lenslet_jitter_pitch": cfg.camera.lenslet_jitter,
        "true_lenslet_gain_std": cfg.camera.lenslet_gain_std,
        "true_distortion_k1_per_mm2": 0.0
        if camera.distortion is None
        else float(camera.distortion[0]),
        "true_distortion_k2_per_mm4": 0.0
        if camera.distortion is None
        else float(camera.distortion[1]),
        "true_natural_vignetting": int(camera.natural_vignetting),
    }
    data = {}
    lens_dims = ("lenslet_t", "lenslet_s")
    if lat.jitter is not None:
        data["lenslet_jitter"] = (
            (*lens_dims, "xy"),
            np.asarray(lat.jitter, np.float32),
            {"units": "mm", "long_name": "lenslet displacement (x, y), array plane"},
        )
    if lat.transmission is not None:
        data["lenslet_transmission"] = (
            lens_dims,
            np.asarray(lat.transmission, np.float32),
            {"long_name": "lenslet transmission (0 = missing)"},
        )
    c = cfg.camera
    if lat.jitter is not None or lat.transmission is not None or c.mla_rotation_deg:
        data["microimage_center"] = (
            (*lens_dims, "pixel"),
            np.asarray(camera.microimage_centers(), np.float32),
            {"units": "px", "long_name": "true microimage centre (column, row)"},
        )
    if pattern is not None:
        maps = (
            ("prnu_gain", pattern.gain, np.float32, "per-pixel gain (1 + PRNU)"),
            (
                "dark_offset_pattern",
                pattern.offset,
                np.float32,
                "DSNU + column + row offsets, counts",
            ),
            ("hot_pixel", pattern.hot, np.int8, "1: stuck at the saturation level"),
            ("dead_pixel", pattern.dead, np.int8, "1: reads 0"),
        )
        for name, value, dtype, text in maps:
            if value is not None:
                data[name] = (("row", "col"), value.astype(dtype), {"long_name": text})
    return data, attrs
