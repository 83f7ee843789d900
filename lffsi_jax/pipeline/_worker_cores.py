"""Each Dask worker's CPU split into its share of its host's cores (``lffsi_jax._devices``):
one worker on a 16-core node gets 16 CPU devices, a LocalCluster of one worker per core gets
1 each. A worker plugin, so a worker that joins or is restarted later gets its share too
(before its first task, i.e. before JAX starts its backend there)."""

from __future__ import annotations

from collections import Counter

from distributed import WorkerPlugin
from distributed.comm import get_address_host

from lffsi_jax._devices import usable_cores, use_host_cores


class ShareCores(WorkerPlugin):
    """``hosts``: workers per host address (a host not listed has one)."""

    name = "lffsi-share-cores"

    def __init__(self, hosts: dict[str, int]):
        self.hosts = dict(hosts)

    def setup(self, worker) -> None:
        n = self.hosts.get(get_address_host(worker.address), 1)
        worker.lffsi_cpu_devices = use_host_cores(max(1, usable_cores() // max(1, n)))


def worker_devices(dask_worker) -> int:
    """The CPU devices the plugin gave a worker (``client.run(worker_devices)``)."""
    return getattr(dask_worker, "lffsi_cpu_devices", 0)


def share_cores(client) -> list[int]:
    """Register :class:`ShareCores` for the client's workers; returns their device counts."""
    hosts = Counter(info["host"] for info in client.scheduler_info()["workers"].values())
    client.register_plugin(ShareCores(hosts))
    return sorted(client.run(worker_devices).values())
