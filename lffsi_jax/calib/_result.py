"""What a calibration found: :class:`DepthReport` per target position, the
:class:`CalibrationResult` (with the table ``lffsi calibrate`` prints) and
:class:`CalibrationError`, which carries the partial result for the report."""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

from lffsi_jax._types import NumArray
from lffsi_jax.calib._diagnose import first_reason, result_json
from lffsi_jax.calib._dlfc import DLFC, FitReport
from lffsi_jax.calib._pipeline import Correspondences, ViewDiagnostics


class DepthReport(NamedTuple):
    """One target position: its ``file`` and stated ``z_mm``, per-view ``views`` diagnostics
    (None if never decoded), ``points`` used in the fit, ``dropped``: why the whole depth was
    left out ("" if used)."""

    file: str
    z_mm: float
    views: ViewDiagnostics | None
    points: int
    dropped: str


class CalibrationResult(NamedTuple):
    """Everything a calibration found. On failure (``CalibrationError.result``) ``dlfc`` and
    ``report`` are None and ``message`` says why.

    Attributes:
        grid: the lenslet grid (``LensletGrid``) or None. dlfc: the model. report: its
        :class:`FitReport` (over the inliers). correspondences: all observations (n, ·);
        outliers: (n,) bool, those left out of the final fit. uv: (k, 2) perspectives, px;
        radius: their radius, px. order, z_order: DLFC degrees. depths: a
        :class:`DepthReport` per target position. message: "" or the error. view_kernel,
        aperture_radius_px: how the views were sampled. centres: ``"lattice"`` or ``"per
        lens"``, the microimage centres decoded with; lens_offset_px: RMS per axis of the
        measured centres about the lattice model (``_centres``); tried: (centres, RMS) of each
        set of centres fitted; order_cv: ((order, held-out RMS), ...) when the order was
        chosen (``order="auto"``), else (); view_positions: ((kernel, (k, 2) px), ...) where
        the views of each other kernel look from in the DLFC's (u, v), NaN where not measured
        (``_view_positions``).
    """

    grid: object
    dlfc: DLFC | None
    report: FitReport | None
    correspondences: Correspondences
    outliers: NumArray
    uv: NumArray
    radius: float
    order: int
    z_order: int
    depths: tuple[DepthReport, ...]
    message: str = ""
    view_kernel: str = "bilinear"
    aperture_radius_px: float | None = None
    centres: str = "lattice"
    lens_offset_px: float = 0.0
    tried: tuple = ()
    order_cv: tuple = ()
    view_positions: tuple = ()

    def calibration(self, camera_toml: str = "", provenance: dict | None = None):
        """The result as the stages use it: the :class:`Calibration` that ``save_calibration``
        then ``load_calibration`` give (same grid, model, report keys and view kernel)."""
        from lffsi_jax.calib._calfile import Calibration, report_arrays

        if self.dlfc is None:
            raise ValueError(f"calibration failed, nothing to use: {self.message}")
        report = {k.split("/", 1)[1]: v for k, v in report_arrays(self.report).items()}
        return Calibration(
            self.grid,
            self.dlfc,
            report,
            camera_toml,
            dict(provenance or {}),
            self.view_kernel,
            self.aperture_radius_px,
            dict(self.view_positions),
        )

    def summary(self) -> str:
        """The table ``lffsi calibrate`` prints (RMS per depth, lenslets), then what was dropped."""
        g, r = self.grid, self.report
        lines = [
            f"lenslet grid: {g.n_s} × {g.n_t} {g.kind}, pitch {float(g.pitch_px):.3f} px; "
            f"{len(self.uv)} perspectives (|uv| ≤ {self.radius:g} px); DLFC order {self.order}"
            f"{f' + depth terms to {self.z_order}' if self.z_order else ''}, "
            f"condition number {r.condition_number:.3g}; {self.view_kernel} views at "
            f"{self.centres} centres (measured centres {self.lens_offset_px:.3f} px RMS off the "
            "lattice)",
            "reprojection RMS (lenslet pitches"
            + (f"; Δt, in lenslet rows, × {r.aspect:.4g}" if r.aspect != 1 else "")
            + "):",
            "    z_mm    points    rms",
        ]
        for z, n, e in zip(r.depths, r.points_per_depth, r.rms_per_depth, strict=True):
            lines.append(f"  {z:+8.3f}  {n:8d}  {e:.4f}")
        lines.append(f"  all       {int(r.points_per_depth.sum()):8d}  {r.rms:.4f}")
        for d in self.depths:
            if d.dropped:
                lines.append(f"dropped z = {d.z_mm:+.3f} mm ({d.file}): {d.dropped}")
            elif d.views is not None and (d.views.used == 0).any():
                lines.append(
                    f"z = {d.z_mm:+.3f} mm: {int((d.views.used == 0).sum())} of {len(self.uv)} "
                    f"views dropped ({first_reason(d.views, self.uv)})"
                )
        if len(self.tried) > 1:
            lines.append(
                "RMS with "
                + ", ".join(f"{c} centres {e:.4f}" for c, e in self.tried)
                + f"; used {self.centres}"
            )
        if self.order_cv:
            lines.append(
                "order auto, held-out RMS of the dots: "
                + ", ".join(f"order {o} {e:.4f}" for o, e in self.order_cv)
                + f"; used {self.order}"
            )
        for kernel, pos in self.view_positions:
            lines.append(_positions_line(kernel, np.asarray(r.views), np.asarray(pos)))
        if self.outliers.any():
            lines.append(f"{int(self.outliers.sum())} outlier correspondences left out of the fit")
        return "\n".join(lines)

    def to_json(self) -> dict:
        """The report as JSON-ready data (``CAL.report/report.json``)."""
        return result_json(self)


def _positions_line(kernel: str, views: np.ndarray, pos: np.ndarray) -> str:
    """One summary line: how far inside their nominal (u, v) the outer views of ``kernel``
    look from (measured on the dots)."""
    r = np.hypot(views[:, 0], views[:, 1])
    ok = np.isfinite(pos).all(axis=1)
    outer = ok & (r > 0.85 * r.max(initial=0.0))
    if not outer.any():
        return f"{kernel} views: where they look from was not measured (too few dots)"
    ratio = np.hypot(pos[outer, 0], pos[outer, 1]) / r[outer]
    return (
        f"{kernel} views look from {100 * ratio.mean():.1f} % of their nominal (u, v) at "
        f"|uv| ≥ {0.85 * r.max():.1f} px (measured on the dots, {int(ok.sum())} of "
        f"{len(views)} views; the surface stage places its {kernel} views there)"
    )


class CalibrationError(ValueError):
    """Calibration failed; ``result`` holds what was found up to the failure (for the report)."""

    def __init__(self, message: str, result: CalibrationResult | None = None):
        super().__init__(message)
        self.result = result
