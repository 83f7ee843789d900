"""Lenslet grid on real sensors: ``lightfield.fit_grid`` against an independent scikit-image
estimate (microimage blobs → intensity-weighted centroids → nearest-neighbour lattice,
``tests/_grid_reference.py``) on the napari-LF sea urchin and plenoptomos letters whites — time
(same method for both) and agreement (pitch, rotation, per-microimage distance) — plus the
neighbouring-view NCC of the decoded views, and the per-lens jitter recovery on the synth
realism ``[camera] lenslet_jitter`` (and ``lenslet_gain_std``) whites, rectangular and hexagonal
(the disc model), timed beside the blob peer.

    python benchmarks/grid_fit.py [--no-jitter] [--no-real]
"""

from __future__ import annotations

import argparse
import math
import sys
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import tifffile
from _common import machine, measure, report
from skimage import io as skio

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "tests"))
from _grid_reference import (  # noqa: E402
    blob_centres,
    lattice_from_points,
    neighbour_ncc,
)

from lffsi_jax import lightfield as lf  # noqa: E402
from lffsi_jax import optics, synth  # noqa: E402

DATA = ROOT.parent / "shared" / "data"
UV = np.array([[u, v] for v in (-1, 0, 1) for u in range(-2, 3)], np.float32)


def load(case):
    if case == "urchin":
        d = DATA / "napari_lf_seaurchin"
        names = ("radiometry_frame.tif", "dark_frame.tif", "light_field.tif")
        return [tifffile.imread(d / n).astype(np.float32) for n in names]
    d = DATA / "plenoptomos_letters"
    names = ("letters_ULF_M1_white.png", "letters_ULF_M1_dark.png", "letters_ULF_M1.png")
    return [skio.imread(d / n).astype(np.float32) for n in names]


def bench_real(case, pitch_guess):
    white, dark, raw = load(case)
    t_ours, grid = measure(lambda: lf.fit_grid(white, dark, name=case), warmup=1, repeat=2)

    def peer():
        pts = blob_centres(white - dark, pitch_guess)
        return pts, lattice_from_points(pts)

    t_peer, (pts, (basis, _, _, _)) = measure(peer, warmup=1, repeat=2)
    report(
        f"{case} {white.shape[1]}×{white.shape[0]} px, {grid.n_s}×{grid.n_t} lenslets",
        t_ours,
        t_peer,
        peer_name="skimage blobs + lattice",
    )
    ok = np.asarray(grid.status) == lf.STATUS.index("ok")
    own = (np.asarray(grid.model_centers()) + np.asarray(grid.residual))[ok]
    d_own = np.linalg.norm(pts[:, None] - own[None], axis=-1).min(1)
    d_model = np.linalg.norm(pts[:, None] - np.asarray(grid.centers)[ok][None], axis=-1).min(1)
    near = d_own < 0.3 * float(grid.pitch_px)
    res = np.asarray(grid.residual)[ok]
    views, _ = lf.perspective_views(raw, grid, jnp.asarray(UV), dark=dark, white=white)
    ncc = neighbour_ncc(np.asarray(views), UV, np.asarray(grid.valid))
    print(
        f"  pitch ours {float(grid.pitch_px):.4f} px, blobs {np.linalg.norm(basis[0]):.4f} px; "
        f"row spacing {float(grid.row_spacing_px):.4f} px; rotation ours "
        f"{math.degrees(float(grid.rotation)):.4f}°, blobs "
        f"{math.degrees(math.atan2(basis[0, 1], basis[0, 0])):.4f}°"
    )
    print(
        f"  blob ↔ per-lens centre median {np.median(d_own[near]):.3f} px (p95 "
        f"{np.percentile(d_own[near], 95):.3f}), ↔ lattice model "
        f"{np.median(d_model[near]):.3f} px, {near.sum()} blobs; per-lens residual RMS "
        f"{np.sqrt(np.mean(res**2)):.3f} px"
    )
    print(
        f"  status {grid.status_counts()}; neighbouring-view NCC (high-passed, devignetted, all "
        f"valid lenslets) min {ncc.min():.3f} median {np.median(ncc):.3f}"
    )


def jitter_slope(sigma, crop, kind="rectangular", gain_std=0.0):
    """Per-lens centres of a synth realism white (``[camera] lenslet_jitter``, ``lenslet_gain_std``)
    against the true ones: slope and correlation of the offsets from the best affine lattice, RMS
    error; ``fit_grid`` timed beside the blob peer (same ``measure``)."""
    camera = {"crop": list(crop), "lattice": kind, "lenslet_jitter": sigma}
    cfg = synth.SynthConfig.model_validate({"camera": camera | {"lenslet_gain_std": gain_std}})
    cam = synth.build_camera(cfg)
    img = optics.render_surface(
        cam, synth.Plate(0.0, synth.UniformTexture()), jax.random.key(1), samples_per_pixel=16
    )
    raw = synth.sensor_readout(
        3000.0 * np.asarray(img), np.random.default_rng(0), read_noise=3.0, offset=10.0
    ).astype(np.float32)
    dark = np.full_like(raw, 10.0)
    t_ours, grid = measure(lambda: lf.fit_grid(raw, dark), warmup=1, repeat=2)
    pitch = float(cam.pixels_per_lenslet)
    # the peer's blobs only (touching synthetic microimages leave few whole blobs for a lattice)
    t_peer, pts = measure(lambda: blob_centres(raw - dark, pitch), repeat=2)
    report(
        f"{kind} jitter {sigma}, gain {gain_std}, {crop[0]}×{crop[1]} lenslets",
        t_ours,
        t_peer,
        peer_name=f"skimage blobs ({len(pts)} found)",
    )
    truth = np.asarray(cam.microimage_centers()).reshape(-1, 2)
    ok = (np.asarray(grid.status) == lf.STATUS.index("ok")).reshape(-1)
    own = (np.asarray(grid.model_centers()) + np.asarray(grid.residual)).reshape(-1, 2)[ok]
    j = np.linalg.norm(own[:, None] - truth[None], axis=-1).argmin(1)
    a = np.column_stack([np.asarray(grid.st_coords()).reshape(-1, 2)[ok], np.ones(len(j))])
    t_off = truth[j] - a @ np.linalg.lstsq(a, truth[j], rcond=None)[0]
    m_off = own - a @ np.linalg.lstsq(a, own, rcond=None)[0]
    slope = np.sum(m_off * t_off) / np.sum(t_off**2)
    model = np.asarray(grid.model_centers()).reshape(-1, 2)[ok]
    print(
        f"  slope {slope:.3f}, correlation {np.corrcoef(m_off.ravel(), t_off.ravel())[0, 1]:.3f}, "
        f"RMS error {np.sqrt(np.mean((m_off - t_off) ** 2)):.3f} px against "
        f"{np.sqrt(np.mean(t_off**2)):.3f} px true; per-lens − true "
        f"{np.sqrt(np.mean((own - truth[j]) ** 2)):.3f} px, lattice model − true "
        f"{np.sqrt(np.mean((model - truth[j]) ** 2)):.3f} px; {ok.sum()} lenslets"
    )


SYNTHETIC = (  # (σ jitter, crop, kind, per-lens gain σ)
    (0.03, (14, 10), "rectangular", 0.0),
    (0.06, (14, 10), "rectangular", 0.0),
    (0.06, (40, 30), "rectangular", 0.0),
    (0.02, (40, 30), "rectangular", 0.05),
    (0.02, (40, 30), "hexagonal", 0.0),
    (0.02, (40, 30), "hexagonal", 0.05),
)


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--no-jitter", action="store_true", help="skip the synthetic jitter cases")
    ap.add_argument("--no-real", action="store_true", help="skip the real whites")
    args = ap.parse_args()
    print(machine())
    if not args.no_real:
        bench_real("urchin", 17.2)
        bench_real("letters", 48.0)
    if not args.no_jitter:
        for case in SYNTHETIC:
            jitter_slope(*case)


if __name__ == "__main__":
    main()
