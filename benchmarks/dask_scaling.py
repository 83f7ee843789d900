"""Scaling of ``lffsi run``'s per-frame tasks from 1 to N Dask workers on this machine.

    python benchmarks/dask_scaling.py [CONFIG.toml] [--workers 1 2] [--frames N]

Runs the config once synchronously (calibration, POD and the tasks), then reruns only the tasks
(surface per frame, MART per frame, PIV per pair: the store is emptied, calibration and POD
are kept) on a ``LocalCluster`` of each worker count, and prints the wall time of the task
stage (cluster start and each worker's JIT compilation included, as a user sees them), the
speed-up over 1 worker and the parallel fraction p of Amdahl's law, S = 1 / ((1 − p) + p/N).
Default: the built-in ``lffsi run`` case.
"""

from __future__ import annotations

import argparse
import shutil
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "benchmarks"))

from _common import machine  # noqa: E402

from lffsi_jax.pipeline import builtin_config, load_run_config, run_pipeline  # noqa: E402


def scaling(config: Path | None, workers=(1, 2), frames: int | None = None) -> list:
    """[(name, wall s, workers or None)] of the task stage: synchronous, then each LocalCluster."""
    cfg, base, text = load_run_config(config or builtin_config("default_run.toml"))
    if frames:
        cfg = cfg.model_copy(update={"input": cfg.input.model_copy(update={"n_frames": frames})})
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp) / "run"
        res = run_pipeline(cfg, base, text, out=out, quiet=True, scheduler="synchronous")
        span = res["spans"]["frames"]
        rows.append(("synchronous (this process)", span[1] - span[0], None))
        for w in workers:
            shutil.rmtree(out / "results.zarr")
            (out / ".report.md.done").unlink(missing_ok=True)
            res = run_pipeline(cfg, base, text, out=out, quiet=True, scheduler="local", workers=w)
            span = res["spans"]["frames"]
            rows.append((f"LocalCluster, {w} worker{'s' if w > 1 else ''}", span[1] - span[0], w))
    return rows


def parallel_fraction(rows: list) -> float:
    """Amdahl's p from the 1-worker and the largest-worker rows of :func:`scaling`."""
    one = next(t for _, t, n in rows if n == 1)
    t, n = max(((t, n) for _, t, n in rows if n and n > 1), key=lambda r: r[1])
    s = one / t
    return (1 - 1 / s) / (1 - 1 / n)


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("config", nargs="?", type=Path, default=None)
    ap.add_argument("--workers", type=int, nargs="+", default=[1, 2])
    ap.add_argument(
        "--frames", type=int, default=None, help="override the synthetic case's frame count"
    )
    args = ap.parse_args()
    rows = scaling(args.config, args.workers, args.frames)
    one = next((t for _, t, n in rows if n == 1), None)
    lines = [
        "## Dask scaling of the per-frame tasks (benchmarks/dask_scaling.py)",
        "",
        f"machine: {machine()}",
        "",
        f"case: {args.config or 'built-in default'}"
        + (f", {args.frames} frames" if args.frames else ""),
        "",
        "| tasks on | wall s | speed-up over 1 worker | parallel fraction p |",
        "|---|---:|---:|---:|",
    ]
    for name, t, n in rows:
        s = one / t if one else float("nan")
        p = (1 - 1 / s) / (1 - 1 / n) if n and n > 1 else float("nan")
        lines.append(f"| {name} | {t:.1f} | {s:.2f} | {p:.2f} |")
    print("\n".join(lines))


if __name__ == "__main__":
    main()
