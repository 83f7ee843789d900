"""What a calibration tells its user: the one-line failure message (file, view, depth, cause,
what to try) and the JSON report (``CalibrationResult.to_json``, ``CAL.report/report.json``)."""

from __future__ import annotations

import numpy as np

from lffsi_jax._types import NumArray
from lffsi_jax.calib._pipeline import ViewDiagnostics, view_rows


def _dropped_view(diag: ViewDiagnostics) -> int:
    """The most central dropped view (``view_grid`` puts the centre first)."""
    return next((i for i, r in enumerate(diag.reason) if r), 0)


def first_reason(diag: ViewDiagnostics, uv: NumArray) -> str:
    """'REASON in view (u, v)' of the most central dropped view."""
    i = _dropped_view(diag)
    u, v = (int(round(q)) for q in uv[i])
    return f"{diag.reason[i]} in view ({u}, {v})"


def _hint(reason: str) -> str:
    if reason.startswith("no dots"):
        return (
            "the images show no dots: are they target images, exposed, the dots resolved? "
            "is the target "
            'bright-on-dark (dots = "bright") or dark-on-bright (dots = "dark")?'
        )
    if reason.startswith("only"):
        return (
            'is the target bright-on-dark (dots = "bright") or dark-on-bright (dots = "dark")? '
            "is the black level 0 (then give the matching white image and --dark)? "
            "does the card fill the view?"
        )
    return (
        "the dots do not form one consistent grid: check the camera file's magnification and the "
        "target's pitch_mm and z_mm"
    )


def failure_message(target, depths, uv, n_used, need, order, z_order) -> str:
    bad = [d for d in depths if d.dropped]
    terms = f"order {order}" + (f" + depth terms to {z_order}" if z_order else "")
    head = (
        f"{target.source}: calibration failed: {n_used} of {len(depths)} target depths usable, "
        "DLFC "
        f"{terms} needs {need} distinct depths"
    )
    first = bad[0]
    more = f"; {len(bad) - 1} more depth(s) dropped" if len(bad) > 1 else ""
    return (
        f"{head}; {first_reason(first.views, uv)} of {first.file} "
        f"(z = {first.z_mm:+.3f} mm){more}; "
        f"{_hint(first.views.reason[_dropped_view(first.views)])}"
    )


def _num(x):
    x = float(x)
    return x if np.isfinite(x) else None


def result_json(r) -> dict:
    g, rep = r.grid, r.report
    inl = ~r.outliers
    c = r.correspondences
    err = np.full(len(c.xyz), np.nan)
    if rep is not None:
        err[inl] = rep.errors()
    k = len(r.uv)
    view, known = view_rows(c.uv, r.uv)  # each dot's view, once (not a search per view)
    view = np.where(known, view, k)  # k: not one of r.uv
    out_depths = []
    for d in r.depths:
        at = np.isclose(c.xyz[:, 2], d.z_mm)
        sel = at & inl
        views = []
        if d.views is not None:
            n = np.bincount(view[sel], minlength=k + 1)[:k]
            e2 = np.bincount(view[sel], weights=err[sel] ** 2, minlength=k + 1)[:k]
            for i, q in enumerate(r.uv):
                views.append(
                    {
                        "uv": [float(q[0]), float(q[1])],
                        "dots": int(d.views.dots[i]),
                        "used": int(d.views.used[i]),
                        "contrast": _num(d.views.contrast[i]),
                        "reason": d.views.reason[i],
                        "rms": _num(np.sqrt(e2[i] / n[i])) if n[i] and rep else None,
                    }
                )
        out_depths.append(
            {
                "file": d.file,
                "z_mm": d.z_mm,
                "status": "dropped" if d.dropped else "used",
                "reason": d.dropped,
                "points": int(sel.sum()),
                "outliers": int((at & r.outliers).sum()),
                "rms": _num(np.sqrt(np.mean(err[sel] ** 2))) if sel.any() and rep else None,
                "views": views,
            }
        )
    return {
        "status": "failed" if r.message else "ok",
        "message": r.message,
        "grid": None
        if g is None
        else {
            "kind": g.kind,
            "n_s": int(g.n_s),
            "n_t": int(g.n_t),
            "pitch_px": float(g.pitch_px),
            "rotation_deg": float(np.rad2deg(float(g.rotation))),
            "centres": r.centres,
            "lens_offset_px": _num(r.lens_offset_px),
            "rms_by_centres": {c: _num(e) for c, e in r.tried},
        },
        "perspectives": {
            "radius_px": r.radius,
            "uv": np.asarray(r.uv).tolist(),
            "kernel": r.view_kernel,
            "measured_uv": {  # where the other kernels' views look from (report/views order)
                k: [[_num(a), _num(b)] for a, b in np.asarray(p)] for k, p in r.view_positions
            },
        },
        "dlfc": None
        if rep is None
        else {
            "order": r.order,
            "z_order": r.z_order,
            "condition_number": _num(rep.condition_number),
            "rms": rep.rms,
            "max_error": rep.max_error,
            "points": int(inl.sum()),
            "outliers": int(r.outliers.sum()),
            "held_out_rms_by_order": {str(o): _num(e) for o, e in r.order_cv},
        },
        "depths": out_depths,
    }
