"""Running a sweep's chunks on a Dask cluster: one task per chunk, in worker processes.

`run_on_dask` submits one task per chunk not yet in the store (`SweepStore.done_chunks`)
to Dask's distributed scheduler: either a local cluster of ``workers`` processes
(``mole-jax sweep --workers N``) or a running scheduler at ``scheduler``
(``--scheduler tcp://HOST:PORT``: ``dask scheduler`` + ``dask worker``, or dask-jobqueue on
SLURM). Each task is `run_chunk_task`: in the worker process it rebuilds the `Sweep` from
the spec (JSON), compiles the chunk function once per process (later tasks of the same
sweep reuse it; JAX's persistent compilation cache serves other processes where the file
system is shared), runs its chunk and writes the chunk's region of the store. So the
store's done markers are the record of what is done, on a cluster as in one process: a
sweep interrupted on Dask resumes (``--resume``) with the chunks not yet written, in one
process or on Dask again.

A task that raises is retried (``retries``); a worker that dies while running a task (its
process killed, its node lost) costs that task, which the scheduler runs again elsewhere.
Each completed future is released at once, so a worker lost later does not make the
scheduler recompute chunks already written. A chunk that still fails is an error naming
the chunk and its members, raised once every other chunk has finished (those are in the
store, so ``--resume`` runs only the failed ones).

Dask is an optional dependency (``pip install mole_jax[distributed]``): it is imported
here, inside `run_on_dask`, so a sweep in one process never imports it.
"""

import contextlib
import hashlib
import json
import logging
import os
import pathlib
import time
from collections.abc import Iterator

import numpy as np

from .._devices import ENV_VAR as CPU_DEVICES_ENV_VAR, usable_cores
from .._progress import AbstractProgressMeter
from .._simulate import SimulationError
from ._spec import SweepError

#: Tries of a chunk task that raises: the first, then this many retries.
RETRIES = 2
#: Failed chunks, and members of each, named in the error (the rest are counted).
_SHOWN_CHUNKS = 3
_SHOWN_MEMBERS = 3


def _import_distributed():
    try:
        import distributed
    except ImportError:
        raise SweepError(
            "sweep: --workers and --scheduler run on Dask, which is not installed; "
            "install it with: pip install 'mole_jax[distributed]'"
        ) from None
    return distributed


def _members_text(sweep, index: np.ndarray) -> str:
    """``members 4 (drive.thrust_bar=5.0), 5 (...)`` and how many more."""
    shown = [f"{int(i)} ({sweep.spec.label(int(i))})" for i in index[:_SHOWN_MEMBERS]]
    more = len(index) - len(shown)
    return "members " + ", ".join(shown) + (f" and {more} more" if more > 0 else "")


def _failure(sweep, chunks, failed: list[tuple[int, BaseException]]) -> SimulationError:
    """One error naming every failed chunk (its members) and the first cause."""
    first_i, first_e = failed[0]
    cause = f"{type(first_e).__name__}: {first_e}"
    if isinstance(first_e, ModuleNotFoundError | ImportError):
        cause += " (is mole_jax installed where the Dask workers run?)"
    lines = [f"chunk {i} ({_members_text(sweep, chunks[i])})" for i, _ in failed[:_SHOWN_CHUNKS]]
    more = len(failed) - len(lines)
    what = lines[0] if len(failed) == 1 else f"{len(failed)} chunks: " + "; ".join(lines)
    what += f"; and {more} more" if more > 0 else ""
    return SimulationError(
        f"sweep on Dask: {what} failed after {RETRIES + 1} tries; chunk {first_i}: {cause}. "
        "The other chunks are in the store: rerun with --resume to run only the failed ones"
    )


def worker_devices(cores: int, workers: int, chunk_size: int) -> int:
    """XLA CPU devices per local worker: an equal share of the ``cores`` (at least one),
    lowered to a divisor of ``chunk_size`` so that the worker's `prepare` keeps the
    client's chunk size (it rounds the chunk size up to a multiple of its devices)."""
    share = max(cores // workers, 1)
    return max(d for d in range(1, share + 1) if chunk_size % d == 0)


@contextlib.contextmanager
def _local_cluster(distributed, workers: int, chunk_size: int) -> Iterator:
    """``workers`` worker processes on loopback, one thread each, no dashboard.

    Each worker gets its share of this machine's cores as XLA CPU devices
    (`worker_devices`), so the workers together use the cores once, not once each. The
    variable must be in the environment the worker processes are spawned with (Dask's
    ``pre-spawn-environ``, which sets it in this process too: restored on exit), since a
    worker may import mole_jax, which fixes its devices, before the nanny's ``env``
    applies (a spawned process first re-imports the main module, e.g. ``mole-jax``).
    """
    import dask

    env = {CPU_DEVICES_ENV_VAR: str(worker_devices(usable_cores(), workers, chunk_size))}
    spawn_env = {**dask.config.get("distributed.nanny.pre-spawn-environ", {}), **env}
    saved = {k: os.environ.get(k) for k in env}
    try:
        with dask.config.set({"distributed.nanny.pre-spawn-environ": spawn_env}):
            cluster = distributed.LocalCluster(
                n_workers=workers,
                threads_per_worker=1,
                processes=True,
                host="127.0.0.1",
                dashboard_address=None,
                # No dashboard, and the scheduler's HTTP routes (health, metrics) on a
                # free loopback port rather than 8787, which another cluster may hold.
                scheduler_kwargs={"dashboard": False, "dashboard_address": "127.0.0.1:0"},
                silence_logs=logging.ERROR,
                env=env,
            )
        with cluster:
            yield cluster
    finally:
        for k, v in saved.items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v


def _connect(distributed, scheduler: str):
    try:
        return distributed.Client(scheduler, timeout="30s")
    except (OSError, TimeoutError, ValueError) as e:
        raise SweepError(
            f"sweep: could not connect to the Dask scheduler at {scheduler} ({e}); start one "
            "with 'dask scheduler' and give its address, e.g. --scheduler tcp://HOST:8786"
        ) from None


def run_on_dask(
    sweep,
    store,
    *,
    workers: int | None = None,
    scheduler: str | None = None,
    progress: AbstractProgressMeter,
) -> dict:
    """Run the chunks of ``sweep`` not yet done in ``store`` as Dask tasks.

    **Arguments:**

    - `sweep`: the prepared `Sweep`.
    - `store`: its `SweepStore` (``store.path``: where the workers write; it must be on a
      file system they share with this process).
    - `workers`: start a local cluster of this many worker processes (one thread each).
    - `scheduler`: or the address of a running scheduler, ``tcp://HOST:PORT``.
    - `progress`: the meter, stepped once per chunk as chunks finish (in any order).

    **Returns:** timing and task statistics: ``run_s`` (wall time from submitting to the
    last chunk, s), ``chunks`` (tasks run), ``workers`` (at the start), ``task_s`` (total
    time inside the tasks, s).

    Raises `SweepError` if Dask is missing or the scheduler unreachable, and
    `mole_jax.SimulationError` naming the chunks (and their members) that failed after
    `RETRIES` retries.
    """
    if (workers is None) == (scheduler is None):
        raise ValueError("run_on_dask: give exactly one of workers and scheduler")
    if workers is not None and (isinstance(workers, bool) or workers < 1):
        raise SweepError(f"sweep: --workers must be a positive integer, got {workers!r}")
    distributed = _import_distributed()
    from ._store import run_chunk_task, spec_to_json

    chunks = sweep.chunks()
    done = store.done_chunks()
    todo = [i for i in range(len(chunks)) if i not in done]
    if not todo:
        progress.message(f"all {len(chunks)} chunks are already in the store")
        return {"run_s": 0.0, "chunks": 0, "workers": 0, "task_s": 0.0}
    text = spec_to_json(sweep.spec)
    options = {"num_save": sweep.num_save, "chunk_size": sweep.chunk_size,
               "fsync": getattr(store, "fsync", True)}  # fmt: skip
    store_path = str(pathlib.Path(store.path).resolve())
    # The key names the sweep and its store, so two sweeps (or one sweep into two stores)
    # on one scheduler never share a task.
    spec_hash = hashlib.sha256(json.dumps([text, options, store_path]).encode()).hexdigest()[:16]

    with contextlib.ExitStack() as stack:
        if workers is not None:
            with progress.phase(f"starting a local Dask cluster of {workers} worker processes"):
                cluster = stack.enter_context(
                    _local_cluster(distributed, workers, sweep.chunk_size)
                )
                client = stack.enter_context(distributed.Client(cluster))
            where = f"{workers} local Dask worker(s)"
        else:
            client = stack.enter_context(_connect(distributed, scheduler))
            where = f"the Dask scheduler at {scheduler}"
        n_workers = len(client.scheduler_info().get("workers", {}))
        if n_workers == 0:
            progress.message(f"no workers at {scheduler} yet: the chunks wait for the first")
        start = time.perf_counter()
        futures = {
            client.submit(
                run_chunk_task,
                text,
                options,
                i,
                store_path,
                retries=RETRIES,
                key=f"mole-jax-chunk-{i}-{spec_hash}",
                pure=False,
            ): i
            for i in todo
        }
        total = sum(len(chunks[i]) for i in todo)
        members = 0
        task_s = 0.0
        failed: list[tuple[int, BaseException]] = []
        progress.init(f"sweep of {sweep.size} members on {where}", total=len(todo), unit="chunks")
        for k, future in enumerate(distributed.as_completed(list(futures)), start=1):
            i = futures.pop(future)
            try:
                task_s += float(future.result().get("seconds", 0.0))
                members += len(chunks[i])
            except Exception as e:  # noqa: BLE001  (any task error is reported per chunk)
                failed.append((i, e))
            # Released at once, so that the scheduler holds no result a lost worker would
            # make it compute again (a task run again finds its chunk in the store, and
            # returns without computing it).
            future.release()
            elapsed = time.perf_counter() - start
            info = f"{members}/{total} members, {elapsed / max(members, 1) * 1e3:.1f} ms/member"
            progress.step(k, info + (f", {len(failed)} chunk(s) failed" if failed else ""))
        progress.close()
        run_s = time.perf_counter() - start
    if failed:
        raise _failure(sweep, chunks, sorted(failed, key=lambda f: f[0]))
    return {"run_s": run_s, "chunks": len(todo), "workers": n_workers, "task_s": task_s}
