"""Independent work spread over the local devices: several GPUs, or a CPU split into one device
per core.

XLA:CPU runs a ``lax.map``'s iterations, and two independent loops of one program, one after
another (measured: two maps over halves of a batch of FFT windows took the time of one map over
all of it); each iteration's operations use the intra-op threads only where they are large. The
chain's per-item loops (the 80 view pairs of disparity bundling, the window chunks of 3D PIV)
are such maps. With JAX's CPU split into devices (``use_host_cores``, before JAX starts its
backend) ``device_map`` hands each device a share of the items (``jax.shard_map``); each device
runs the same per-item program as ``lax.map`` does, so the results do not depend on the number
of devices. With one device it *is* ``lax.map``. Not used where a call is short: a shard_map
over 2 CPU devices costs milliseconds (the particle splat of a 899×674 frame took 25 instead of
5 ms).
"""

from __future__ import annotations

import math
import os
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
from jax import lax
from jax.sharding import Mesh, PartitionSpec


def _quota_cores(cpu_max: str) -> int | None:
    """Cores a cgroup-v2 ``cpu.max`` line allows (``"200000 100000"``: 2; ``"max …"``: None)."""
    quota, period = [*cpu_max.split(), "100000"][:2]
    return None if quota == "max" else max(1, math.ceil(int(quota) / int(period)))


def usable_cores() -> int:
    """Cores this process may use: its CPU affinity, capped by a cgroup CPU quota (a container
    given ``--cpus 2`` on a 64-core host sees 64 cores in its affinity)."""
    n = (len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count()) or 1
    try:
        quota = _quota_cores(Path("/sys/fs/cgroup/cpu.max").read_text())
    except (OSError, ValueError):
        quota = None
    return max(1, min(n, quota or n))


def use_host_cores(n: int | None = None) -> int:
    """Split JAX's CPU backend into ``n`` devices, so ``device_map`` runs independent items on
    every core. ``n`` None: the cores this process may use, unless the environment chose
    (``JAX_NUM_CPU_DEVICES``, or ``--xla_force_host_platform_device_count`` in ``XLA_FLAGS``).
    Must run before JAX makes its backend (the first array or ``jax.devices()``); afterwards it
    changes nothing. Returns the number of CPU devices in effect."""
    if n is None:
        if "JAX_NUM_CPU_DEVICES" in os.environ or "host_platform_device_count" in os.environ.get(
            "XLA_FLAGS", ""
        ):
            return len(jax.devices("cpu"))
        n = usable_cores()
    try:
        jax.config.update("jax_num_cpu_devices", max(1, int(n or 1)))
    except RuntimeError:  # the backend is up already: keep what it has
        pass
    return len(jax.devices("cpu"))


def device_map(fn, xs, *, batch_size: int | None = None):
    """``lax.map(fn, xs, batch_size=batch_size)`` with the items split over the local devices.

    Args:
        fn: one item → pytree of arrays; it may close over arrays (every device gets them).
        xs: pytree of arrays with a common leading axis of n items.
        batch_size: items each device's ``lax.map`` takes at once (None: one at a time).

    Returns:
        the pytree of stacked results, leading axis n, as ``lax.map`` gives it.
    """
    devices = jax.local_devices()
    nd = len(devices)
    n = jax.tree.leaves(xs)[0].shape[0]
    if nd == 1 or n < 2:
        return lax.map(fn, xs, batch_size=batch_size)
    nd = min(nd, n)
    per = -(-n // nd)
    # pad by repeating the last item (a real input: no NaN or empty-window paths), cut after
    pad = per * nd - n
    padded = jax.tree.map(
        lambda x: jnp.concatenate([x, jnp.repeat(x[-1:], pad, 0)]) if pad else x, xs
    )
    mesh = Mesh(np.asarray(devices[:nd]), ("items",))
    spec = PartitionSpec("items")

    def shard(part):
        return lax.map(fn, part, batch_size=None if batch_size is None else min(batch_size, per))

    out = jax.shard_map(shard, mesh=mesh, in_specs=spec, out_specs=spec, check_vma=False)(padded)
    return jax.tree.map(lambda x: x[:n], out)
