"""Issue 16, coverage of the per-particle 1σ (COVER): on the stored fits of a ``ptv.py --keep``
run, each kept particle's error against its labelled true particle (``_ptv_diagnose.labels``)
and its 1σ, binned by the fit's reduced χ² (its patch residual against the frame's pixel noise
σ: the known one of the render and the robust one the fit estimates, ``noise_level``) and by
the nearest other kept particle's image distance (min over the views, px).

    python benchmarks/ptv_cover.py DIR [--small] [--frames 8]

The views are rendered again with the run's seeds (``ptv.ring_case``); the truth enters only
the coverage, never the χ²."""

from __future__ import annotations

import argparse

import jax
import jax.numpy as jnp
import numpy as np
from _ptv_diagnose import labels
from ptv import ring_case

from lffsi_jax.flow import RayProjector
from lffsi_jax.track import LocateSettings
from lffsi_jax.track._covariance import noise_level
from lffsi_jax.track._fit import _all_st, _finish, _scales
from lffsi_jax.track._model import scene

NOISE = LocateSettings(covariance="noise")


def frame_chi2(views, uv, proj, xyz, inten, sig, settings):
    """(N,) residual RSS and dof of each stored particle's patch, the frame's robust noise σ,
    the fit's covariance at the stored parameters and the nearest image distance (px)."""
    xyz, inten = jnp.asarray(xyz), jnp.asarray(inten)
    scales = jax.vmap(lambda p, i: _scales(proj, uv, p, 1, i, settings.sigma_px))(xyz, inten)
    q = jnp.concatenate([xyz, inten[:, None], jnp.asarray(sig)[:, None]], 1)
    dup = jnp.zeros(len(xyz), bool)
    fit = _finish(q, views, uv, proj, scales, settings, 1, dup, None, cull=False)
    st, total = scene(q, views, uv, proj, settings, 1)
    w = 2 * settings.radius + 1
    m = jnp.float32(len(uv) * w * w)  # the ring's particles lie inside every view
    rss = np.asarray(fit.residual) ** 2 * float(m)
    st = np.asarray(_all_st(proj, uv, xyz, 1))  # (N, K, 2)
    d = np.linalg.norm(st[:, None] - st[None], axis=-1).min(-1)
    np.fill_diagonal(d, np.inf)
    noise = _finish(q, views, uv, proj, scales, NOISE, 1, dup, None, cull=False).covariance
    est = float(noise_level(views - total))
    return rss, float(m) - 5.0, est, fit.covariance, np.asarray(noise), d.min(1)


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("dir", help="a ptv.py --keep folder")
    ap.add_argument("--small", action="store_true")
    ap.add_argument("--frames", type=int, default=8)
    args = ap.parse_args()
    cfg, camera, uv, pos, views = ring_case(args.small, args.frames)
    proj, uv = RayProjector(camera), jnp.asarray(uv)
    pitch = float(camera.object_pitch)
    known = cfg.noise / (2 * np.pi * cfg.sigma_px**2)
    d = np.load(f"{args.dir}/ptv.npz")
    settings = LocateSettings()
    cols = []
    for t in range(int(d["n_frames"])):
        xyz, cov = d[f"xyz_{t}"], d[f"covariance_{t}"]
        rss, dof, est, cov_now, cov_noise, near = frame_chi2(
            views[t], uv, proj, xyz, d[f"intensity_{t}"], d[f"sigma_px_{t}"], settings
        )
        truth = np.asarray(pos[t], float)
        lab = labels(xyz.astype(float), truth, 0.5 * pitch)
        ok = lab >= 0
        e = xyz[ok] - truth[lab[ok]]
        s = np.sqrt(np.diagonal(cov, axis1=1, axis2=2))[ok]
        same = np.median(np.abs(np.asarray(cov_now)[:, 2, 2] / cov[:, 2, 2] - 1))
        print(
            f"frame {t}: noise σ known {known:.5f}, estimated {est:.5f}; z variance of the "
            f"refit / stored: median |ratio − 1| {same:.3f}"
        )
        sn = np.sqrt(np.diagonal(cov_noise, axis1=1, axis2=2))[ok]
        sv = np.sqrt(np.diagonal(np.asarray(cov_now), axis1=1, axis2=2))[ok]
        chi_k, chi_e = rss[ok] / dof / known**2, rss[ok] / dof / est**2
        cols.append(np.column_stack([e, s, chi_k, chi_e, near[ok], sn / s, sv / s]))
    c = np.concatenate(cols)
    e, s, chi_k, chi_e, near = c[:, :3], c[:, 3:6], c[:, 6], c[:, 7], c[:, 8]
    r_noise, r_views = c[:, 9:12], c[:, 12:15]
    print(
        f"matched {len(c)}; reduced χ² (known noise) 10/50/90 % "
        f"{np.round(np.percentile(chi_k, [10, 50, 90]), 2)}, (estimated) "
        f"{np.round(np.percentile(chi_e, [10, 50, 90]), 2)}"
    )

    def cover(sel, scale):
        scale = scale if scale.ndim == 2 else scale[:, None]
        return np.round(100 * np.mean(np.abs(e[sel]) <= s[sel] * scale[sel], 0), 1)

    one = np.ones(len(c))
    rows = [
        ("stored (views)", one),
        ("× max(χ²,1), known noise", np.sqrt(np.maximum(chi_k, 1))),
        ("× max(χ²,1), estimated noise", np.sqrt(np.maximum(chi_e, 1))),
    ]
    rows += [("refit (views × max(χ²,1): the library)", r_views)]
    rows += [("refit, s²(JᵀJ)⁻¹ (noise kind)", r_noise)]
    rows += [("refit, max(views, noise kind)", np.maximum(r_views, r_noise))]
    print("| 1σ | coverage x y z % | median |e_z|/σ_z |\n|---|---|---|")
    for name, k in rows:
        k = k if k.ndim == 2 else k[:, None]
        med = np.median(np.abs(e[:, 2]) / (s[:, 2] * k[:, -1]))
        print(f"| {name} | {cover(slice(None), k)} | {med:.2f} |")
    print("| bin | n | stored x y z % | χ²-scaled (estimated noise) x y z % |\n|---|---|---|---|")
    k = np.sqrt(np.maximum(chi_e, 1))
    for lo, hi in ((0, 1.5), (1.5, 3), (3, 10), (10, np.inf)):
        sel = (chi_e >= lo) & (chi_e < hi)
        if sel.any():
            print(f"| χ² {lo:g}–{hi:g} | {sel.sum()} | {cover(sel, one)} | {cover(sel, k)} |")
    for lo, hi in ((0, 2), (2, 4), (4, 7), (7, np.inf)):
        sel = (near >= lo) & (near < hi)
        if sel.any():
            print(
                f"| nearest {lo:g}–{hi:g} px | {sel.sum()} | {cover(sel, one)} | {cover(sel, k)} |"
            )


if __name__ == "__main__":
    main()
