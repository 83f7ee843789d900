"""Dask workers get their share of their host's cores as JAX CPU devices (``_worker_cores``),
also a worker that the nanny restarts."""

from __future__ import annotations

import pytest

distributed = pytest.importorskip("distributed")

from lffsi_jax._devices import usable_cores  # noqa: E402
from lffsi_jax.pipeline._worker_cores import share_cores, worker_devices  # noqa: E402


@pytest.mark.parametrize("n_workers", [1, 2])
def test_workers_split_their_share_of_the_cores(n_workers):
    cores = usable_cores()
    with (
        distributed.LocalCluster(
            n_workers=n_workers, threads_per_worker=1, processes=True, dashboard_address=None
        ) as cluster,
        distributed.Client(cluster) as client,
    ):
        client.wait_for_workers(n_workers)
        assert sorted(client.run(worker_devices).values()) == [0] * n_workers  # not split yet
        want = [max(1, cores // n_workers)] * n_workers
        assert share_cores(client) == want
        if n_workers == 1:  # a restarted worker gets the plugin again, before any JAX work
            client.restart()
            client.wait_for_workers(1)
            assert sorted(client.run(worker_devices).values()) == want
            got = client.submit(lambda: __import__("jax").device_count(), pure=False).result()
            assert got == want[0]
