"""``recompose``: the surface and the flow of a sequence on common coordinates, as one xarray
Dataset (coordinates in mm and s): height maps, surface velocity, curvatures, motion envelope,
time trace, dominant frequency and phase averages; flow masked behind the surface, vorticity,
and optionally the continuity estimate of w."""

from __future__ import annotations

from collections.abc import Sequence

import equinox as eqx
import jax.numpy as jnp
import numpy as np
import xarray as xr

from lffsi_jax._types import FloatLike, NumArray
from lffsi_jax.fsi._continuity import continuity_w
from lffsi_jax.fsi._phase import dominant_frequency, phase_average, phase_bins, phase_of
from lffsi_jax.fsi._recompose import envelope, height_at, mask_behind, time_trace
from lffsi_jax.structure import PointCloud, height_curvature, surface_velocity


class RecomposeSettings(eqx.Module):
    """grid_mm: spacing of the surface height grid, mm; phase_bins: bins per period of the
    dominant surface frequency; trace_x_over_l, trace_y_mm: where the time trace is taken
    (chordwise fraction of the surface's extent, span position mm); continuity: also estimate
    w = −∫ ∂u/∂x dz (∂v/∂y = 0, the paper's 2D-continuity estimate)."""

    grid_mm: float = 0.5
    phase_bins: int = 4
    trace_x_over_l: float = 0.75
    trace_y_mm: float = 0.0
    continuity: bool = False

    def __check_init__(self):
        if not self.grid_mm > 0 or self.phase_bins < 1:
            raise ValueError(
                f"recompose settings: grid_mm must be > 0 and phase_bins ≥ 1, got {self}"
            )


def surface_grid(points: Sequence[np.ndarray], spacing: FloatLike) -> tuple[np.ndarray, np.ndarray]:
    """(xs, ys) of a grid with ``spacing`` mm covering the valid points of every frame."""
    pts = np.concatenate(points) if points else np.zeros((0, 3))
    if pts.shape[0] < 3:
        return np.arange(-1.0, 1.0 + 1e-9, spacing), np.arange(-1.0, 1.0 + 1e-9, spacing)
    lo, hi = pts[:, :2].min(0), pts[:, :2].max(0)
    x0, y0 = np.ceil(lo / spacing) * spacing
    return np.arange(x0, hi[0] + 1e-9, spacing), np.arange(y0, hi[1] + 1e-9, spacing)


def grid_heights(points: NumArray, xs: NumArray, ys: NumArray) -> np.ndarray:
    """Height map z(y, x) (mm) of valid points (m, 3), linearly interpolated (NaN off the hull)."""
    from scipy.interpolate import griddata

    if points.shape[0] < 3:
        return np.full((ys.size, xs.size), np.nan, np.float32)
    gx, gy = np.meshgrid(xs, ys)
    return griddata(points[:, :2], points[:, 2], (gx, gy), method="linear").astype(np.float32)


def curvature_maps(h: NumArray, dx: FloatLike, dy: FloatLike) -> dict[str, np.ndarray]:
    """Curvatures of height maps z(…, y, x) (mm) by ``structure.height_curvature``: ``mean`` H
    (1/mm), ``gauss`` K (1/mm²), ``k1`` ≥ ``k2`` and ``k_max`` (signed, larger magnitude), float32;
    all NaN for grids under 3×3 nodes."""
    if min(h.shape[-2:]) < 3:
        nan = np.full(h.shape, np.nan, np.float32)
        return {k: nan.copy() for k in ("mean", "gauss", "k1", "k2", "k_max")}
    return {
        k: np.asarray(v, np.float32)
        for k, v in height_curvature(jnp.asarray(h), float(dx), float(dy)).items()
    }


def _valid_points(pc: PointCloud) -> np.ndarray:
    xyz, ok = np.asarray(pc.xyz), np.asarray(pc.valid)
    return xyz[ok & np.all(np.isfinite(xyz), 1)]


def recompose(
    surfaces: Sequence[PointCloud], flow, settings: RecomposeSettings, frame_rate_hz: FloatLike
) -> xr.Dataset:
    """One Dataset of the run's surfaces (one :class:`~lffsi_jax.structure.PointCloud` per
    frame) and flow (a ``flow.FlowSeries``, one field per consecutive pair), velocities in
    mm/s (``frame_rate_hz``), coordinates in mm and s."""
    n = len(surfaces)
    if n < 2 or len(flow.fields) != n - 1:
        raise ValueError(
            "recompose needs ≥ 2 surfaces and one flow field per pair, got "
            f"{n} and {len(flow.fields)}"
        )
    dt = 1.0 / frame_rate_hz
    pts = [_valid_points(pc) for pc in surfaces]
    xs, ys = surface_grid(pts, settings.grid_mm)
    h = np.stack([grid_heights(p, xs, ys) for p in pts])
    curv = curvature_maps(h, settings.grid_mm, settings.grid_mm)
    hv = np.asarray(surface_velocity(jnp.asarray(h), dt))
    lo, hi, mean = (np.asarray(a) for a in envelope(jnp.asarray(h)))
    cols = np.where(np.isfinite(h).any(axis=(0, 1)))[0]
    x_le, length = (
        (float(xs[cols[0]]), float(xs[cols[-1]] - xs[cols[0]])) if cols.size else (0.0, 1.0)
    )
    times = np.arange(n) * dt
    xs_j, ys_j = jnp.asarray(xs, jnp.float32), jnp.asarray(ys, jnp.float32)
    trace = np.asarray(
        time_trace(
            jnp.asarray(h),
            xs_j,
            ys_j,
            settings.trace_x_over_l,
            x_le=x_le,
            length=length,
            y=settings.trace_y_mm,
        )
    )
    ok = np.isfinite(trace)
    tr = np.where(ok, trace, np.nanmean(trace) if ok.any() else 0.0).astype(np.float32)
    f_dom = float(dominant_frequency(jnp.asarray(tr), dt)) if n >= 4 else float("nan")
    phase0 = (
        float(phase_of(jnp.asarray(tr), jnp.asarray(times, jnp.float32), f_dom)) if n >= 4 else 0.0
    )

    f0 = flow.fields[0]
    x, y, z = (np.asarray(a) for a in (f0.x, f0.y, f0.z))
    vel = np.stack([np.asarray(f.velocity) for f in flow.fields]) * frame_rate_hz  # mm/s
    from lffsi_jax.flow import vorticity

    vort = (
        np.stack([np.asarray(vorticity(f.velocity, f.spacing)) for f in flow.fields])
        * frame_rate_hz
    )  # 1/s
    h_pair = 0.5 * (h[:-1] + h[1:])
    masked, fluid = [], []
    for p in range(n - 1):
        hq = height_at(jnp.asarray(h_pair[p]), xs_j, ys_j, jnp.asarray(x), jnp.asarray(y))
        m, fl = mask_behind(jnp.asarray(vel[p]), jnp.asarray(z), hq)
        masked.append(np.asarray(m))
        fluid.append(np.asarray(fl))
    masked, fluid = np.stack(masked), np.stack(fluid)
    t_pair = times[:-1] + 0.5 * dt
    nb = settings.phase_bins
    finite = np.isfinite(f_dom)
    bins_f = (
        np.asarray(phase_bins(jnp.asarray(times, jnp.float32), f_dom, nb, -phase0))
        if finite
        else np.zeros(n, int)
    )
    bins_p = (
        np.asarray(phase_bins(jnp.asarray(t_pair, jnp.float32), f_dom, nb, -phase0))
        if finite
        else np.zeros(n - 1, int)
    )
    h_ph, _ = phase_average(jnp.asarray(h), jnp.asarray(bins_f), nb)
    v_ph, _ = phase_average(jnp.asarray(masked), jnp.asarray(bins_p), nb)

    sd = ("frame", "ys", "xs")
    dims = ("pair", "z", "y", "x")
    data = {
        "surface_height": (sd, h, {"units": "mm", "long_name": "surface z(x, y)"}),
        "surface_velocity": (sd, hv, {"units": "mm/s", "long_name": "dz/dt, central differences"}),
        "mean_curvature": (sd, curv["mean"], {"units": "1/mm"}),
        "gaussian_curvature": (sd, curv["gauss"], {"units": "1/mm^2"}),
        "max_principal_curvature": (
            sd,
            curv["k_max"],
            {"units": "1/mm", "long_name": "principal curvature of larger magnitude"},
        ),
        "principal_curvature_1": (sd, curv["k1"], {"units": "1/mm", "long_name": "k1 >= k2"}),
        "principal_curvature_2": (sd, curv["k2"], {"units": "1/mm"}),
        "envelope_lower": (("ys", "xs"), lo, {"units": "mm"}),
        "envelope_upper": (("ys", "xs"), hi, {"units": "mm"}),
        "surface_mean": (("ys", "xs"), mean, {"units": "mm"}),
        "trace": (
            ("frame",),
            trace,
            {"units": "mm", "long_name": f"surface z at x/L = {settings.trace_x_over_l}"},
        ),
        "surface_points": (
            ("frame", "point", "component"),
            np.stack([np.asarray(pc.xyz) for pc in surfaces]),
            {"units": "mm"},
        ),
        "surface_point_valid": (
            ("frame", "point"),
            np.stack([np.asarray(pc.valid) for pc in surfaces]).astype(np.int8),
        ),
        "surface_point_residual": (
            ("frame", "point"),
            np.stack([np.asarray(pc.residual) for pc in surfaces]),
            {"units": "lenslets"},
        ),
        "surface_point_confidence": (
            ("frame", "point"),
            np.stack([np.asarray(pc.confidence) for pc in surfaces]),
        ),
        "surface_height_phase": (("phase_bin", "ys", "xs"), np.asarray(h_ph), {"units": "mm"}),
        "fluid": (
            dims,
            fluid.astype(np.int8),
            {"long_name": "1 in front of the surface, 0 masked"},
        ),
        "valid": (dims, np.stack([np.asarray(f.valid) for f in flow.fields]).astype(np.int8)),
        "snr": (dims, np.stack([np.asarray(f.snr) for f in flow.fields])),
        "vorticity": ((*dims, "component"), vort, {"units": "1/s"}),
    }
    for i, c in enumerate("uvw"):
        data[c] = (
            dims,
            masked[..., i],
            {"units": "mm/s", "long_name": f"{c} (NaN behind the surface)"},
        )
        data[f"{c}_phase"] = (
            ("phase_bin", "z", "y", "x"),
            np.asarray(v_ph)[..., i],
            {"units": "mm/s"},
        )
    if settings.continuity:
        wc = np.stack(
            [
                np.asarray(
                    continuity_w(
                        jnp.asarray(np.nan_to_num(vel[p, ..., 0])),
                        float(x[1] - x[0]),
                        float(z[1] - z[0]),
                    )
                )
                for p in range(n - 1)
            ]
        )
        data["w_continuity"] = (
            dims,
            np.where(fluid, wc, np.nan),
            {"units": "mm/s", "long_name": "−∫ ∂u/∂x dz"},
        )
    coords = {
        "frame": np.arange(n),
        "time": ("frame", times, {"units": "s"}),
        "pair": np.arange(n - 1),
        "pair_time": ("pair", t_pair, {"units": "s"}),
        "xs": ("xs", xs, {"units": "mm", "long_name": "surface grid x"}),
        "ys": ("ys", ys, {"units": "mm", "long_name": "surface grid y"}),
        "x": ("x", x, {"units": "mm"}),
        "y": ("y", y, {"units": "mm"}),
        "z": ("z", z, {"units": "mm"}),
        "component": ["x", "y", "z"],
        "phase_bin": np.arange(nb),
        "frame_phase_bin": ("frame", bins_f.astype(np.int32)),
        "pair_phase_bin": ("pair", bins_p.astype(np.int32)),
    }
    return xr.Dataset(
        data,
        coords=coords,
        attrs={
            "frame_rate_hz": frame_rate_hz,
            "dominant_frequency_hz": f_dom,
            "phase0_cycles": phase0,
            "trace_x_mm": x_le + settings.trace_x_over_l * length,
        },
    )
