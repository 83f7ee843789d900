"""Issue 16, coverage of the per-particle 1σ (COVER, COVER2): every ``covariance`` kind of
``LocateSettings`` on the driver's own fits of the small vortex ring.

    python benchmarks/ptv_cover.py --record DIR [--frames 6]   # ptv.py --small --keep DIR,
                                                               # every fit's scene recorded
    python benchmarks/ptv_cover.py DIR                         # the coverage table

``--record`` runs ``ptv.py --small --frames N --keep DIR`` with each ``refine_particles`` call
of the tracking driver (``_shake``) recorded (its views, starts and fitted parameters of *all*
particles, kept or not) in ``DIR/calls.npz``. The analysis finds, per frame, the call whose
rows the driver kept and recomputes each kind's covariance at those parameters in that very
scene (``_refit.refit_covariance``; the fits do not depend on the kind: the linking's σ gates
are off by default), checked against the covariance the driver stored. Truth (the ring's
positions, seeds as ``ptv.ring_case``) enters only the coverage, binned by the fit's reduced
χ² against the frame's robust noise (``noise_level``: the ratio of the kinds "views" and
"sandwich")."""

from __future__ import annotations

import argparse
import sys

import numpy as np

KINDS = ("views", "sandwich", "cr3", "noise", "neighbours")


def record(folder: str, frames: int) -> None:
    """``ptv.py --small --frames`` ``frames`` ``--keep folder`` with the driver's fits recorded."""
    import ptv

    import lffsi_jax.track._shake as shake

    calls, orig = [], shake.refine_particles

    def rec(views, uv, projector, xyz0, settings, **kw):
        fit = orig(views, uv, projector, xyz0, settings, **kw)
        calls.append(
            {
                "views": np.asarray(views),
                "xyz0": np.asarray(xyz0),
                **{k: np.asarray(getattr(fit, k)) for k in ("xyz", "intensity", "sigma_px")},
                **{k: np.asarray(getattr(fit, k)) for k in ("covariance", "valid")},
            }
        )
        return fit

    shake.refine_particles = rec
    sys.argv = ["ptv.py", "--small", "--frames", str(frames), "--keep", folder]
    ptv.main()
    flat = {f"{k}_{i}": v for i, c in enumerate(calls) for k, v in c.items()}
    np.savez(f"{folder}/calls.npz", n=len(calls), **flat)
    print(f"recorded {len(calls)} calls of refine_particles in {folder}/calls.npz")


def _call_of(calls, n, xyz):
    """Index of the recorded call whose fitted rows hold every row of ``xyz``, and the rows."""
    for i in range(n - 1, -1, -1):
        got = calls[f"xyz_{i}"]
        if len(got) < len(xyz):
            continue
        eq = np.all(got[None, :, :] == xyz[:, None, :], axis=-1)  # (kept, call rows)
        if np.all(eq.any(1)):
            return i, eq.argmax(1)
    raise ValueError(f"no recorded call holds the {len(xyz)} kept rows")


def analyse(folder: str) -> None:
    import jax.numpy as jnp
    from _ptv_diagnose import labels
    from ptv import ring_case

    from lffsi_jax.flow import RayProjector
    from lffsi_jax.track import LocateSettings
    from lffsi_jax.track._covariance import noise_level
    from lffsi_jax.track._model import scene
    from lffsi_jax.track._particles import ParticleFit
    from lffsi_jax.track._refit import refit_covariance

    kept, calls = np.load(f"{folder}/ptv.npz"), np.load(f"{folder}/calls.npz")
    n_frames, n_calls = int(kept["n_frames"]), int(calls["n"])
    cfg, camera, uv, pos, _ = ring_case(True, n_frames)
    proj, uv = RayProjector(camera), jnp.asarray(uv)
    pitch = float(camera.object_pitch)
    # as ptv.py's driver road: cull at 1.5, no cluster, no search, no split
    base = dict(max_intensity_ratio=1.5)
    err, sig, chi = [], {k: [] for k in KINDS}, []
    for t in range(n_frames):
        xyz = kept[f"xyz_{t}"]
        c, rows = _call_of(calls, n_calls, xyz)
        g = {k: calls[f"{k}_{c}"] for k in ("xyz", "intensity", "sigma_px")}
        n = len(g["xyz"])
        fit = ParticleFit(
            g["xyz"], g["intensity"], g["sigma_px"], calls[f"covariance_{c}"], np.zeros(n),
            np.zeros(n, np.int32), calls[f"valid_{c}"],
        )  # fmt: skip
        views, xyz0 = calls[f"views_{c}"], calls[f"xyz0_{c}"]
        q = jnp.asarray(np.c_[g["xyz"], g["intensity"], g["sigma_px"]])
        total = scene(q, jnp.asarray(views), uv, proj, LocateSettings(**base), 1)[1]
        noise = float(noise_level(jnp.asarray(views) - total))
        covs = {}
        for k in KINDS:
            s = LocateSettings(covariance=k, **base)
            covs[k] = np.asarray(refit_covariance(views, uv, proj, xyz0, fit, s))[rows]
        chi.append(covs["views"][:, 2, 2] / covs["sandwich"][:, 2, 2])  # max(χ²_ν, 1)
        stored = kept[f"covariance_{t}"]
        same = np.max(np.abs(covs["views"][:, 2, 2] / stored[:, 2, 2] - 1))
        lab = labels(xyz.astype(float), np.asarray(pos[t], float), 0.5 * pitch)
        ok = lab >= 0
        known = cfg.noise / (2 * np.pi * cfg.sigma_px**2)
        print(
            f"frame {t}: call {c}, {len(xyz)} kept of {len(g['xyz'])} fitted, {ok.sum()} "
            f"matched; noise σ {noise:.5f} (render {known:.5f});"
            f" 'views' recomputed / stored z variance: max |ratio − 1| {same:.1e}",
            flush=True,
        )
        err.append(xyz[ok] - np.asarray(pos[t], float)[lab[ok]])
        chi[-1] = chi[-1][ok]
        for k in KINDS:
            sig[k].append(np.sqrt(np.diagonal(covs[k], axis1=1, axis2=2))[ok])
    e, chi = np.concatenate(err), np.concatenate(chi)
    pct = np.round(np.percentile(chi, [10, 50, 90]), 1)
    print(f"matched {len(e)}; max(χ²_ν, 1) 10/50/90 %: {pct}")
    print("| covariance | coverage x y z % | RMS z-score x y z |\n|---|---|---|")
    for k in KINDS:
        z = np.abs(e) / np.concatenate(sig[k])
        cov, rms = np.round(100 * np.mean(z <= 1, 0), 1), np.round(np.sqrt(np.mean(z**2, 0)), 2)
        print(f"| {k} | {cov} | {rms} |")
    print("| max(χ²_ν, 1) | n | " + " | ".join(KINDS) + " |\n" + "|---" * (len(KINDS) + 2) + "|")
    for lo, hi in ((0, 1.5), (1.5, 10), (10, 100), (100, np.inf)):
        sel = (chi >= lo) & (chi < hi)
        if sel.any():
            cells = [
                str(np.round(100 * np.mean(np.abs(e[sel]) <= np.concatenate(sig[k])[sel], 0)))
                for k in KINDS
            ]
            print(f"| {lo:g}–{hi:g} | {sel.sum()} | " + " | ".join(cells) + " |")


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("dir", help="the folder of ptv.py --keep and the recorded calls")
    ap.add_argument("--record", action="store_true", help="run ptv.py and record its fits")
    ap.add_argument("--frames", type=int, default=6)
    args = ap.parse_args()
    if args.record:
        record(args.dir, args.frames)
    else:
        analyse(args.dir)


if __name__ == "__main__":
    main()
