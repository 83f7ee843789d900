"""Wall time and peak memory (RSS) per stage of ``lffsi run``: the built-in default case and a
larger crop of the same Section 5.2 case.

    python benchmarks/pipeline.py [--small]      (--small: the default case only)

Each stage's time includes its JIT compilation (a fresh process compiles once per shape); the
"resume" line is a second run of the same config with everything finished (the skip cost)."""

from __future__ import annotations

import argparse
import tempfile
import threading
import time
from pathlib import Path

import psutil

from lffsi_jax.pipeline import load_run_config, run_pipeline

ROOT = Path(__file__).resolve().parents[1]


class RSSSampler(threading.Thread):
    """Samples this process's resident memory every ``dt`` s."""

    def __init__(self, dt: float = 0.05):
        super().__init__(daemon=True)
        self.dt, self.samples, self._halt = dt, [], threading.Event()

    def run(self):
        proc = psutil.Process()
        while not self._halt.is_set():
            self.samples.append((time.perf_counter(), proc.memory_info().rss))
            time.sleep(self.dt)

    def stop(self):
        self._halt.set()
        self.join()

    def peak(self, t0: float, t1: float) -> float:
        vals = [r for t, r in self.samples if t0 <= t <= t1]
        return max(vals) / 2**20 if vals else float("nan")


def larger_case(folder: Path) -> Path:
    """The default case at 192×128 lenslets (4× the lenslets) with a flow volume of the same
    particle density (particles per mm³) filling the larger field of view."""
    synth = (ROOT / "lffsi_jax" / "configs" / "default_synth.toml").read_text()
    for a, b in (
        ("crop = [96, 64]", "crop = [192, 128]"),
        (
            "volume_mm = [[-6.5, 6.5], [-4.5, 4.5], [-6.5, 6.5]]",
            "volume_mm = [[-12.5, 12.5], [-8.5, 8.5], [-6.5, 6.5]]",
        ),
    ):
        assert a in synth, a
        synth = synth.replace(a, b)
    (folder / "synth.toml").write_text(synth)
    run = (ROOT / "lffsi_jax" / "configs" / "default_run.toml").read_text()
    for a, b in (
        ('"default_synth.toml"', '"synth.toml"'),
        (
            "volume_mm = [-6.0, 6.0, -4.0, 4.0, -6.0, 6.0]",
            "volume_mm = [-12.0, 12.0, -8.0, 8.0, -6.0, 6.0]",
        ),
    ):
        assert a in run, a
        run = run.replace(a, b)
    (folder / "run.toml").write_text(run)
    return folder / "run.toml"


def bench(name: str, config: Path, out: Path) -> list[str]:
    cfg, base, text = load_run_config(config)
    sampler = RSSSampler()
    sampler.start()
    t0 = time.perf_counter()
    res = run_pipeline(cfg, base, text, out=out, quiet=True)
    total = time.perf_counter() - t0
    t1 = time.perf_counter()
    run_pipeline(cfg, base, text, out=out, quiet=True)
    resume = time.perf_counter() - t1
    sampler.stop()
    lines = [f"### {name}", "", "| stage | wall s | peak RSS MiB |", "|---|---:|---:|"]
    for stage, (a, b) in res["spans"].items():
        lines.append(f"| {stage} | {b - a:.1f} | {sampler.peak(a, b):.0f} |")
    lines += [
        f"| **total** | {total:.1f} | {sampler.peak(t0, t0 + total):.0f} |",
        f"| resume (nothing to do) | {resume:.1f} | |",
        "",
    ]
    s = res["summary"]
    g = s.get
    lines += [
        "| accuracy vs truth | value |",
        "|---|---:|",
        f"| surface depth error std / bias | {g('surface_std_mm', float('nan')):.4f} / "
        f"{g('surface_bias_mm', float('nan')):+.4f} mm = "
        f"{g('surface_std_microlens', float('nan')):.3f} microlenses "
        f"({g('surface_points', 0)} points) |",
    ]
    for c in "uvw":
        lines.append(
            f"| {c} error std / bias | {g(f'{c}_std_mm_per_frame', float('nan')):.4f} / "
            f"{g(f'{c}_bias_mm_per_frame', float('nan')):+.4f} mm/frame = "
            f"{g(f'{c}_std_microlens', float('nan')):.3f} microlenses |"
        )
    for c in "uvw":
        lines.append(
            f"| {c} error std, ideal solution ({g('ideal_pairs', 0)} pairs) | "
            f"{g(f'ideal_{c}_std_mm_per_frame', float('nan')):.4f} mm/frame = "
            f"{g(f'ideal_{c}_std_microlens', float('nan')):.3f} microlenses |"
        )
    lines += [
        f"| true speed RMS (scale) | {g('true_speed_rms_mm_per_frame', float('nan')):.4f} mm/frame "
        f"({g('velocity_vectors', 0)} vectors) |",
        f"| POD particle q* / SSIM ({g('pod_modes')} modes) | {g('pod_q_star', float('nan')):.3f} "
        f"/ {g('pod_ssim', float('nan')):.3f} |",
        "",
    ]
    return lines


def main() -> None:
    import sys

    sys.path.insert(0, str(ROOT / "benchmarks"))
    from _common import machine

    ap = argparse.ArgumentParser()
    ap.add_argument("--small", action="store_true", help="the default case only")
    args = ap.parse_args()
    lines = ["## lffsi run pipeline (benchmarks/pipeline.py)", "", f"machine: {machine()}", ""]
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        lines += bench(
            "default case (lffsi_jax/configs/default_run.toml: 96×64 lenslets, 16 frames, 49 "
            "views, 80×53×80 voxels of 0.15 mm)",
            ROOT / "lffsi_jax" / "configs" / "default_run.toml",
            tmp / "default",
        )
        if not args.small:
            (tmp / "large").mkdir()
            lines += bench(
                "larger case (192×128 lenslets, 16 frames, 49 views, 160×107×80 voxels of 0.15 mm)",
                larger_case(tmp / "large"),
                tmp / "large" / "out",
            )
    text = "\n".join(lines)
    print(text)
    for out in (
        ROOT / "benchmarks" / "results" / "pipeline.md",
        ROOT / "benchmarks" / "results" / "pipeline_section.md",
    ):
        out.parent.mkdir(parents=True, exist_ok=True)
        out.write_text(text + "\n")


if __name__ == "__main__":
    main()
