"""The paper's Fig. 7 flow study on a reduced size: standard deviation of the u, v, w error
against the analytic Gaussian vortex ring for the ideal solution (Gaussian-particle volumes at
the true positions), flow without structure (MART of particle views) and flow with structure
(particle + speckled-plate views → POD separation → MART), all followed by the same 3D PIV.

    python benchmarks/vortex_ring.py [--small] [--out benchmarks/results/vortex_ring.json]

Paper (Section 5.2.2): w error considerably larger than u, v; the structure raises the error by
less than 16 % (less than 0.3 microlenses).
"""

from __future__ import annotations

import argparse
import json
import time

import numpy as np


def _bootstrap_increase(a, b, n=2000, seed=0):
    """95 % interval of std(b)/std(a) − 1 per component, resampling vectors jointly (paired)."""
    rng = np.random.default_rng(seed)
    idx = rng.integers(0, a.shape[0], (n, a.shape[0]))
    r = b[idx].std(axis=1) / a[idx].std(axis=1) - 1
    return np.percentile(r, [2.5, 97.5], axis=0)


def main():
    import jax
    from tomo import machine

    from lffsi_jax.studies import StudyConfig, run_study

    ap = argparse.ArgumentParser()
    ap.add_argument("--small", action="store_true", help="smaller volume, 25 views, fewer frames")
    ap.add_argument("--out", default=None)
    args = ap.parse_args()
    if args.small:
        cfg = StudyConfig.small(
            pod_views=5, n_frames=120, plate_period=24, pairs=(50, 60), plate_z=(4.0, 6.0)
        )
    else:
        cfg = StudyConfig()
    print(machine())
    print(f"config: {cfg}")
    t = time.perf_counter()
    res = run_study(cfg, jax.random.key(0))
    wall = time.perf_counter() - t
    pitch = float(cfg.camera().object_pitch)
    cases = [c for c in ("ideal", "without_structure", "with_structure") if c in res]
    print(
        "\nstd of the velocity error, mm/frame | microlenses (1 microlens = "
        f"{pitch:.3f} mm), {wall:.0f} s total"
    )
    print("| case | u | v | w | valid | MART Q |\n|---|---|---|---|---|---|")
    for case in cases:
        r = res[case]
        cells = [
            f"{m:.4f} \\| {ml:.3f}" for m, ml in zip(r["std_mm"], r["std_microlens"], strict=True)
        ]
        q = f"{r['mart_quality']:.3f}" if "mart_quality" in r else "–"
        print(f"| {case.replace('_', ' ')} | {' | '.join(cells)} | {r['valid']:.2f} | {q} |")
    print(
        f"{res['ideal']['n_vectors']} interior vectors over {len(cfg.pairs)} pairs; "
        f"true rms velocity (u, v, w): {np.round(res['ideal']['true_rms_mm'], 4)} mm/frame"
    )
    out = {
        "machine": machine(),
        "wall_s": wall,
        "config": dict(vars(cfg)),
        "results": {
            c: {k: np.asarray(v).tolist() for k, v in r.items() if k != "err_mm"}
            for c, r in res.items()
        },
    }
    if "with_structure" in res and "without_structure" in res:
        ea, eb = res["without_structure"]["err_mm"], res["with_structure"]["err_mm"]
        a, b = ea.std(axis=0), eb.std(axis=0)
        inc = b / a - 1
        tot = np.linalg.norm(b) / np.linalg.norm(a) - 1
        lo, hi = _bootstrap_increase(ea, eb)
        dml = (b - a) / pitch
        added = (eb - ea).std(axis=0) / pitch
        w_ok = all(
            res[c]["std_mm"][2] > max(res[c]["std_mm"][:2])
            for c in ("without_structure", "with_structure")
        )
        w_over_uv = {
            c: res[c]["std_mm"][2] / max(res[c]["std_mm"][:2])
            for c in ("without_structure", "with_structure")
        }
        out["increase"] = {
            "per_component": inc.tolist(),
            "ci95_low": lo.tolist(),
            "ci95_high": hi.tolist(),
            "total": float(tot),
            "microlens": dml.tolist(),
            "added_std_microlens": added.tolist(),
        }
        print("\n| paper statement (Section 5.2.2) | here |\n|---|---|")
        print(
            "| w error considerably larger than u, v (tomographic cases) | "
            f"{'yes' if w_ok else 'NO'}: w/max(u, v) = {w_over_uv['without_structure']:.2f} "
            f"without, {w_over_uv['with_structure']:.2f} with structure |"
        )
        print(
            "| structure raises the error in u, v, w | "
            + ", ".join(
                f"{c} {100 * i:+.1f} % [{100 * lo_:+.1f}, {100 * hi_:+.1f}]"
                for c, i, lo_, hi_ in zip("uvw", inc, lo, hi, strict=True)
            )
            + " |"
        )
        print(
            f"| increase < 16 % | {'yes' if np.all(inc < 0.16) else 'NO'}: max "
            f"{100 * np.max(inc):+.1f} % (|std| {100 * tot:+.1f} %) |"
        )
        print(
            "| increase < 0.3 microlenses | "
            f"{'yes' if np.all(dml < 0.3) else 'NO'}: max {np.max(dml):+.3f} |"
        )
        print(
            f"| (extra) std of with − without field, microlenses | u {added[0]:.3f}, v "
            f"{added[1]:.3f}, w {added[2]:.3f} |"
        )
        pod = res["pod"]
        print(
            f"POD: {pod['surface_modes']} surface modes (rule {cfg.pod_rule!r}); "
            f"{pod['distinct_depths']} distinct plate depths; σ_i/σ_1 = "
            f"{np.round(pod['sigma_head'][:6], 4)}; separated vs structure-free views Q = "
            f"{pod['view_quality']:.4f}, intensity ratio {pod['intensity_ratio']:.3f}"
        )
    if args.out:
        with open(args.out, "w") as f:
            json.dump(out, f, indent=1, default=float)


if __name__ == "__main__":
    main()
