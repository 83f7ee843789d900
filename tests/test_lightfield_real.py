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
    names = ["radiometry_frame.tif", "dark_frame.tif", "light_field.tif"]
    white, dark, raw = _real(URCHIN, names, CROP)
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
    return lf.LensletGrid(
        grid.kind,
        grid.image_shape,
        origin,
        scale * grid.basis,
        n_s=grid.n_s,
        n_t=grid.n_t,
        valid=grid.valid,
    )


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
    mask = np.asarray(grid.valid) & (
        lit[c[..., 1].clip(0, raw.shape[0] - 1), c[..., 0].clip(0, raw.shape[1] - 1)]
        > 0.3 * lit.max()
    )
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


def _rotated_basis(pitch, angle):
    c, s = math.cos(angle), math.sin(angle)
    return pitch * np.array([[c, s], [-s, c]])


@pytest.fixture(scope="module")
def faulty_white():
    """A real white's faults on an analytic one: 3° rotation, 13.37 px pitch, vignetting to 40 %
    in the corners, 3 dim (×0.5) and 2 missing lenslets, 40 hot pixels, a noisy dark frame
    (white − dark < 0 in the gaps)."""
    rng = np.random.default_rng(11)
    shape, pitch, angle = (300, 360), 13.37, math.radians(3.0)
    basis = _rotated_basis(pitch, angle)
    n_s, n_t = 30, 26
    origin = np.array([-20.0, -15.0])
    tr = np.ones((n_t, n_s))
    dim, missing = [(8, 10), (14, 20), (19, 7)], [(11, 15), (6, 22)]
    for t, s in dim:
        tr[t, s] = 0.5
    for t, s in missing:
        tr[t, s] = 0.0
    rows, cols = np.mgrid[0 : shape[0], 0 : shape[1]]
    rr = np.hypot(cols - 180, rows - 150) / np.hypot(180, 150)
    envelope = 1.0 / (1.0 + 0.58 * rr**2) ** 2  # 0.40 at the corners
    img, centres = disc_white(
        shape, origin, basis, n_s, n_t, radius=0.45 * pitch, transmission=tr, envelope=envelope
    )
    dark = 20.0 + rng.normal(0, 3.0, shape)
    white = 20.0 + 1000.0 * img + rng.normal(0, 3.0, shape)
    white.reshape(-1)[rng.choice(white.size, 40, replace=False)] = 4095.0
    return white.astype(np.float32), dark.astype(np.float32), centres, basis, dim, missing


def test_faulty_white_fits_and_flags(faulty_white):
    white, dark, centres, _, dim, missing = faulty_white
    assert np.mean(white - dark < 0) > 0.03  # negatives after dark subtraction (3.7 %)
    grid = lf.fit_grid(white, dark, min_fill=0.2, per_lens=True, name="faulty.tif")
    assert abs(float(grid.pitch_px) - 13.37) < 2.5e-3  # measured −1.75e-3 px (−1.3e-4)
    assert abs(float(grid.rotation) - math.radians(3)) < 2e-4
    # lenslet indices of the truth in the grid's frame (an integer offset)
    st_true = np.asarray(grid.to_st(jnp.asarray(centres)))
    np.testing.assert_allclose(st_true - np.rint(st_true), 0.0, atol=0.005)
    idx = np.rint(st_true).astype(int)
    on = (
        (idx[..., 0] >= 0)
        & (idx[..., 0] < grid.n_s)
        & (idx[..., 1] >= 0)
        & (idx[..., 1] < grid.n_t)
    )
    status = np.full(centres.shape[:2], -1)
    status[on] = np.asarray(grid.status)[idx[on][:, 1], idx[on][:, 0]]
    model = np.full(centres.shape, np.nan)
    model[on] = np.asarray(grid.centers)[idx[on][:, 1], idx[on][:, 0]]
    code = {n: i for i, n in enumerate(lf.STATUS)}
    assert all(status[t, s] == code["dim"] for t, s in dim)
    assert all(status[t, s] == code["missing"] for t, s in missing)
    ok = status == code["ok"]
    # every other on-sensor lenslet: ok (min_fill 0.2 keeps the 40 % corners lit) or edge
    flagged = {
        (t, s)
        for t, s in zip(
            *np.nonzero((status != code["ok"]) & (status != code["edge"]) & (status != -1)),
            strict=True,
        )
    }
    assert flagged == set(dim) | set(missing)
    assert ok.sum() > 400 and bool(np.asarray(grid.valid)[idx[ok][:, 1], idx[ok][:, 0]].all())
    # centres within 0.05 px of the truth, also per lens (vignetting gradient, hot pixels)
    assert np.abs(model[ok] - centres[ok]).max() < 0.05
    # default min_fill 0.5: the dim corners are "dark" (unlit like their neighbours), not dim
    corners = lf.fit_grid(white, dark, name="faulty.tif")
    counts = corners.status_counts()
    assert counts["dark"] > 0 and counts["dim"] == 3 and counts["missing"] == 2


def test_errors_name_the_file_and_what_to_try(faulty_white):
    white, dark = faulty_white[:2]
    with pytest.raises(ValueError, match=r"faulty\.tif: .*not swapped"):
        lf.fit_grid(dark, white, name="faulty.tif")
    bad = white.copy()
    bad[5, 7] = np.nan
    with pytest.raises(ValueError, match=r"faulty\.tif: 1 pixels .* NaN"):
        lf.fit_grid(bad, dark, name="faulty.tif")
    with pytest.raises(ValueError, match=r"faulty\.tif: .*no microlens lattice"):
        lf.fit_grid(np.random.default_rng(0).normal(100, 5, (200, 240)), name="faulty.tif")


@pytest.fixture(scope="module")
def shift_white():
    """An analytic white larger than the crops, 12.5 px pitch: a 250 × 200 px crop shifted by
    whole pixels holds exactly 20 × 16 lenslet centres (fractional positions 0.25 or 0.75 px, a
    rotation of 0.0005 rad moves them ≤ 0.125 px), so no example recompiles."""
    pitch = 12.5
    img, _ = disc_white(
        (240, 290), np.array([3.75, 4.75]), _rotated_basis(pitch, 5e-4), 24, 20, radius=0.44 * pitch
    )
    return (1000.0 * img).astype(np.float32)


@settings(max_examples=5)
@given(dx=st.integers(0, 30), dy=st.integers(0, 30))
def test_integer_shift_shifts_the_grid(shift_white, dx, dy):
    ref = lf.fit_grid(shift_white[:200, :250])
    moved = lf.fit_grid(shift_white[dy : dy + 200, dx : dx + 250])
    assert (moved.n_s, moved.n_t) == (ref.n_s, ref.n_t)
    np.testing.assert_allclose(moved.basis, ref.basis, atol=2e-3)
    # every lattice point of the moved crop, shifted back, is a lattice point of the reference
    back = np.asarray(moved.centers) + np.array([dx, dy], np.float32)
    q = np.asarray(ref.to_st(back))
    np.testing.assert_allclose(q - np.rint(q), 0.0, atol=2e-3)
    # and so are the per-lens centres (residuals move with the image)
    spread = [np.asarray(g.residual)[np.asarray(g.status) == OK].std() for g in (moved, ref)]
    assert abs(spread[0] - spread[1]) < 5e-3


def test_status_round_trips_and_old_files_load(tmp_path):
    status = np.zeros((9, 11), np.int8)
    status[2, 3], status[4, 5], status[0, :] = 1, 2, 3
    grid = lf.LensletGrid(
        "rectangular",
        (100, 120),
        (5.2, 6.1),
        [[10.0, 0.1], [-0.1, 10.0]],
        n_s=11,
        n_t=9,
        valid=status == 0,
        status=status,
    )
    back = lf.load_grid(lf.save_grid(grid, tmp_path / "g.npz"))
    np.testing.assert_array_equal(back.status, status)
    assert back.status_counts() == {"ok": 86, "dim": 1, "missing": 1, "edge": 11, "dark": 0}
    old = {k: v for k, v in lf.grid_to_arrays(grid).items() if k != "grid/status"}
    legacy = lf.grid_from_arrays(old)  # files written before the status existed
    np.testing.assert_array_equal(legacy.status, np.where(status == 0, 0, lf.STATUS.index("dark")))
    with pytest.raises(ValueError, match="grid/status must hold codes"):
        lf.grid_from_arrays({**old, "grid/status": np.full((9, 11), 7, np.int8)}, source="g.npz")


@pytest.mark.slow  # renders a white (compilation ≈ 20 s of its ≈ 40 s under load)
def test_jittered_small_white_fits_and_per_lens_follows_the_jitter():
    """The synth realism ``[camera] lenslet_jitter`` = 0.06 pitch on a 14×10-lenslet crop (that
    stopped fit_grid before: 'only 0 lenslets could be measured')."""
    cfg = synth.SynthConfig.model_validate({"camera": {"crop": [14, 10], "lenslet_jitter": 0.06}})
    cam = synth.build_camera(cfg)
    img = optics.render_surface(
        cam, synth.Plate(0.0, synth.UniformTexture()), jax.random.key(1), samples_per_pixel=16
    )
    raw = synth.sensor_readout(
        3000.0 * np.asarray(img), np.random.default_rng(0), read_noise=3.0, offset=10.0
    ).astype(np.float32)
    grid = lf.fit_grid(raw, np.full_like(raw, 10.0), per_lens=True)
    truth = np.asarray(cam.microimage_centers()).reshape(-1, 2)
    ok = (np.asarray(grid.status) == OK).reshape(-1)
    own = (np.asarray(grid.model_centers()) + np.asarray(grid.residual)).reshape(-1, 2)[ok]
    near = np.linalg.norm(own[:, None] - truth[None], axis=-1)
    j = near.argmin(1)
    assert near.min(1).max() < 1.0 and len(set(j)) == len(j) > 100
    # displacement from the best affine lattice: measured vs true; measured slope 1.09,
    # correlation 0.99 (the lattice fit's lock-in centres gave 0.25 here, 0.50 at σ 0.03)
    a = np.column_stack([np.asarray(grid.st_coords()).reshape(-1, 2)[ok], np.ones(len(j))])
    t_off = truth[j] - a @ np.linalg.lstsq(a, truth[j], rcond=None)[0]
    m_off = own - a @ np.linalg.lstsq(a, own, rcond=None)[0]
    slope = np.sum(m_off * t_off) / np.sum(t_off**2)
    assert 0.95 < slope < 1.2 and np.corrcoef(m_off.ravel(), t_off.ravel())[0, 1] > 0.97
