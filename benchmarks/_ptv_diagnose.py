"""Where the w error of the tracked ring comes from (``ptv.py``): every track point is labelled by
its nearest true particle within half a microlens laterally, and the tracks are classed as
clean (one identity throughout), swapped (identities change) or ghost-containing (a point with
no true particle near it). Truth enters only here, never the tracking."""

from __future__ import annotations

import numpy as np
from scipy.spatial import cKDTree

CLASSES = ("clean", "swapped", "ghost")


def labels(points: np.ndarray, truth: np.ndarray, lateral_mm: float) -> np.ndarray:
    """(N,) index of the true particle (of ``truth (M, 3)``) nearest in 3D among those within
    ``lateral_mm`` laterally of each of ``points (N, 3)`` mm, or -1 (NaN rows: -2)."""
    out = np.full(len(points), -2)
    ok = np.all(np.isfinite(points), axis=1)
    near = cKDTree(truth[:, :2]).query_ball_point(points[ok, :2], lateral_mm)
    lab = []
    for p, cand in zip(points[ok], near, strict=True):
        cand = np.asarray(cand, int)
        if cand.size == 0:
            lab.append(-1)
        else:
            lab.append(int(cand[np.argmin(np.linalg.norm(truth[cand] - p, axis=1))]))
    out[ok] = lab
    return out


def track_labels(position: np.ndarray, truth: np.ndarray, lateral_mm: float) -> np.ndarray:
    """(n_tracks, n_frames) labels of every track point (see :func:`labels`)."""
    return np.stack(
        [labels(position[:, t], truth[t], lateral_mm) for t in range(position.shape[1])], 1
    )


def classify(lab: np.ndarray) -> np.ndarray:
    """(n_tracks,) class index into ``CLASSES`` of tracks with labels ``(n_tracks, n_frames)``."""
    present = lab > -2
    ghost = np.any(lab == -1, axis=1)
    first = np.where(present, lab, -3).max(axis=1)
    swapped = np.any(present & (lab != first[:, None]), axis=1) & ~ghost
    return np.where(ghost, 2, np.where(swapped, 1, 0))


def z_errors(position: np.ndarray, lab: np.ndarray, truth: np.ndarray, keep: np.ndarray):
    """z error (mm) of the points of the tracks ``keep`` (n_tracks,) against their label."""
    e = []
    for t in range(position.shape[1]):
        m = keep & (lab[:, t] >= 0)
        e.append(position[m, t, 2] - truth[t][lab[m, t], 2])
    return np.concatenate(e)


def report(tracks, truth, pitch, min_length, w_std) -> dict:
    """Print the per-class counts, the clean points' z error (ml) and the w error std of the
    bins of all tracks against clean-only tracks; ``w_std(Tracks) -> (3,) std mm/frame``."""

    lab = track_labels(tracks.position, truth, 0.5 * pitch)
    cls = classify(lab)
    long = tracks.lengths() >= min_length
    counts = {
        c: (int(np.sum(cls == i)), int(np.sum((cls == i) & long))) for i, c in enumerate(CLASSES)
    }
    print("track classes (all | ≥ min_length):", counts)
    ez = z_errors(tracks.position, lab, truth, cls == 0) / pitch
    print(
        f"clean points' z error, ml: std {ez.std():.3f}, median |e| {np.median(np.abs(ez)):.3f}"
        f", n {ez.size}"
    )
    out = {"counts": counts, "z_clean_std_ml": float(ez.std())}
    for name, keep in (("all", np.ones_like(long)), ("clean", cls == 0), ("no ghost", cls < 2)):
        out[name] = w_std(tracks.subset(keep))
        print(f"bins of {name} tracks: error std u, v, w mm/frame {np.round(out[name], 4)}")
    return out


def particle_report(fits, truth, pitch) -> None:
    """Print, per frame's kept particles (``ParticleFit`` rows), how many have no true particle
    within half a microlens laterally (ghosts) and the support (views) of ghosts and of real."""
    sup_g, sup_r, n_g, n = [], [], 0, 0
    for t, f in enumerate(fits):
        lab = labels(np.asarray(f.xyz, float), truth[t], 0.5 * pitch)
        s = np.asarray(f.support)
        sup_g.append(s[lab == -1])
        sup_r.append(s[lab >= 0])
        n_g, n = n_g + int(np.sum(lab == -1)), n + len(lab)
    g, r = np.concatenate(sup_g), np.concatenate(sup_r)
    print(f"particles: {n}, ghosts (no truth within 0.5 ml laterally) {n_g} ({n_g / n:.1%})")
    for name, s in (("ghosts", g), ("real", r)):
        if s.size:
            q = np.percentile(s, [10, 50, 90])
            print(f"  support of {name}: 10/50/90 % {q} views")


VARIANTS = (
    ("mean", "equal", 0.0, 0.0),
    ("mean", "equal", 0.0, 2.0),
    ("mean", "equal", 0.0, 3.0),
    ("mean", "inverse_variance", 0.0, 0.0),
    ("mean", "inverse_variance", 0.0, 2.0),
    ("median", "equal", 0.0, 0.0),
    ("median", "inverse_variance", 0.0, 0.0),
    ("mean", "equal", 4.0, 0.0),
    ("mean", "inverse_variance", 4.0, 0.0),
    ("median", "inverse_variance", 4.0, 0.0),
)


def bin_variants(tracks, std_of) -> None:
    """Print the error std of the bins of each (statistic, weights, max_chi2, median_test) in
    ``VARIANTS``; ``std_of(**bin_tracks options) -> ((3,) std mm/frame, bins used)``."""
    print("| statistic | weights | max_chi2 | median_test | u | v | w | bins |")
    print("|---|---|---|---|---|---|---|---|")
    for stat, w, gate, mt in VARIANTS:
        if tracks.sigma is None and (w != "equal" or gate > 0):
            continue
        std, n = std_of(statistic=stat, weights=w, max_chi2=gate, median_test=mt)
        cells = " | ".join(f"{x:.4f}" for x in std)
        print(f"| {stat} | {w} | {gate:g} | {mt:g} | {cells} | {n} |")


def position_report(fits, truth, pitch, z_max: float = 10.0) -> dict:
    """Print the kept particles' position error against their labelled true particle (within
    half a microlens laterally): per axis the robust σ (1.4826 × MAD), std and median |e| in
    microlenses, the z σ at |z| ≤ ``z_max`` mm, and the fraction of errors within the fit's own
    1σ (the goal: 68 ± 5 %)."""
    err, std, z = [], [], []
    for t, f in enumerate(fits):
        xyz = np.asarray(f.xyz, float)
        lab = labels(xyz, truth[t], 0.5 * pitch)
        ok = lab >= 0
        err.append(xyz[ok] - truth[t][lab[ok]])
        std.append(np.sqrt(np.diagonal(np.asarray(f.covariance, float), axis1=1, axis2=2))[ok])
        z.append(truth[t][lab[ok], 2])
    e, s, z = np.concatenate(err) / pitch, np.concatenate(std) / pitch, np.concatenate(z)
    mad = 1.4826 * np.median(np.abs(e - np.median(e, 0)), 0)
    near = np.abs(z) <= z_max
    ez = e[near, 2]
    cover = np.mean(np.abs(e) <= s, axis=0)
    out = {
        "matched": len(e),
        "sigma_ml": mad,
        "std_ml": e.std(0),
        "z_sigma_near_ml": 1.4826 * np.median(np.abs(ez - np.median(ez))),
        "coverage": cover,
    }
    print(
        f"matched particles {len(e)}: error σ (MAD) x y z {np.round(mad, 3)} ml, std "
        f"{np.round(e.std(0), 3)}, median |e| {np.round(np.median(np.abs(e), 0), 3)}; z σ at "
        f"|z| ≤ {z_max:g} mm {out['z_sigma_near_ml']:.3f} ml ({near.sum()} particles); 1σ "
        f"coverage x y z {np.round(100 * cover, 1)} %"
    )
    return out
