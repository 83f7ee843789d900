"""Files of a POD separation beside its stacks: ``spectrum.csv``/``.npy`` and ``report.md``
(``spectrum.png`` is ``viz.pod_spectrum``). Every file is written under a temporary name."""

from __future__ import annotations

from pathlib import Path

import numpy as np
from jaxtyping import ArrayLike, Float

from lffsi_jax.io._atomic import atomic_write


def spectrum_table(
    sigma: Float[ArrayLike, " k"], fraction: Float[ArrayLike, " k"]
) -> Float[np.ndarray, "k 4"]:
    """``(r, 4)``: mode (from 1), σ, energy fraction, cumulative energy fraction."""
    sigma, fraction = np.asarray(sigma, np.float64), np.asarray(fraction, np.float64)
    return np.column_stack([np.arange(1, sigma.size + 1), sigma, fraction, np.cumsum(fraction)])


def write_spectrum(
    out: Path, sigma: Float[ArrayLike, " k"], fraction: Float[ArrayLike, " k"]
) -> None:
    """``out/spectrum.csv`` (header ``mode,sigma,energy_fraction,cumulative_energy``) + ``.npy``."""
    table = spectrum_table(sigma, fraction)
    atomic_write(
        Path(out) / "spectrum.csv",
        lambda f: np.savetxt(
            f,
            table,
            delimiter=",",
            fmt=["%d", "%.8g", "%.8g", "%.8g"],
            header="mode,sigma,energy_fraction,cumulative_energy",
            comments="",
        ),
    )
    atomic_write(Path(out) / "spectrum.npy", lambda f: np.save(f, table))


def write_report(
    out: Path, res, *, name: str, shape: tuple[int, ...], dtype: str, out_dtype: str
) -> Path:
    """``out/report.md`` of a :class:`lffsi_jax.separate.Separation` ``res`` of the stack ``name``
    (``shape`` ``(n, H, W)``, ``dtype``); returns its path."""
    s = res.settings
    sigma = np.asarray(res.pod.sigma, np.float64)
    frac = np.asarray(res.pod.energy_fraction(), np.float64)
    surf_e = float(frac[: res.k].sum())
    algo = (
        f"robust ({s.iterations} re-estimations of the modes from particle-free frames, particle "
        f"mean restored, soft threshold {float(s.threshold):g} σ)"
        if s.algorithm == "robust"
        else "plain POD"
    )
    lines = [
        "# POD separation report",
        "",
        f"- input: `{name}` — {shape[0]} frames of {shape[1]}×{shape[2]} px, {dtype}",
        f"- algorithm: {algo}",
        f"- method: {res.pod.method} ({res.pod.rank} modes computed), block {res.block_size} px, "
        f"seed {s.seed}, {res.seconds:.2f} s",
        f"- surface modes K = {res.k}" + (f" (rule `{res.rule}`)" if res.rule else " (given)"),
        f"- energy in the surface modes: {100 * surf_e:.3f} %; in the computed particle modes: "
        f"{100 * float(frac[res.k :].sum()):.3f} %; outside the computed modes: "
        f"{100 * max(0.0, 1 - float(frac.sum())):.3f} %",
        f"- outputs: `{Path(res.surface).name}`, `{Path(res.particles).name}` ({out_dtype}), "
        f"particle scale {res.particle_scale:.4g}",
        "- spectrum (of the input): `spectrum.csv`, `spectrum.npy` (mode, sigma, energy_fraction, "
        "cumulative), `spectrum.png`",
        "",
        "| mode | σ | energy fraction |",
        "|---:|---:|---:|",
        *[
            f"| {i + 1} | {sigma[i]:.6g} | {frac[i]:.3e} |"
            for i in range(min(sigma.size, max(10, res.k + 5)))
        ],
    ]
    path = Path(out) / "report.md"
    atomic_write(path, lambda f: Path(f).write_text("\n".join(lines) + "\n"))
    return path
