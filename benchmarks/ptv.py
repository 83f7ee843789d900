"""Issue 16 acceptance: plenoptic particle tracking (PTV) against MART + PIV on the Section 5.2
vortex ring (``studies.StudyConfig``: 120² lenslets, 81 views, 0.15 mm voxels; one seeding
advected through ``--frames`` frames, no structure).

    python benchmarks/ptv.py [--small] [--frames 8] [--cluster 4] [--outlier-sigma 4]
        [--max-sigma-ratio 2] [--split] [--search 48] [--no-shake] [--keep DIR | --reuse DIR]
        [--robust-depth] [--median-test 2] [--bin-statistic mean|median|linear]
        [--bin-guide none|uv|uvw]

``--keep DIR`` stores the PTV particles and tracks; ``--reuse DIR`` relinks the stored
particles with the current linking and bins instead of fitting again (the MART + PIV rows are
recomputed). The truth enters only the error rows and the diagnosis (``_ptv_diagnose.py``).

Rows (std of the u, v, w error against the analytic ring, mm/frame | microlenses, on the
interior PIV vectors of the same frame pairs; tracks: their bins with at least one point):

* ideal: 3D PIV of Gaussian-particle volumes at the true positions (the paper's ideal solution);
* MART + PIV: the views → MART → 3D PIV (``flow``);
* tracks of the true positions: ``link_tracks`` + ``bin_tracks`` on the exact particles (what
  the linking, the track fit and the binning alone leave);
* PTV: ``track.reconstruct_tracks`` on the views (particle fit through the camera model, then
  linking and binning), with the MART + PIV field as the predictor of new particles and as the
  guide of the bins' ``--bin-guide`` components (each point's velocity carried to its bin centre
  by the field; ``track._bin_guide``); needs the one-frame fit (``track.locate_particles``),
  skipped with a note where it is missing;
* PTV, tracks alone: the same tracks binned without the guide.

Goal (issue 16): w error std of PTV ≤ 0.5× MART + PIV's, u and v no worse; the ratio is also
printed against MART + PIV's error at the same vectors the PTV bins fill (like with like).
"""

from __future__ import annotations

import argparse
import time

import numpy as np


def _errors(vel, points, ring, keep, pitch) -> dict:
    """Std of (vel − ring) over the ``keep`` mask, mm/frame and microlenses."""
    true = np.asarray(ring.velocity(points))
    err = (np.asarray(vel) - true)[keep]
    std = err.std(axis=0)
    return {"std_mm": std, "std_microlens": std / pitch, "n": int(err.shape[0])}


def _interior(shape) -> np.ndarray:
    m = np.zeros(shape, bool)
    m[1:-1, 1:-1, 1:-1] = True
    return m


def _row(name, r):
    cells = [f"{a:.4f} \\| {b:.3f}" for a, b in zip(r["std_mm"], r["std_microlens"], strict=True)]
    print(f"| {name} | {' | '.join(cells)} | {r['n']} |", flush=True)


def main():
    import _ptv_diagnose as diagnose
    import jax.numpy as jnp

    import lffsi_jax.track as track
    from lffsi_jax.flow import (
        FlowSeries,
        RayProjector,
        VolumeGrid,
        fit_geometry,
        flow_settings,
        mart,
        particle_volume,
        volume_piv,
    )
    from lffsi_jax.synth import VortexRing

    ap = argparse.ArgumentParser()
    ap.add_argument("--small", action="store_true", help="80² lenslets, 25 views, ±5×5×3 mm")
    ap.add_argument("--frames", type=int, default=8, help="frames of the tracked sequence")
    ap.add_argument(
        "--ppm",
        type=float,
        default=None,
        help="seeding as particles per microlens of the image (the paper's ring: 0.054; "
        "default: the study's 0.4 particles per mm³, 0.11 ppm at the default size)",
    )
    ap.add_argument(
        "--cluster", type=int, default=1, help="most particles fitted jointly (1: one by one)"
    )
    ap.add_argument(
        "--outlier-sigma",
        type=float,
        default=0.0,
        help="drop track points this many σ off their track's polynomial (0: off)",
    )
    ap.add_argument(
        "--max-sigma-ratio",
        type=float,
        default=0.0,
        help="link no particle whose 1σ exceeds this × its frame's median (0: off)",
    )
    ap.add_argument(
        "--max-intensity-ratio",
        type=float,
        default=1.5,
        help="drop fits brighter than this × the frame's median (merged pairs; 0: off)",
    )
    ap.add_argument(
        "--split",
        action="store_true",
        help="split a fit the cull flags into two particles where the views show two",
    )
    ap.add_argument(
        "--robust-depth",
        action="store_true",
        help="velocities from local fits weighted by a robust fit of each track's depth",
    )
    ap.add_argument(
        "--median-test",
        type=float,
        default=2.0,
        help="bin no point failing the normalised median test by this (0: off)",
    )
    ap.add_argument(
        "--bin-statistic",
        choices=("mean", "median", "linear"),
        default=None,
        help="a bin's value of its track points (default: TrackSettings'; linear: a local "
        "linear fit at its centre); the PTV and the true-position tracks alike",
    )
    ap.add_argument(
        "--bin-guide",
        choices=track.GUIDES,
        default=None,
        help="the bins' components the MART + PIV field carries from each point to its centre "
        "(default: TrackSettings'); the 'tracks alone' row is printed beside it",
    )
    ap.add_argument(
        "--search", type=int, default=0, help="depth-search samples before the fit (0: none)"
    )
    ap.add_argument(
        "--no-shake",
        action="store_true",
        help="new particles from each frame's own volume, fitted apart from the known ones",
    )
    ap.add_argument("--keep", help="save the PTV particles and tracks to this folder (npz)")
    ap.add_argument("--reuse", help="read them from a --keep folder instead of fitting again")
    args = ap.parse_args()
    cfg, camera, uv, pos, views = ring_case(args.small, args.frames, args.ppm)
    vs = (camera.lattice.n_t, camera.lattice.n_s)
    grid = VolumeGrid.from_bounds(cfg.volume, cfg.voxel)
    proj = RayProjector(camera)
    ring = VortexRing(
        (0.0, 0.0, 0.0), (1.0, 0.0, 0.0), cfg.ring_radius, cfg.ring_core, cfg.circulation
    )
    n = pos.shape[1]
    peak = 1.0 / (2 * np.pi * cfg.sigma_px**2)
    thr = cfg.threshold * cfg.noise * peak
    pitch = float(camera.object_pitch)
    print(
        f"{n} particles ({n / cfg.lenslets**2:.3f} ppm), {cfg.n_frames} frames, "
        f"grid {grid.shape}, {len(uv)} views of {vs}"
    )

    t = time.perf_counter()
    geom = fit_geometry(proj, grid, uv, vs)
    vols = [
        mart(
            geom,
            jnp.maximum(views[f] - thr, 0.0),
            iterations=cfg.iterations,
            relaxation=cfg.relaxation,
            views_per_block=cfg.views_per_block,
        ).volume
        for f in range(cfg.n_frames)
    ]
    fields = [volume_piv(vols[p], vols[p + 1], grid, cfg.windows, cfg.overlaps) for p in cfg.pairs]
    t_piv = time.perf_counter() - t
    ideal = [
        volume_piv(
            particle_volume(grid, pos[p]),
            particle_volume(grid, pos[p + 1]),
            grid,
            cfg.windows,
            cfg.overlaps,
        )
        for p in cfg.pairs
    ]
    f0 = fields[0]
    pts = np.asarray(f0.points())
    inner = _interior(pts.shape[:3])

    def piv_errors(fs, keep=None):
        vel = np.stack([np.asarray(f.velocity) for f in fs])
        keep = np.broadcast_to(inner, vel.shape[:4]) if keep is None else keep
        return _errors(vel, np.broadcast_to(pts, vel.shape), ring, keep, pitch)

    rows = {"ideal": piv_errors(ideal), "MART + PIV": piv_errors(fields)}

    def track_errors(bins):
        keep = (bins.count > 0) & inner[None]
        return _errors(bins.velocity, np.broadcast_to(pts, bins.velocity.shape), ring, keep, pitch)

    b = np.asarray(grid.bounds())
    inside = [np.asarray(p)[np.all((p >= b[:, 0]) & (p <= b[:, 1]), 1)] for p in np.asarray(pos)]
    true_tracks = track.link_tracks(inside, track.TrackSettings())
    stat = args.bin_statistic or track.TrackSettings().bin_statistic
    guided = args.bin_guide or track.TrackSettings().bin_guide
    rows["tracks of the true positions"] = track_errors(
        track.bin_tracks(true_tracks, f0, statistic=stat, guide=fields, guided=guided)
    )
    stats = {"tracks of the true positions": true_tracks.statistics(4)}
    t_ptv = None
    if hasattr(track, "locate_particles"):
        fs = flow_settings(
            camera,
            raw=False,
            n_views=len(uv),
            volume_mm=cfg.volume,
            voxel_mm=cfg.voxel,
            iterations=cfg.iterations,
            relaxation=cfg.relaxation,
            views_per_block=cfg.views_per_block,
            windows=cfg.windows,
            overlaps=cfg.overlaps,
            threshold=thr,
        )
        settings = track.tracking_settings(
            camera,
            raw=False,
            n_views=len(uv),
            locate=track.LocateSettings(
                cluster=args.cluster,
                search_samples=args.search,
                max_intensity_ratio=args.max_intensity_ratio,
                split=args.split,
            ),
            shake=not args.no_shake,
            link=track.TrackSettings(
                outlier_sigma=args.outlier_sigma,
                max_sigma_ratio=args.max_sigma_ratio,
                robust_depth=args.robust_depth,
                median_test=args.median_test,
                bin_statistic=stat,
                bin_guide=guided,
            ),
            **vars_of(fs),
        )
        series = FlowSeries(fields, grid, fs)
        t = time.perf_counter()
        if args.reuse:
            res = _load(args.reuse, settings, series)
            t_ptv = res.statistics["wall_s"]
        else:
            res = track.reconstruct_tracks(
                lambda i: np.asarray(views[i]), cfg.n_frames, uv, camera, settings, flow=series
            )
            t_ptv = time.perf_counter() - t
            if args.keep:
                _save(args.keep, res, t_ptv)
        bins = res.bins
        ml, mt = settings.link.min_length, settings.link.median_test
        opts = dict(min_length=ml, bounds=b, median_test=mt, statistic=stat)
        if bins is None:  # reused tracks: binned by the current code
            bins = track.bin_tracks(res.tracks, f0, guide=fields, guided=guided, **opts)
        rows["PTV (fit + tracks)"] = track_errors(bins)
        if guided != "none":
            alone = track.bin_tracks(res.tracks, f0, **opts)
            rows["PTV, tracks alone (--bin-guide none)"] = track_errors(alone)
        same = piv_errors(fields, (bins.count > 0) & inner[None])  # like with like

        def w_std(sub):
            bins = track.bin_tracks(sub, f0, guide=fields, guided=guided, **opts)
            return track_errors(bins)["std_mm"]

        truth = np.asarray(pos, float)
        diagnose.particle_report(res.fits, truth, pitch)
        diagnose.position_report(res.fits, truth, pitch)
        diagnose.report(res.tracks, truth, pitch, ml, w_std)

        def std_of(**kw):
            r = track_errors(
                track.bin_tracks(
                    res.tracks, f0, min_length=ml, bounds=b, guide=fields, guided=guided, **kw
                )
            )
            return r["std_mm"], r["n"]

        diagnose.bin_variants(res.tracks, std_of)
        stats["PTV (fit + tracks)"] = res.statistics
        std, med = _position_errors(res.positions, np.asarray(pos), pitch)
        print(
            f"PTV particles per frame {res.tracks.n_detected.tolist()} (true in the volume: "
            f"{[len(p) for p in inside]}); position error to the nearest true particle "
            f"(x, y, z), microlenses: std {std}, median |e| {med}"
        )
    else:
        print("PTV row skipped: lffsi_jax.track has no locate_particles (the fit is not merged)")
    print(
        f"\nstd of the velocity error, mm/frame | microlenses (1 microlens = {pitch:.3f} mm); "
        f"{len(cfg.pairs)} pairs"
    )
    print("| case | u | v | w | vectors |\n|---|---|---|---|---|")
    for name, r in rows.items():
        _row(name, r)
    ratio = rows.get("PTV (fit + tracks)", rows["tracks of the true positions"])["std_mm"]
    ratio = ratio / rows["MART + PIV"]["std_mm"]
    print(f"error std / MART + PIV's (u, v, w): {np.round(ratio, 3)}")
    if "PTV (fit + tracks)" in rows and same["n"]:
        ratio = rows["PTV (fit + tracks)"]["std_mm"] / same["std_mm"]
        print(
            f"… / MART + PIV's at the same {same['n']} vectors (u, v, w): {np.round(ratio, 3)} "
            f"(MART + PIV there: {np.round(same['std_mm'], 4)} mm/frame)"
        )
        alone = rows.get("PTV, tracks alone (--bin-guide none)")
        if alone is not None:
            print(
                f"tracks alone / MART + PIV's (u, v, w): all vectors "
                f"{np.round(alone['std_mm'] / rows['MART + PIV']['std_mm'], 3)}, at the same "
                f"vectors {np.round(alone['std_mm'] / same['std_mm'], 3)}"
            )
    for name, s in stats.items():
        print(
            f"{name}: {s['n_tracks']} tracks, mean length {s['mean_length']:.2f} frames, "
            f"unmatched {s['unmatched_fraction']:.3f}, ghosts {s['ghost_fraction']:.3f}"
        )
    print(f"wall: MART + PIV {t_piv:.0f} s" + (f", PTV {t_ptv:.0f} s" if t_ptv else ""))


def _save(folder, res, wall) -> None:
    """The PTV particles (per frame: position, intensity, σ, covariance, support) and tracks."""
    from pathlib import Path

    Path(folder).mkdir(parents=True, exist_ok=True)
    per = {}
    for t, f in enumerate(res.fits):
        for k in ("xyz", "intensity", "sigma_px", "covariance", "support"):
            per[f"{k}_{t}"] = np.asarray(getattr(f, k))
    np.savez(
        f"{folder}/ptv.npz",
        track_position=res.tracks.position,
        n_detected=res.tracks.n_detected,
        n_frames=len(res.fits),
        wall_s=wall,
        dropped=res.statistics.get("dropped_points", 0),
        **per,
    )


def _load(folder, settings, series):
    """A ``TrackResult`` from :func:`_save`'s file: the stored particles relinked by the current
    ``link_tracks`` with the same predictor (bins rebuilt by the caller's ``bin_tracks``)."""
    import lffsi_jax.track as track
    from lffsi_jax.track._particles import ParticleFit

    d = np.load(f"{folder}/ptv.npz")
    fits = []
    for t in range(int(d["n_frames"])):
        a = [d[f"{k}_{t}"] for k in ("xyz", "intensity", "sigma_px", "covariance", "support")]
        a += [np.zeros_like(a[1]), np.ones(len(a[0]), bool)]
        fits.append(ParticleFit(a[0], a[1], a[2], a[3], a[5], a[4], a[6]))
    s = settings.link
    pts = [np.asarray(f.xyz, float) for f in fits]
    std = [np.sqrt(np.diagonal(np.asarray(f.covariance, float), axis1=1, axis2=2)) for f in fits]
    pred = [track.field_predictor(f) for f in series.fields]
    tracks = track.link_tracks(pts, s, predictor=pred, sigmas=std)
    same = tracks.position.shape == d["track_position"].shape and np.allclose(
        tracks.position, d["track_position"], equal_nan=True
    )
    print(f"relinked the stored particles: {'the same' if same else 'NOT the same'} tracks")
    return track.TrackResult(
        tracks,
        None,
        [np.asarray(f.xyz, float) for f in fits],
        fits,
        {**tracks.statistics(s.min_length), "wall_s": float(d["wall_s"])},
        settings,
    )


def ring_case(small: bool, frames: int, ppm: float | None = None):
    """The study's config, camera, perspectives, true positions ``(frames, n, 3)`` mm and noisy
    views ``(frames, K, n_t, n_s)`` of the vortex ring (seeding 0, the same seeds every run);
    ``ppm``: particles per microlens of the image (those seeded in the volume and the 1 mm
    shell around it, all of which the views see), None: the study's density."""
    import jax
    import jax.numpy as jnp
    from _common import machine

    from lffsi_jax.flow import RayProjector
    from lffsi_jax.studies._vortex_ring import StudyConfig, _render, _trajectories
    from lffsi_jax.synth import VortexRing

    run = dict(seeding=0, n_frames=frames, pairs=tuple(range(frames - 1)))
    cfg = StudyConfig.small(**run) if small else StudyConfig(**run)
    if ppm is not None:
        shell = np.asarray(cfg.volume, float).reshape(3, 2) + np.array([[-1.0, 1.0]] * 3)
        run["density_mm3"] = ppm * cfg.lenslets**2 / np.prod(shell[:, 1] - shell[:, 0])
        cfg = StudyConfig.small(**run) if small else StudyConfig(**run)
    print(machine())
    print(f"config: {cfg}")
    camera, uv = cfg.camera(), cfg.uv()
    vs = (camera.lattice.n_t, camera.lattice.n_s)
    ring = VortexRing(
        (0.0, 0.0, 0.0), (1.0, 0.0, 0.0), cfg.ring_radius, cfg.ring_core, cfg.circulation
    )
    box = np.asarray(cfg.volume, float).reshape(3, 2) + np.array([[-1.0, 1.0]] * 3)
    n = round(cfg.density_mm3 * np.prod(box[:, 1] - box[:, 0]))
    kp, kt = jax.random.split(jax.random.key(0))
    pos = _trajectories(ring, kp, n, jnp.asarray(box), cfg.n_frames, 0).astype(jnp.float32)
    peak = 1.0 / (2 * np.pi * cfg.sigma_px**2)
    views = _render(
        RayProjector(camera),
        jnp.asarray(uv),
        jnp.arange(len(uv)),
        vs,
        pos,
        jnp.ones(pos.shape[:2]),
        jnp.arange(cfg.n_frames),
        kt,
        cfg.noise,
        peak,
        cfg.sigma_px,
    )
    return cfg, camera, uv, pos, views


def vars_of(settings) -> dict:
    """The fields of a ``FlowSettings`` as keyword overrides."""
    return {k: getattr(settings, k) for k in settings.__dataclass_fields__}


def _position_errors(found, truth, pitch) -> tuple[np.ndarray, np.ndarray]:
    """Std and median |·| of (found − nearest true particle) per axis, microlenses."""
    from scipy.spatial import cKDTree

    errs = []
    for f, p in enumerate(found):
        if len(p):
            _, j = cKDTree(truth[f]).query(p)
            errs.append(p - truth[f][j])
    e = np.concatenate(errs) if errs else np.zeros((0, 3))
    return np.round(e.std(axis=0) / pitch, 3), np.round(np.median(np.abs(e), 0) / pitch, 3)


if __name__ == "__main__":
    main()
