"""Lenslet grid and decoding on real sensors (napari-LF sea urchin, plenoptomos letters) against
independent estimates (``_grid_reference``: scikit-image blobs, a nearest-neighbour lattice),
and on analytic whites with the faults of real ones (rotation, non-integer pitch, vignetting,
hot pixels, dark frames with negatives, dim and missing lenslets, lenslet jitter)."""

from __future__ import annotations

import configparser
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import tifffile
from _grid_reference import blob_centres, disc_white, lattice_from_points, neighbour_ncc
from conftest import SHARED
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy import ndimage
from skimage import io as skio

from lffsi_jax import lightfield as lf
from lffsi_jax import optics, synth

DATA = SHARED / "data"
URCHIN = DATA / "napari_lf_seaurchin"
LETTERS = DATA / "plenoptomos_letters"
CROP = (slice(760, 1336), slice(712, 1288))  # 576² px (33² lenslets) around the specimen
UV = np.array([[u, v] for v in (-1, 0, 1) for u in range(-2, 3)], np.float32)
OK = lf.STATUS.index("ok")


def _real(folder, names, crop=(slice(None), slice(None))):
    if not folder.is_dir():
        pytest.skip(f"{folder} is absent")
    read = tifffile.imread if names[0].endswith(".tif") else skio.imread
    return [read(folder / n)[crop].astype(np.float32) for n in names]


@pytest.fixture(scope="module")
def urchin():
    white, dark, raw = _real(URCHIN, ["radiometry_frame.tif", "dark_frame.tif", "light_field.tif"], CROP)
    return white, dark, raw, lf.fit_grid(white, dark, name="radiometry_frame.tif")


@pytest.fixture(scope="module")
def letters():
    names = ["letters_ULF_M1_white.png", "letters_ULF_M1_dark.png", "letters_ULF_M1.png"]
    white, dark, raw = _real(LETTERS, names)
    return white, dark, raw, lf.fit_grid(white, dark, name=names[0])


def _compare_to_blobs(white, dark, grid, pitch):
    """Independent lattice (pitch, rotation) and per-microimage distances blob ↔ grid, px."""
    pts = blob_centres(white - dark, pitch)
    basis, _, _, _ = lattice_from_points(pts)
    ok = np.asarray(grid.status) == OK
    own = (np.asarray(grid.model_centers()) + np.asarray(grid.residual))[ok]
    d_own = np.linalg.norm(pts[:, None] - own[None], axis=-1).min(1)
    d_model = np.linalg.norm(pts[:, None] - np.asarray(grid.centers)[ok][None], axis=-1).min(1)
    near = d_own < 0.3 * pitch  # blobs of ok lenslets (edge lenslets have no whole blob)
    return basis, d_own[near], d_model[near], int(near.sum())


def _views_ncc(raw, dark, white, grid, mask):
    views, _ = lf.perspective_views(raw, grid, jnp.asarray(UV), dark=dark, white=white)
    return neighbour_ncc(np.asarray(views), UV, mask)


def _wrong(grid, shift=(0.0, 0.0), scale=1.0):
    """The grid with its lattice scaled about its centre lenslet and shifted (lenslets)."""
    c = jnp.asarray([(grid.n_s - 1) / 2, (grid.n_t - 1) / 2])
    origin = grid.to_pixel(c) - scale * (c @ grid.basis) + jnp.asarray(shift) @ grid.basis
    return lf.LensletGrid(grid.kind, grid.image_shape, origin, scale * grid.basis, n_s=grid.n_s,
                          n_t=grid.n_t, valid=grid.valid)


@pytest.mark.realdata
def test_urchin_grid_matches_independent_estimate(urchin):
    white, dark, _, grid = urchin
    assert grid.kind == "rectangular"
    # README: the white shows ≈ 17.2 px (125 µm lenslets / 7.4 µm nominal pixels = 16.9)
    assert abs(float(grid.pitch_px) - 17.2) < 0.05
    basis, d_own, d_model, n = _compare_to_blobs(white, dark, grid, 17.2)
    assert n > 900
    # measured: pitch 17.2082 vs 17.2094 px, rotation 0.1785° vs 0.1820° (blob lattice)
    assert abs(float(grid.pitch_px) - np.linalg.norm(basis[0])) < 0.01
    rot = math.degrees(math.atan2(basis[0, 1], basis[0, 0]))
    assert abs(math.degrees(float(grid.rotation)) - rot) < 0.02
    # per-lens (symmetry) centres vs blob centroids: measured median 0.10 px; the affine model's
    # 0.13 px: the real array is not affine (a smooth radial field of up to ~1 px at the corners)
    assert np.median(d_own) < 0.15 and np.median(d_own) < np.median(d_model) < 0.2
    counts = grid.status_counts()
    assert counts["ok"] > 1000 and counts["missing"] == 0 and counts["dim"] <= 3  # dust specks


@pytest.mark.realdata
def test_letters_grid_matches_independent_estimate_and_ini(letters):
    white, dark, _, grid = letters
    ini = configparser.ConfigParser()
    ini.read(LETTERS / "letters_ULF_M1.ini")
    # microimage pitch = lenslet pitch × (sensor z / array z) (main lens at z = 0) / pixel
    lens = float(ini["micro_lens"]["physical_size_s"])
    mag = float(ini["sensor"]["z"]) / float(ini["micro_lenses_array"]["z"])
    nominal = lens * mag / float(ini["sensor"]["pixel_size_x"])  # 48.67 px
    # measured 48.235 px (−0.9 %): the .ini does not place the main lens's exit pupil precisely
    assert abs(float(grid.pitch_px) / nominal - 1) < 0.015
    basis, d_own, d_model, n = _compare_to_blobs(white, dark, grid, float(grid.pitch_px))
    assert n > 400
    # measured: 48.2346 vs 48.2356 px, rotation 0.1321° both
    assert abs(float(grid.pitch_px) - np.linalg.norm(basis[0])) < 0.01
    rot = math.degrees(math.atan2(basis[0, 1], basis[0, 0]))
    assert abs(math.degrees(float(grid.rotation)) - rot) < 0.01
    assert np.median(d_own) < 0.1 and np.median(d_model) < 0.12  # measured 0.05, 0.07 px
    assert grid.status_counts()["ok"] > 400


@pytest.mark.realdata
@pytest.mark.parametrize("case", ["urchin", "letters"])
def test_views_are_consistent_only_with_the_right_grid(case, request):
    white, dark, raw, grid = request.getfixturevalue(case)
    # the scene's area: valid lenslets where the heavily smoothed raw image is lit
    lit = ndimage.gaussian_filter(raw - dark, 3 * float(grid.pitch_px))
    c = np.rint(np.asarray(grid.centers)).astype(int)
    mask = np.asarray(grid.valid) & (lit[c[..., 1].clip(0, raw.shape[0] - 1),
                                         c[..., 0].clip(0, raw.shape[1] - 1)] > 0.3 * lit.max())
    good = _views_ncc(raw, dark, white, grid, mask)
    half = _views_ncc(raw, dark, white, _wrong(grid, shift=(0.5, 0.5)), mask)
    # measured min over 12 pairs: urchin 0.988, letters 0.997; shifted half a lenslet (samples
    # in the dark gaps between microimages) 0.816 / 0.895. A 2 % pitch error is invisible here
    # (0.990 / 0.989: the views drift together across the field, a smooth mix of perspectives);
    # the blob comparison (test_wrong_grids_miss_the_microimages) catches it
    assert good.min() > 0.95 and half.min() < good.min() - 0.05


@pytest.mark.realdata
@pytest.mark.parametrize("case", ["urchin", "letters"])
def test_wrong_grids_miss_the_microimages(case, request):
    white, dark, _, grid = request.getfixturevalue(case)
    pitch = float(grid.pitch_px)
    pts = blob_centres(white - dark, pitch)
    ok = np.asarray(grid.status) == OK

    def median_miss(g):
        c = np.asarray(g.centers)[ok]
        return float(np.median(np.linalg.norm(pts[:, None] - c[None], axis=-1).min(1)))

    right = median_miss(grid)
    # 2 % pitch about the centre: 0.01 pitch per lenslet from it on average; half a lenslet
    for wrong in (_wrong(grid, scale=0.98), _wrong(grid, scale=1.02), _wrong(grid, (0.5, 0.5))):
        assert median_miss(wrong) > 0.05 * pitch > 5 * right
