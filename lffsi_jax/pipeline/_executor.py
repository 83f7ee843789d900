"""Where ``lffsi run``'s per-item tasks run: in this process (``"synchronous"``), on an embedded
``dask.distributed.LocalCluster`` (``"local"``, ``workers`` processes) or on an existing Dask
cluster (``"tcp://host:8786"``, e.g. one started by dask-jobqueue on SLURM/PBS).

Every frame's surface and every frame's MART volume is a task; every frame pair's 3D PIV is a
task that waits for its two volumes. Tasks write their results themselves (atomically per
item, see ``_store``), so a worker killed mid-task loses only that task: the scheduler reruns it
elsewhere, and a rerun of ``lffsi run`` redoes only what is not marked done.
"""

from __future__ import annotations

import contextlib
import os

from tqdm.auto import tqdm

from lffsi_jax.pipeline._tasks import Context, pair_task, surface_task, volume_task

SCHEDULERS = ("local", "synchronous")


def _log(quiet: bool, msg: str) -> None:
    if not quiet:
        print(f"[lffsi run] {msg}", flush=True)


def _share_cores(client, quiet: bool) -> None:
    from lffsi_jax.pipeline._worker_cores import share_cores

    _log(quiet, f"CPU devices per worker: {share_cores(client)}")


@contextlib.contextmanager
def client_for(scheduler: str, workers: int | None, quiet: bool):
    """A ``dask.distributed.Client``: an embedded LocalCluster of ``workers`` single-threaded
    processes (default: the number of cores), or the cluster at the address ``scheduler``;
    each worker's CPU split into its share of its host's cores (``_share_cores``)."""
    from distributed import Client, LocalCluster

    if scheduler == "local":
        n = workers or max(1, os.cpu_count() or 1)
        with (
            LocalCluster(
                n_workers=n, threads_per_worker=1, processes=True, dashboard_address=":0"
            ) as cluster,
            Client(cluster) as client,
        ):
            client.wait_for_workers(n)
            _log(quiet, f"Dask LocalCluster: {n} workers; dashboard {client.dashboard_link}")
            _share_cores(client, quiet)
            yield client
    else:
        with Client(scheduler, timeout="30s") as client:
            _log(
                quiet,
                f"Dask cluster {scheduler}: {len(client.scheduler_info()['workers'])} workers; "
                f"dashboard {client.dashboard_link}",
            )
            _share_cores(client, quiet)
            yield client


def run_tasks(
    ctx: Context,
    todo: dict[str, list[int]],
    *,
    scheduler: str = "synchronous",
    workers: int | None = None,
    quiet: bool = False,
) -> None:
    """Run the surface, volume and pair tasks listed in ``todo`` (indices per stage)."""
    n = sum(len(v) for v in todo.values())
    if n == 0:
        return
    if scheduler == "synchronous":
        with tqdm(total=n, desc="frames and pairs", disable=quiet) as bar:
            for stage, fn in (
                ("surface", surface_task),
                ("volume", volume_task),
                ("pair", pair_task),
            ):
                for k in todo.get(stage, []):
                    fn(ctx, k)
                    bar.set_postfix_str(f"{stage} {k}")
                    bar.update(1)
        return
    from distributed import as_completed

    with client_for(scheduler, workers, quiet) as client:
        submit = lambda fn, k, *deps: client.submit(  # noqa: E731
            fn,
            ctx,
            k,
            *deps,
            pure=False,
            key=f"{fn.__name__}-{k}-{ctx.key}",
        )
        futures = [submit(surface_task, k) for k in todo.get("surface", [])]
        volumes = {k: submit(volume_task, k) for k in todo.get("volume", [])}
        futures += list(volumes.values())
        futures += [
            submit(pair_task, k, *(volumes[j] for j in (k, k + 1) if j in volumes))
            for k in todo.get("pair", [])
        ]
        with tqdm(total=n, desc="tasks on Dask workers", disable=quiet) as bar:
            for fut in as_completed(futures):
                fut.result()  # re-raises a task's error here, with its message
                bar.update(1)
