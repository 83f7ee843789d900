"""``benchmarks/gpu.py --tiny``: the prepared device check runs end to end on the CPU and prints
its device line and one time-and-bound line per task (MART, 3D PIV, surface frame)."""

from __future__ import annotations

import os
import re
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def test_gpu_script_dry_run():
    env = {**os.environ, "PYTHONPATH": str(ROOT), "JAX_PLATFORMS": "cpu"}
    out = subprocess.run(
        [sys.executable, str(ROOT / "benchmarks" / "gpu.py"), "--tiny"],
        capture_output=True,
        text=True,
        env=env,
        timeout=900,
        cwd=ROOT,
    )
    assert out.returncode == 0, out.stderr[-3000:]
    lines = out.stdout.splitlines()
    assert re.match(r"device: cpu .*GiB, copy rate [\d.]+ GB/s", lines[0]), lines[0]
    timed = re.compile(
        r"^(mart|piv3d|surface frame) .*: ([\d.e+-]+) s; bound ([\d.e+-]+) s → ([\d.]+)×"
    )
    found = {m.group(1): m for m in map(timed.match, lines) if m}
    assert set(found) == {"mart", "piv3d", "surface frame"}, out.stdout
    for m in found.values():
        seconds, bound = float(m.group(2)), float(m.group(3))
        assert (
            seconds > 0
            and bound > 0
            and abs(seconds / bound - float(m.group(4))) < 0.06 * seconds / bound + 0.1
        )
    # the tiny 3D PIV recovers its imposed shift: the run did real work
    rms = float(re.search(r"RMS ([\d.]+) voxel", found["piv3d"].string).group(1))
    assert rms < 0.2, found["piv3d"].string
