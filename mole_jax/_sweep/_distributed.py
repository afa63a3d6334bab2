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

**Security.** A Dask scheduler runs whatever a client sends it, and its workers run it as
the user who started them: anyone who can reach a plain ``tcp://`` scheduler's port can
run code as that user. ``tls://`` addresses with certificates (``security``: a
`distributed.security.Security`, the files of `tls_files`, or Dask's own configuration,
``distributed.comm.tls``) make the scheduler accept only clients and workers whose
certificates its CA signed, and encrypt the traffic; a local cluster can use temporary
certificates made for it (``security=True``; needs the ``cryptography`` package).
`exposure` is the warning for a plain address that is not on loopback.

Dask is an optional dependency (``pip install mole_jax[distributed]``): it is imported
here, inside `run_on_dask`, so a sweep in one process never imports it.
"""

import contextlib
import dataclasses
import hashlib
import ipaddress
import json
import logging
import os
import pathlib
import socket
import time
import urllib.parse
from collections.abc import Iterator

import numpy as np

from .._devices import ENV_VAR as CPU_DEVICES_ENV_VAR, usable_cores
from .._progress import AbstractProgressMeter, QuietProgressMeter
from .._simulate import SimulationError
from ._batch import ChunkRunner
from ._prepare import prepare
from ._spec import SweepError
from ._store import open_store
from ._template import spec_from_json, spec_to_json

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
            "sweep: workers and a scheduler run on Dask, which is not installed; "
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
        "The other chunks are in the store: resume the sweep to run only the failed ones"
    )


def exposure(address: str) -> str | None:
    """The warning for a scheduler ``address`` that is plain (``tcp://``, or no protocol)
    on a host that is not loopback, or None (``tls://``, or loopback)."""
    scheme, sep, _ = address.partition("://")
    if sep and scheme.lower() not in ("tcp", "ws"):
        return None
    host = urllib.parse.urlsplit(address if sep else f"tcp://{address}").hostname or ""
    try:
        loopback = ipaddress.ip_address(host).is_loopback
    except ValueError:
        try:
            loopback = all(
                ipaddress.ip_address(info[4][0]).is_loopback
                for info in socket.getaddrinfo(host, None)
            )
        except (OSError, UnicodeError, ValueError):
            loopback = False
    if loopback:
        return None
    return (
        f"{address} is plain TCP on a network address: anyone who can reach that port can "
        "run code as you on the scheduler's workers, and read the sweep's data on the way; "
        "use a tls:// scheduler with certificates (docs/sweeps.md)"
    )


def _security(distributed, security, local: bool):
    """``security`` as a `distributed.security.Security`, or None (Dask's configuration)."""
    if security is None or isinstance(security, distributed.security.Security):
        return security
    if security is True:
        if not local:
            raise SweepError("sweep: temporary certificates (security=True) are for workers only")
        try:
            return distributed.security.Security.temporary()
        except ImportError:
            raise SweepError(
                "sweep: temporary certificates are made with the cryptography package, "
                "which is not installed: pip install 'mole_jax[distributed]'"
            ) from None
    if isinstance(security, dict):
        return distributed.security.Security(require_encryption=True, **security)
    raise TypeError(f"security: a Security, a dict of its arguments or True, not {security!r}")


def worker_devices(cores: int, workers: int, chunk_size: int) -> int:
    """XLA CPU devices per local worker: an equal share of the ``cores`` (at least one),
    lowered to a divisor of ``chunk_size`` so that the worker's `prepare` keeps the
    client's chunk size (it rounds the chunk size up to a multiple of its devices)."""
    share = max(cores // workers, 1)
    return max(d for d in range(1, share + 1) if chunk_size % d == 0)


@contextlib.contextmanager
def _local_cluster(distributed, workers: int, chunk_size: int, security=None) -> Iterator:
    """``workers`` worker processes on loopback, one thread each, no dashboard; with
    ``security`` (a `distributed.security.Security`), over TLS.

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
                **({"security": security, "protocol": "tls://"} if security else {}),
            )
        with cluster:
            yield cluster
    finally:
        for k, v in saved.items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v


class UnreachableScheduler(SweepError):
    """No Dask scheduler answered at ``scheduler`` (``why``: the connection's error); the
    message says what to check (the command line says it in its options' terms)."""

    def __init__(self, scheduler: str, why: str):
        self.scheduler, self.why = scheduler, why
        self.tls = scheduler.lower().startswith("tls://")
        hint = (
            "check the certificates (the security argument, or Dask's distributed.comm.tls "
            "configuration): they must be signed by the CA the scheduler trusts"
            if self.tls
            else "start one with 'dask scheduler' and give its address, e.g. tls://HOST:8786 "
            "(or tcp:// on a trusted network)"
        )
        super().__init__(self.prefix() + hint)

    def prefix(self) -> str:
        return f"sweep: could not connect to the Dask scheduler at {self.scheduler} ({self.why}); "


def _connect(distributed, scheduler: str, security=None):
    try:
        # Not the default client: a Client that fails to connect is never closed, and as
        # the default it would leave Dask's configuration pointing at it.
        return distributed.Client(scheduler, timeout="30s", security=security, set_as_default=False)
    except (OSError, TimeoutError, ValueError, TypeError) as e:
        why = " ".join(str(e).split()) or type(e).__name__
        raise UnreachableScheduler(scheduler, why) from None


def run_on_dask(
    sweep,
    store,
    *,
    workers: int | None = None,
    scheduler: str | None = None,
    security=None,
    progress: AbstractProgressMeter,
) -> dict:
    """Run the chunks of ``sweep`` not yet done in ``store`` as Dask tasks.

    **Arguments:**

    - `sweep`: the prepared `Sweep`.
    - `store`: its `SweepStore` (``store.path``: where the workers write; it must be on a
      file system they share with this process).
    - `workers`: start a local cluster of this many worker processes (one thread each).
    - `scheduler`: or the address of a running scheduler, ``tls://HOST:PORT`` (or
      ``tcp://``: see the module docstring).
    - `security`: TLS credentials: a `distributed.security.Security`, a dict of its
      arguments (`tls_files`), True (a local cluster only: temporary certificates made
      for it), or None (Dask's configuration; a local cluster: none).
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
        raise SweepError(f"sweep: workers must be a positive integer, got {workers!r}")
    distributed = _import_distributed()
    security = _security(distributed, security, local=workers is not None)
    chunks = sweep.chunks()
    done = store.done_chunks()
    todo = [i for i in range(len(chunks)) if i not in done]
    if not todo:
        progress.message(f"all {len(chunks)} chunks are already in the store")
        return {"run_s": 0.0, "chunks": 0, "workers": 0, "task_s": 0.0}
    text = spec_to_json(sweep.spec)
    options = {
        "num_save": sweep.num_save,
        "chunk_size": sweep.chunk_size,
        "fsync": getattr(store, "fsync", True),
    }
    store_path = str(pathlib.Path(store.path).resolve())
    # The key names the sweep and its store, so two sweeps (or one sweep into two stores)
    # on one scheduler never share a task.
    spec_hash = hashlib.sha256(json.dumps([text, options, store_path]).encode()).hexdigest()[:16]

    with contextlib.ExitStack() as stack:
        if workers is not None:
            with progress.phase(f"starting a local Dask cluster of {workers} worker processes"):
                cluster = stack.enter_context(
                    _local_cluster(distributed, workers, sweep.chunk_size, security)
                )
                client = stack.enter_context(distributed.Client(cluster))
            where = f"{workers} local Dask worker(s)" + (" over TLS" if security else "")
        else:
            client = stack.enter_context(_connect(distributed, scheduler, security))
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
        progress.init(f"sweep of {sweep.size} members on {where}", total=len(todo), unit="chunks")
        task_s, failed = _gather(distributed, client, futures, chunks, start, progress)
        progress.close()
        run_s = time.perf_counter() - start
    if failed:
        raise _failure(sweep, chunks, sorted(failed, key=lambda f: f[0]))
    return {"run_s": run_s, "chunks": len(todo), "workers": n_workers, "task_s": task_s}


def _gather(distributed, client, futures: dict, chunks, start: float, progress):
    """Wait for the chunk tasks ``futures`` (future -> chunk) as they complete, stepping
    ``progress``; returns the time spent inside them (s) and the chunks that failed, each
    with its error."""
    total = sum(len(chunks[i]) for i in futures.values())
    members = 0
    task_s = 0.0
    failed: list[tuple[int, BaseException]] = []
    completed = distributed.as_completed(list(futures), loop=client.loop)
    for k, future in enumerate(completed, start=1):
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
    return task_s, failed


#: ChunkRunners of this worker process, by sweep: compiled once per process.
_RUNNERS: dict = {}


def run_chunk_task(spec_json: str, options: dict, chunk_index: int, store_path: str) -> dict:
    """Run chunk ``chunk_index`` of the sweep ``spec_json`` (`spec_to_json`) and write it
    into the store at ``store_path``: the task a Dask worker runs. ``options`` go to
    `prepare` (``num_save``, ``chunk_size``: the store's), but ``fsync``, the store's
    (`open_store`). Returns ``num_steps`` (the chunk's member steps), ``members`` and
    ``seconds``."""
    start = time.perf_counter()
    key = (spec_json, json.dumps(options, sort_keys=True), str(store_path))
    options = dict(options)
    fsync = bool(options.pop("fsync", True))
    if key not in _RUNNERS:
        import jax

        spec = spec_from_json(spec_json)
        # As many of this process's devices as divide the client's chunk size (`prepare`
        # rounds it up to a multiple of the devices), and the client's spec (``options``
        # only fill in its defaults): so the chunks and the store's hash are the client's.
        devices = jax.devices()
        if options.get("chunk_size"):
            c = options["chunk_size"]
            devices = devices[: max(d for d in range(1, len(devices) + 1) if c % d == 0)]
        sw = dataclasses.replace(prepare(spec, devices=devices, **options), spec=spec)
        runner = ChunkRunner(sw)
        runner.compile(QuietProgressMeter())
        store = open_store(store_path, sw, resume=True, summaries_only=None, fsync=fsync)
        _RUNNERS[key] = (sw, runner, store)
    sw, runner, store = _RUNNERS[key]
    index = sw.chunks()[chunk_index]
    if chunk_index in store.done_chunks():  # a retried task whose first try finished
        return {"num_steps": 0, "members": 0, "seconds": time.perf_counter() - start}
    r = runner(index)
    store.write_chunk(chunk_index, index, r)
    store.flush()  # the client takes a finished task for a chunk flagged done
    return {
        "num_steps": int(np.sum(r.num_steps)),
        "members": len(index),
        "seconds": time.perf_counter() - start,
    }
