"""Compile cost of the bundling program (``structure._bundle._reconstruct``) and its pieces, on
``tests/test_structure_traces.py``'s case (13 views of 32×40 px, windows 32/16/16, the
``lffsi run`` tiny surface frame's static settings): trace and compile CPU seconds of each piece
(``jax.jit(...).lower(...)``, ``.compile()``), and the clouds of the traced ``unbias`` switch
against the static choice's (bit for bit). ``python benchmarks/bundle_compile.py``."""

from __future__ import annotations

import resource
import sys
import time
from pathlib import Path

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from scipy import ndimage

from lffsi_jax.correlate import _multipass
from lffsi_jax.structure import _bundle, measure_disparities, surface_settings

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))
from _common import machine
from test_structure_traces import _calibration


def _cpu() -> float:
    r = resource.getrusage(resource.RUSAGE_SELF)
    return r.ru_utime + r.ru_stime


def _plane_views(uv: np.ndarray, shape: tuple[int, int], slope: float = 0.4) -> np.ndarray:
    """Views of a speckle plane at constant disparity ``slope`` px per uv px (a smoothed noise
    texture shifted by ``slope · (v, u)``, cubic spline), with Poisson noise."""
    rng = np.random.default_rng(0)
    tex = ndimage.gaussian_filter(rng.random((shape[0] + 16, shape[1] + 16)), 1.5)
    tex = 200.0 * (tex - tex.min()) / np.ptp(tex) + 50.0
    out = [ndimage.shift(tex, (slope * v, slope * u), order=3)[8:-8, 8:-8] for u, v in uv]
    return rng.poisson(np.stack(out)).astype(np.float32)


def compile_cost(name: str, fn, *args):
    """(trace CPU s, compile CPU s) of ``fn`` (a jitted function) at ``args``; printed."""
    c0, w0 = _cpu(), time.perf_counter()
    lowered = fn.lower(*args)
    c1 = _cpu()
    compiled = lowered.compile()
    c2, w2 = _cpu(), time.perf_counter()
    print(f"{name:44s} trace {c1 - c0:5.1f}  compile {c2 - c1:5.1f} CPU s  (wall {w2 - w0:.1f})")
    return compiled


def main() -> None:
    print(machine())
    cal = _calibration()
    s = surface_settings(cal)
    cfg = s.bundle
    uv = np.asarray(s.uv, np.float32)
    views = jnp.asarray(_plane_views(uv, (cal.grid.n_t, cal.grid.n_s)), jnp.float32)
    ref_idx, others = _bundle.split_reference(views, uv)
    args = (views, ref_idx, jnp.asarray(others), jnp.asarray(uv[others]), cal.dlfc)
    key = jax.random.key(0)
    print(f"views {views.shape}, windows {cfg.windows}, overlaps {cfg.overlaps}")

    ref, stack = views[ref_idx], views[others]
    opts = dict(weighting="blackman", subpixel="gauss9", exclusion=cfg.snr_exclusion, unbias=True)
    st = _multipass._settings(None, cfg.windows, cfg.overlaps, opts)
    compile_cost("PIV passes (_piv_stack)", _multipass._piv_stack, ref, stack, st, len(others))
    md = eqx.filter_jit(
        lambda r, v: measure_disparities(
            r, v, windows=cfg.windows, overlaps=cfg.overlaps, snr_exclusion=cfg.snr_exclusion
        )
    )
    compile_cost("measure_disparities (PIV + final pass)", md, ref, stack)
    dis = md(ref, stack)
    bp = eqx.filter_jit(_bundle.bundle_points)
    compile_cost(
        "bundle_points (RANSAC, triangulate, outliers)", bp, dis, args[3], cal.dlfc, key, cfg
    )

    clouds = {}
    for label, unbias in (("static on", True), ("static off", False), ("traced", None)):
        c = cfg if unbias is None else eqx.tree_at(lambda b: b.unbias, cfg, unbias)
        run = compile_cost(f"_reconstruct, unbias {label}", _bundle._reconstruct, *args, key, c)
        if unbias is None:
            for flag in (True, False):
                c = eqx.tree_at(lambda b: b.unbias, cfg, jnp.asarray(flag))
                clouds["traced", flag] = run(*args, key, c)
        else:
            clouds["static", unbias] = run(*args, key, c)
    for flag in (True, False):
        for a, b in zip(
            jax.tree.leaves(clouds["traced", flag]),
            jax.tree.leaves(clouds["static", flag]),
            strict=True,
        ):
            np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    on, off = (clouds["traced", f] for f in (True, False))
    both = np.asarray(on.valid & off.valid)
    dz = np.abs(np.asarray(on.xyz) - np.asarray(off.xyz))[both, 2]
    print(
        "traced clouds == static clouds bit for bit (every field, on and off); on vs off: "
        f"{both.sum()} of {both.size} points valid in both, max |Δz| {dz.max():.3g} mm"
    )


if __name__ == "__main__":
    main()
