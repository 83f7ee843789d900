"""The calibration report folder (``lffsi calibrate --out CAL.npz`` → ``CAL.report/``), written
also when calibration fails: ``report.json`` (``CalibrationResult.to_json``), ``grid_fit.png``
(lenslet centres over a crop of the white image), ``dots_per_view.png`` (dots found in each
perspective, per depth; dropped views crossed), ``residuals.png`` (DLFC reprojection error of
every dot, per depth; outliers marked)."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np

from lffsi_jax._types import NumArray
from lffsi_jax.io._atomic import atomic_write_bytes
from lffsi_jax.viz._figures import _plt, _save


def report_folder(calibration_file: str | Path) -> Path:
    """``CAL.report/`` next to ``CAL.npz``."""
    p = Path(calibration_file)
    return p.with_name(p.stem + ".report")


def calibration_report(result, white: NumArray | None, folder: str | Path) -> list[Path]:
    """Write the report of a ``calib.CalibrationResult`` (complete or partial) into ``folder``.

    Args:
        result: the result, or ``CalibrationError.result``. white: (H, W) white image (for the
            grid figure; None skips it).
    """
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    doc = result.to_json()
    paths = [atomic_write_bytes(folder / "report.json", json.dumps(doc, indent=1).encode())]
    if white is not None:
        paths.append(_grid_fit(result, np.asarray(white, np.float32), folder / "grid_fit.png"))
    if any(d["views"] for d in doc["depths"]):
        paths.append(_dots_per_view(doc, folder / "dots_per_view.png"))
    if result.report is not None:
        paths.append(_residuals(result, folder / "residuals.png"))
    return paths


def _panels(n: int, size: float = 3.2):
    plt = _plt()
    cols = min(n, 5)
    rows = math.ceil(n / cols)
    fig, axes = plt.subplots(
        rows,
        cols,
        figsize=(size * cols + 1.2, size * rows + 0.6),
        squeeze=False,
        layout="constrained",
    )
    axes = axes.ravel()
    for ax in axes[n:]:
        ax.set_axis_off()
    return fig, axes


def _grid_fit(result, white: NumArray, path: Path) -> Path:
    plt = _plt()
    fig, ax = plt.subplots(figsize=(5, 5))
    h, w = white.shape
    g = result.grid
    half = 60 if g is None else int(5 * float(g.pitch_px))
    cy, cx = h // 2, w // 2
    box = (max(cx - half, 0), min(cx + half, w), max(cy - half, 0), min(cy + half, h))
    ax.imshow(
        white[box[2] : box[3], box[0] : box[1]],
        cmap="gray",
        extent=(box[0] - 0.5, box[1] - 0.5, box[3] - 0.5, box[2] - 0.5),
    )
    if g is not None:
        c = np.asarray(g.centers).reshape(-1, 2)
        inside = (c[:, 0] >= box[0]) & (c[:, 0] < box[1]) & (c[:, 1] >= box[2]) & (c[:, 1] < box[3])
        ax.plot(c[inside, 0], c[inside, 1], "+", color="C1", ms=8, mew=1.2)
        ax.set_title(f"{g.kind} grid, pitch {float(g.pitch_px):.3f} px", fontsize=9)
    else:
        ax.set_title("no lenslet grid: " + result.message[:60], fontsize=8)
    ax.set(xlabel="x (px)", ylabel="y (px)")
    fig.tight_layout()
    return _save(fig, path)


def _dots_per_view(doc: dict, path: Path) -> Path:
    depths = [d for d in doc["depths"] if d["views"]]
    fig, axes = _panels(len(depths))
    r = int(math.floor(doc["perspectives"]["radius_px"]))
    vmax = max(1, max(v["dots"] for d in depths for v in d["views"]))
    im = None
    for ax, d in zip(axes, depths, strict=False):
        img = np.full((2 * r + 1, 2 * r + 1), np.nan)
        for v in d["views"]:
            u, q = (int(round(x)) + r for x in v["uv"])
            img[q, u] = v["dots"]
            if v["reason"]:
                ax.plot(u - r, q - r, "x", color="C3", ms=7)
        im = ax.imshow(
            img, origin="lower", extent=(-r - 0.5, r + 0.5, -r - 0.5, r + 0.5), vmin=0, vmax=vmax
        )
        ax.set_title(
            f"z = {d['z_mm']:+.2f} mm" + (" (dropped)" if d["status"] == "dropped" else ""),
            fontsize=9,
        )
        ax.set(xlabel="u (px)", ylabel="v (px)")
    fig.colorbar(
        im, ax=list(axes[: len(depths)]), label="dots found (× = view dropped)", shrink=0.8
    )
    return _save(fig, path)


def _residuals(result, path: Path) -> Path:
    c, rep = result.correspondences, result.report
    inl = ~result.outliers
    st, z = c.st[inl], c.xyz[inl, 2]
    err = rep.errors()
    fig, axes = _panels(len(rep.depths))
    vmax = max(float(np.percentile(err, 99)), 1e-3)
    sc = None
    for ax, depth, rms in zip(axes, rep.depths, rep.rms_per_depth, strict=False):
        sel = np.isclose(z, depth)
        sc = ax.scatter(st[sel, 0], st[sel, 1], c=err[sel], s=3, vmin=0, vmax=vmax, cmap="viridis")
        out = result.outliers & np.isclose(c.xyz[:, 2], depth)
        ax.plot(c.st[out, 0], c.st[out, 1], "x", color="C3", ms=5)
        ax.set_title(f"z = {depth:+.2f} mm, RMS {rms:.3f}", fontsize=9)
        ax.set(xlabel="s (lenslets)", ylabel="t (lenslets)", aspect="equal")
        ax.invert_yaxis()
    fig.colorbar(
        sc, ax=list(axes[: len(rep.depths)]), label="|error| (lenslets); × outlier", shrink=0.8
    )
    return _save(fig, path)
