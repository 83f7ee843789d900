"""Accuracy against the synthetic truth and ``report.md`` (with the paper's numbers)."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import xarray as xr

from lffsi_jax.pipeline import _files as F

PAPER = {  # Section 5 of the paper (values quoted in its text)
    "surface_std_microlens": "0.12 (no particles, flat plate); ≈ 0.5 with particles (Fig. 7b)",
    "velocity_std": "w error ≫ u, v; < 0.3 microlens (16 %) increase with the structure (Fig. 7a)",
    "pod": "q*, SSIM > 0.9 for particle images, > 0.8 for surface images (Table 3)",
}


def accuracy(
    ds: xr.Dataset, inp, out: Path, camera, k_modes: int, ideal=None, ideal_pairs: int = 5
) -> dict:
    """Surface depth error (mm, microlenses), velocity error std u/v/w (mm/frame, microlenses)
    and POD q*/SSIM of the particle images, against the truth of a synthetic data set (empty
    dict for real data).

    ideal: ``ideal(pos_a, pos_b) → velocity (nz, ny, nx, 3)`` mm/frame on the run's vector grid,
    the paper's "ideal solution" (the same PIV on volumes of Gaussian particles at the true
    positions): its error, over ``ideal_pairs`` evenly spaced pairs, is reported beside the
    run's (``ideal_{u,v,w}_std_*``) — what the cross-correlation alone leaves."""
    import jax.numpy as jnp

    if inp.truth is None or not Path(inp.truth).is_file():
        return {}
    from lffsi_jax.io.stacks import open_stack
    from lffsi_jax.io.tiff import read_tiff
    from lffsi_jax.separate import q_star, ssim
    from lffsi_jax.synth import VortexRing

    ml = float(camera.object_pitch)
    truth = xr.open_dataset(inp.truth, engine="h5netcdf")
    summary: dict = {"object_pitch_mm": ml, "pod_modes": k_modes}
    # surface: every valid point against the true height at its (x, y)
    from scipy.interpolate import RegularGridInterpolator

    est, true_z = [], []
    for k in ds.frame.values:
        p = ds.surface_points.values[k][ds.surface_point_valid.values[k].astype(bool)]
        if not p.size:
            continue
        ht = np.asarray(truth.surface_height.values[k], np.float64)
        interp = RegularGridInterpolator(
            (truth.y.values, truth.x.values), ht, bounds_error=False, fill_value=np.nan
        )
        zt = interp(p[:, [1, 0]])
        ok = np.isfinite(zt)
        est.append(p[ok, 2])
        true_z.append(zt[ok])
    if est and np.concatenate(est).size:
        zs, zt = np.concatenate(est), np.concatenate(true_z)
        e, flat = zs - zt, zs.mean() - zt  # the trivial baseline: a flat plane at the mean depth
        summary.update(
            {
                "surface_points": int(e.size),
                "surface_bias_mm": float(e.mean()),
                "surface_std_mm": float(e.std()),
                "surface_std_microlens": float(e.std() / ml),
                "surface_rms_mm": float(np.sqrt((e**2).mean())),
                "surface_flat_rms_mm": float(np.sqrt((flat**2).mean())),
            }
        )
    # flow: interior fluid vectors against the analytic vortex ring (mm/frame)
    if "vortex_radius_mm" in truth.attrs:
        a = truth.attrs
        ring = VortexRing(
            tuple(a["vortex_center_mm"]),
            tuple(a["vortex_axis"]),
            float(a["vortex_radius_mm"]),
            float(a["vortex_core_mm"]),
            float(a["vortex_circulation_mm2_per_frame"]),
        )
        z, y, x = np.meshgrid(ds.z.values, ds.y.values, ds.x.values, indexing="ij")
        pts = jnp.asarray(np.stack([x, y, z], -1), jnp.float32)
        true = np.asarray(ring.velocity(pts.reshape(-1, 3))).reshape(*x.shape, 3)
        fr = float(ds.attrs["frame_rate_hz"])
        inner = tuple(
            slice(1, -1) if m >= 4 else slice(None) for m in true.shape[:3]
        )  # drop edge vectors

        def errors(est):
            d = (est - true)[inner].reshape(-1, 3)
            return d[np.all(np.isfinite(d), 1)]

        e = np.concatenate(
            [errors(np.stack([ds[c].values[p] for c in "uvw"], -1) / fr) for p in ds.pair.values]
        )
        if e.size:
            std, bias = e.std(0), e.mean(0)
            zero = np.concatenate(
                [errors(np.zeros_like(true)) for _ in ds.pair.values]
            )  # the trivial baseline
            summary.update(
                {
                    f"{c}_zero_rms_mm_per_frame": float(np.sqrt((zero[:, i] ** 2).mean()))
                    for i, c in enumerate("uvw")
                }
            )
            summary.update(
                {
                    "velocity_vectors": int(e.shape[0]),
                    **{
                        f"{c}_rms_mm_per_frame": float(np.sqrt((e[:, i] ** 2).mean()))
                        for i, c in enumerate("uvw")
                    },
                    **{f"{c}_std_mm_per_frame": float(std[i]) for i, c in enumerate("uvw")},
                    **{f"{c}_bias_mm_per_frame": float(bias[i]) for i, c in enumerate("uvw")},
                    **{f"{c}_std_microlens": float(std[i] / ml) for i, c in enumerate("uvw")},
                    "true_speed_rms_mm_per_frame": float(np.sqrt((true**2).sum(-1).mean())),
                }
            )
        if ideal is not None and "particle_position" in truth and ds.pair.size:
            pos = truth.particle_position.values
            pairs = np.unique(
                np.linspace(0, ds.pair.size - 1, min(ideal_pairs, ds.pair.size)).round().astype(int)
            )
            ei = np.concatenate([errors(np.asarray(ideal(pos[p], pos[p + 1]))) for p in pairs])
            if ei.size:
                std = ei.std(0)
                summary.update(
                    {
                        "ideal_pairs": int(pairs.size),
                        **{
                            f"ideal_{c}_rms_mm_per_frame": float(np.sqrt((ei[:, i] ** 2).mean()))
                            for i, c in enumerate("uvw")
                        },
                        **{
                            f"ideal_{c}_std_mm_per_frame": float(std[i])
                            for i, c in enumerate("uvw")
                        },
                        **{
                            f"ideal_{c}_std_microlens": float(std[i] / ml)
                            for i, c in enumerate("uvw")
                        },
                    }
                )
    # POD: separated particle frames against the noise-free particle images; the "floor" is the
    # same score of the particle image plus the frame's own sensor noise (raw − particles −
    # surface − dark level), the best any separation of these frames can reach
    tp, ts = Path(inp.truth).parent / "particles", Path(inp.truth).parent / "surface"
    if tp.is_dir():
        est = open_stack(out / "separation" / "particles.tif")
        from lffsi_jax.pipeline._inputs import frame_files

        raws = frame_files(Path(inp.frames))
        dark = float(read_tiff(inp.dark).mean()) if inp.dark is not None else 0.0

        def score(
            t, e
        ):  # (q*, SSIM) of an estimate e against the truth t (data range traced: no recompile)
            return (
                float(q_star(jnp.asarray(t), jnp.asarray(e))),
                float(
                    ssim(
                        jnp.asarray(t),
                        jnp.asarray(e),
                        data_range=jnp.float32(float(t.max()) or 1.0),
                    )
                ),
            )

        sep, floor, raw_scores = [], [], []
        for k in range(est.n_frames):
            t = read_tiff(tp / f"frame_{k:05d}.tif").astype(np.float32)
            sep.append(score(t, est.read_frames(k, k + 1)[0].astype(np.float32)))
            if len(raws) == est.n_frames:  # the trivial baseline: the unseparated frame
                raw = read_tiff(raws[k]).astype(np.float32) - dark
                raw_scores.append(score(t, raw))
                if ts.is_dir():
                    floor.append(score(t, raw - read_tiff(ts / f"frame_{k:05d}.tif")))
        summary.update(
            {
                "pod_q_star": float(np.mean([a for a, _ in sep])),
                "pod_ssim": float(np.mean([b for _, b in sep])),
            }
        )
        for name, scores in (("floor", floor), ("unseparated", raw_scores)):
            if scores:
                summary.update(
                    {
                        f"pod_q_star_{name}": float(np.mean([a for a, _ in scores])),
                        f"pod_ssim_{name}": float(np.mean([b for _, b in scores])),
                    }
                )
    truth.close()
    return summary


def _f(v, fmt=".4f"):
    return "—" if v is None or (isinstance(v, float) and not math.isfinite(v)) else format(v, fmt)


def summary_lines(s: dict) -> list[str]:
    """The accuracy summary printed at the end of ``lffsi run``."""
    if not s:
        return ["no truth available (real data): see report.md for the results"]
    g = s.get
    return [
        f"surface depth error: bias {_f(g('surface_bias_mm'))} mm, std {_f(g('surface_std_mm'))} "
        f"mm = {_f(g('surface_std_microlens'), '.3f')} microlenses ({g('surface_points', 0)} "
        f"points; RMS {_f(g('surface_rms_mm'))} mm against {_f(g('surface_flat_rms_mm'))} mm for a "
        f"flat plane at the mean depth)  [paper: {PAPER['surface_std_microlens']}]",
        "velocity error std (mm/frame): "
        + ", ".join(f"{c} {_f(g(f'{c}_std_mm_per_frame'))}" for c in "uvw")
        + " = "
        + ", ".join(f"{_f(g(f'{c}_std_microlens'), '.3f')}" for c in "uvw")
        + " microlenses"
        + f" ({g('velocity_vectors', 0)} vectors); bias "
        + ", ".join(f"{c} {_f(g(f'{c}_bias_mm_per_frame'))}" for c in "uvw")
        + f"; true speed RMS {_f(g('true_speed_rms_mm_per_frame'))} mm/frame; error RMS "
        + ", ".join(f"{c} {_f(g(f'{c}_rms_mm_per_frame'))}" for c in "uvw")
        + " against "
        + ", ".join(f"{_f(g(f'{c}_zero_rms_mm_per_frame'))}" for c in "uvw")
        + " for a zero field",
        "ideal solution (the same PIV on volumes of the true particles), error std (mm/frame): "
        + ", ".join(f"{c} {_f(g(f'ideal_{c}_std_mm_per_frame'))}" for c in "uvw")
        + "  [paper: flow errors compared with this ideal, Fig. 7a]",
        f"POD ({g('pod_modes')} surface modes): particle images q* "
        f"{_f(g('pod_q_star'), '.3f')}, SSIM {_f(g('pod_ssim'), '.3f')} (noise floor "
        f"{_f(g('pod_q_star_floor'), '.3f')} / {_f(g('pod_ssim_floor'), '.3f')}; unseparated "
        f"frames {_f(g('pod_q_star_unseparated'), '.3f')} / "
        f"{_f(g('pod_ssim_unseparated'), '.3f')})  [paper: {PAPER['pod']}]",
    ]


def write_report(path: Path, ds: xr.Dataset, s: dict, figures: list[Path]) -> Path:
    g = s.get
    lines = [
        "# lffsi run report",
        "",
        f"- software: {ds.attrs.get('software', '')}; frames: {ds.frame.size}, pairs: "
        f"{ds.pair.size}, frame rate {ds.attrs['frame_rate_hz']:g} Hz",
        f"- POD surface modes: {ds.attrs.get('pod_modes')}; dominant surface frequency "
        f"{_f(ds.attrs['dominant_frequency_hz'], '.3f')} Hz (trace at x = "
        f"{ds.attrs['trace_x_mm']:.2f} mm)",
        f"- flow grid: {ds.x.size}×{ds.y.size}×{ds.z.size} vectors; surface grid "
        f"{ds.xs.size}×{ds.ys.size}",
        "- results: `results.nc` (xarray/NetCDF), `vtk/surface_*.vtp`, `vtk/flow_*.vti` (ParaView)",
        "",
        "## Accuracy against the truth",
        "",
        "| quantity | this run | paper |",
        "|---|---:|---|",
    ]
    if s:
        lines += [
            f"| surface depth error std | {_f(g('surface_std_mm'))} mm = "
            f"{_f(g('surface_std_microlens'), '.3f')} microlenses (bias {_f(g('surface_bias_mm'))} "
            f"mm) | {PAPER['surface_std_microlens']} |",
            *[
                f"| {c} error std | {_f(g(f'{c}_std_mm_per_frame'))} mm/frame = "
                f"{_f(g(f'{c}_std_microlens'), '.3f')} microlenses (bias "
                f"{_f(g(f'{c}_bias_mm_per_frame'))} mm/frame) | "
                f"{PAPER['velocity_std'] if c == 'u' else ''} |"
                for c in "uvw"
            ],
            *[
                f"| {c} error std, ideal solution | {_f(g(f'ideal_{c}_std_mm_per_frame'))} "
                f"mm/frame = {_f(g(f'ideal_{c}_std_microlens'), '.3f')} microlenses | the "
                "paper's reference (Fig. 7a) |"
                for c in "uvw"
            ],
            f"| true speed RMS (for scale) | {_f(g('true_speed_rms_mm_per_frame'))} mm/frame | |",
            "| trivial baselines: flat plane at the mean depth (surface RMS); zero field (u, v, w "
            f"RMS) | {_f(g('surface_flat_rms_mm'))} mm; "
            + " / ".join(_f(g(f"{c}_zero_rms_mm_per_frame")) for c in "uvw")
            + " mm/frame | |",
            f"| POD particle q* / SSIM | {_f(g('pod_q_star'), '.3f')} / "
            f"{_f(g('pod_ssim'), '.3f')} | {PAPER['pod']} |",
            "| same, noise floor (particle image + the frame's sensor noise) | "
            f"{_f(g('pod_q_star_floor'), '.3f')} / {_f(g('pod_ssim_floor'), '.3f')} | |",
            "| same, unseparated frames (trivial baseline) | "
            f"{_f(g('pod_q_star_unseparated'), '.3f')} / "
            f"{_f(g('pod_ssim_unseparated'), '.3f')} | |",
        ]
    else:
        lines.append("| (real data: no truth) | | |")
    if figures:
        lines += ["", "## Figures", "", *[f"![{p.stem}](figures/{p.name})" for p in figures]]
    return F.atomic(path, lambda t: Path(t).write_text("\n".join(lines) + "\n"))
