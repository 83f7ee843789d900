"""``lffsi run [CONFIG.toml] [--out DIR] [--force] [--quiet] [--scheduler S] [--workers N]``: the
whole LF FSI pipeline.

With no CONFIG it runs the built-in default (``lffsi_jax/configs/default_run.toml``, shipped with
the package: a small version of the paper's Section 5.2 synthetic case, vortex ring +
oscillating plate) and prints the accuracy against the truth. Re-running skips finished frames;
``--force`` redoes everything. Per-frame surface and MART tasks and per-pair PIV tasks run on an
embedded Dask LocalCluster by default (``--scheduler local``), in this process
(``--scheduler synchronous``) or on an existing cluster (``--scheduler tcp://host:8786``).
"""

from __future__ import annotations

import argparse
from pathlib import Path


def add_parser(sub) -> None:
    p = sub.add_parser(
        "run",
        help="end-to-end LF FSI: calibrate, POD, surface, flow, recomposition, outputs",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument(
        "config", type=Path, nargs="?", default=None, help="run config TOML (default: built-in)"
    )
    p.add_argument(
        "--out", type=Path, default=None, help="run folder (default: [output] dir of the config)"
    )
    p.add_argument("--force", action="store_true", help="recompute every stage and frame")
    p.add_argument("--quiet", action="store_true", help="only the final summary")
    p.add_argument(
        "--scheduler",
        default=None,
        help="where the per-frame tasks run: local (an embedded Dask LocalCluster, the default), "
        "synchronous (this process) or a Dask scheduler address tcp://host:8786 (overrides "
        "[compute] scheduler)",
    )
    p.add_argument(
        "--workers",
        type=int,
        default=None,
        help="Dask workers of a local cluster (default: the number of cores; "
        "overrides [compute] workers)",
    )
    p.add_argument(
        "--dry-run",
        action="store_true",
        help="validate the config and its inputs, print where everything comes from, run nothing",
    )


def run(args: argparse.Namespace) -> int:
    from lffsi_jax.io._validation import validate
    from lffsi_jax.pipeline import describe_run, load_run_config, run_pipeline, summary_lines
    from lffsi_jax.pipeline._config import ComputeCfg

    cfg, base, text = load_run_config(args.config)
    if args.scheduler is not None or args.workers is not None:
        given = {"scheduler": args.scheduler, "workers": args.workers}
        compute = validate(
            ComputeCfg,
            {**cfg.compute.model_dump(), **{k: v for k, v in given.items() if v}},
            "--scheduler/--workers",
        )
        cfg = cfg.model_copy(update={"compute": compute})
    if args.dry_run:
        for line in describe_run(cfg, base, args.config, out=args.out):
            print(line)
        return 0
    res = run_pipeline(cfg, base, text, out=args.out, force=args.force, quiet=args.quiet)
    print(f"lffsi run: wrote {res['dataset']} (+ results.zarr, vtk/, figures/, report.md)")
    for line in summary_lines(res["summary"]):
        print("  " + line)
    t = res["timings"]
    print("  time per stage (s): " + ", ".join(f"{k} {v:.1f}" for k, v in t.items()))
    return 0
