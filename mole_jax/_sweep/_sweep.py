"""Running a sweep: every member of one model structure in one batched, jitted solve.

All members share one structure (soil model, projection, memory, driver, actuation,
number of layers), so they are one `Model` pytree with a leading batch axis, built by
`mole_jax._config.load_members` (the swept keys validated as arrays, the model built by
one traced function: no configuration load per member), and run by one jitted ``vmap``
of `mole_jax.solve` + `mole_jax.outputs`. The batch is cut into chunks of a fixed size
(the last one padded by repeating a member, padding dropped), so one compilation serves
every chunk and memory stays bounded: about `Sweep.bytes_per_member` of saved arrays per
member, times the chunk size, while a chunk runs. Each chunk is placed on
``jax.devices()`` with a `jax.sharding.NamedSharding` over a 1-D mesh whose axis is the
batch, so several devices share the batch.

**Time alignment.** Members may last different times (speed, depths, ``drive.duration``).
Every member saves the same number ``n`` of states, at ``t_i = linspace(0, T_i, n)``; the
results share the axis ``progress = t / T_i`` in [0, 1], with each member's ``t`` (s) as a
variable. For tracking runs the planned arc length ``s_ref`` (m) and planned depth
``x_ref`` (m) are variables on the same axis, so members can be compared at equal planned
depth (``Rc_over_R`` against ``x_ref``), not only at equal fraction of the run.

**Summaries** (``max_*``, ``mean_*``, ``rms_error``) are taken over the saved states, so a
narrow peak (``F_over_P`` spikes where the plan changes segment) is caught only as well as
``num_save`` resolves it: use a few hundred saved states for a 5,000 s run.
"""

import concurrent.futures
import dataclasses
import importlib
import pathlib
import resource
import sys
import threading
import time
from collections.abc import Sequence

import numpy as np

from .._progress import AbstractProgressMeter, QuietProgressMeter, TextProgressMeter
from . import _prepare
from ._batch import ChunkRunner
from ._dataset import COLUMNS, chunk_summaries, dataset
from ._prepare import (
    DEFAULT_CHUNK_SIZE as DEFAULT_CHUNK_SIZE,
    DEFAULT_NUM_SAVE as DEFAULT_NUM_SAVE,
    PreparedSweep,
)
from ._spec import SweepError, SweepSpec
from ._store import open_store


@dataclasses.dataclass
class Sweep(PreparedSweep):
    """A validated sweep, ready to run: the batched members and the batch layout.

    Build with `prepare`; `run` gives the `xarray.Dataset`. The members and their layout
    (``members``, ``chunks()``, ``ts()``, ``member()``, ``num_chunks``) are those of
    `mole_jax._sweep._prepare.PreparedSweep`. ``bytes_per_member`` is the memory of one
    member's saved arrays (states and output columns, float64); a chunk holds
    ``chunk_size`` members' worth while it runs, and the results hold all members'.
    """

    def run(
        self,
        progress: AbstractProgressMeter | None = None,
        *,
        store: str | pathlib.Path | None = None,
        resume: bool = False,
        summaries_only: bool | None = False,
        workers: int | None = None,
        scheduler: str | None = None,
        fsync: bool = True,
        security=None,
    ):
        """Run the sweep; returns its `xarray.Dataset` (see `sweep`).

        With ``store`` (a ``.zarr`` path), each chunk is written into the zarr store as it
        finishes and the dataset is opened from it at the end (memory bounded by one
        chunk); ``resume``: continue a store an earlier run of the same sweep left
        unfinished, running only its chunks not yet done. ``summaries_only``: per-member
        variables only, no trajectories (None, resuming: as the store was made).
        ``workers`` or ``scheduler``: run the chunks as Dask tasks (a local cluster of that
        many worker processes, or the scheduler at that address) that write into
        ``store``; ``security``: their TLS credentials (`run_on_dask`). ``fsync``: sync
        each chunk's files to disk before flagging it done (`open_store`).
        """
        # The dataset at the end needs xarray (and pandas), slow to import: in a thread
        # while the sweep runs, which leaves Python's lock free for most of it.
        threading.Thread(target=_preload_xarray, daemon=True).start()
        if store is None:
            if resume or workers is not None or scheduler is not None:
                what = "resume" if resume else "a sweep on Dask"
                raise SweepError(f"sweep: {what} needs a store (a .zarr path)")
            sink = _InMemory(self, bool(summaries_only))
            return sink.finish(*_run(self, progress or QuietProgressMeter(), sink))
        sink = self.run_to_store(
            store,
            progress,
            resume=resume,
            summaries_only=summaries_only,
            workers=workers,
            scheduler=scheduler,
            fsync=fsync,
            security=security,
        )
        return sink.dataset()

    def run_to_store(
        self,
        store: str | pathlib.Path,
        progress: AbstractProgressMeter | None = None,
        *,
        resume: bool = False,
        summaries_only: bool | None = False,
        workers: int | None = None,
        scheduler: str | None = None,
        fsync: bool = True,
        security=None,
        lock: bool = True,
    ):
        """Run the sweep into the zarr store at ``store`` (arguments as `run`) and close
        it; returns the `SweepStore`, whose ``dataset()`` is what `run` returns. Unlike
        `run`, nothing here imports xarray: ``summary.csv`` of a large sweep is written
        from the store (``write_summary_csv``) without it.

        ``lock``: hold ``<store>.lock`` for the run (`mole_jax._lock`), so that another
        process writing the same store is refused (`mole_jax._lock.LockedError`, a
        `ConfigError`); False where the caller holds a lock that covers the store (the
        command line locks its whole output folder)."""
        from .._lock import hold

        progress = progress or QuietProgressMeter()
        if not lock:
            return self._run_to_store(
                store, progress, resume, summaries_only, workers, scheduler, fsync, security
            )
        with hold(store, "mole_jax sweep", f"the sweep store {store}") as held:
            if held.took_over:
                progress.message(held.took_over)
            return self._run_to_store(
                store, progress, resume, summaries_only, workers, scheduler, fsync, security
            )

    def _run_to_store(
        self, store, progress, resume, summaries_only, workers, scheduler, fsync, security
    ):
        distributed = workers is not None or scheduler is not None
        if distributed or resume:
            opened = dict(resume=resume, summaries_only=summaries_only, fsync=fsync)
            sink = open_store(store, self, **opened)
            checked = _repair(sink, progress) if resume else {}
            if distributed:
                timing, memory = _run_on_dask(self, progress, sink, workers, scheduler, security)
            else:
                timing, memory = _run(self, progress, sink)
            sink.close({**timing, **checked}, memory)
            return sink
        # A new store's template is written in a thread while the chunk program loads (or
        # compiles) and the first chunk runs (it mostly waits on files); only the first
        # chunk's write waits for it.
        start = time.perf_counter()
        runner = ChunkRunner(self)
        with concurrent.futures.ThreadPoolExecutor(1) as pool:
            making = pool.submit(
                open_store,
                store,
                self,
                resume=False,
                summaries_only=summaries_only,
                fsync=fsync,
            )
            t_compile = runner.compile(progress)
            timing, memory = _run(self, progress, _Pending(making), runner, t_compile, start)
            sink = making.result()
        sink.close(timing, memory)
        return sink


def _repair(store, progress) -> dict:
    """Verify the chunks a store being resumed has flagged done, and clear the flags of
    those that fail, so that the run redoes them (`SweepStore.repair`); says which on
    ``progress``. Returns the figures for the run's timing."""
    start = time.perf_counter()
    check = store.repair()
    for i, why in sorted(check.corrupt.items()):
        n = len(check.members([i]))
        progress.message(f"resuming: chunk {i} ({n} members) is corrupt, redoing it: {why}")
    return {
        "verify_s": time.perf_counter() - start,
        "verified_chunks": len(check.verified),
        "redone_chunks": len(check.corrupt),
    }


class _Pending:
    """A new `SweepStore` whose template is still being written (``making``, a future of
    `open_store`): no chunk is done yet, and a chunk's write waits for the template."""

    def __init__(self, making: concurrent.futures.Future):
        self._making = making

    def done_chunks(self) -> set[int]:
        return set()

    def write_chunk(self, chunk_index: int, index: np.ndarray, result) -> None:
        self._making.result().write_chunk(chunk_index, index, result)


def prepare(
    base: dict | str | pathlib.Path | SweepSpec | None,
    axes: dict[str, Sequence] | None = None,
    *,
    mode: str = "grid",
    num_save: int | None = None,
    chunk_size: int | None = None,
    devices: Sequence | None = None,
    order: str = "given",
) -> "Sweep":
    """Validate a sweep and build its batched members (no integration yet).

    ``base`` may be a `SweepSpec` (then the other arguments override its options), a run
    configuration dict, a TOML path, or None (Table 2 defaults). Raises `SweepError` /
    `ConfigError` with a one-line message naming the key (and the member, for a bad value).
    ``devices`` default to ``jax.devices()`` (one per core on CPU: see `mole_jax._devices`);
    ``order`` is ``"given"`` (default: chunks cut along the members' own order) or
    ``"cost"`` (members sorted into chunks by `expected_cost`; see `mole_jax._sweep._order`
    for why it is not the default).
    """
    prepared = _prepare.prepare(
        base,
        axes,
        mode=mode,
        num_save=num_save,
        chunk_size=chunk_size,
        devices=devices,
        order=order,
    )
    return Sweep(**{f.name: getattr(prepared, f.name) for f in dataclasses.fields(prepared)})


def sweep(
    base: dict | str | pathlib.Path | SweepSpec | None,
    axes: dict[str, Sequence] | None = None,
    *,
    mode: str = "grid",
    num_save: int | None = None,
    chunk_size: int | None = None,
    devices: Sequence | None = None,
    progress: AbstractProgressMeter | bool | None = None,
    store: str | pathlib.Path | None = None,
    resume: bool = False,
    summaries_only: bool | None = None,
    order: str = "given",
    workers: int | None = None,
    scheduler: str | None = None,
    fsync: bool = True,
    security=None,
):
    """Run a parametric sweep and return its results as an `xarray.Dataset`.

    **Arguments:**

    - `base`: the base run configuration (dict in the schema of docs/configuration.md,
      TOML path, or None for Table 2), or a `SweepSpec` (from `load_sweep`).
    - `axes`: dotted key -> list of values, e.g. ``{"plan.radius": [30.0, 100.0, 300.0]}``;
      list keys take a list of lists (``{"soil.k1": [[1.0, 100.0, 1.0], ...]}``).
    - `mode`: ``"grid"`` (Cartesian product; one dimension per key) or ``"zip"`` (aligned
      lists; one ``member`` dimension with the keys as coordinates on it).
    - `num_save`: saved states per member (see `SweepSpec`).
    - `chunk_size`: members per compiled batch (see `SweepSpec`).
    - `devices`: devices to shard each chunk over (default ``jax.devices()``).
    - `progress`: an `AbstractProgressMeter`, or True for text on stderr.
    - `store`: a zarr store path (``.zarr``): each chunk is written into it as it
      finishes, so memory holds one chunk, and the dataset is read from it (lazily);
      None: the results are held in memory. The store is locked while it is written
      (``<store>.lock``): another process writing it is refused (`ConfigError`).
    - `resume`: continue the ``store`` an interrupted run of this same sweep left,
      running only the chunks not yet in it (`SweepError` if it was another sweep's);
      the chunks it holds are verified against their checksums first, and those that
      fail (cut short, altered, missing) run again.
    - `fsync`: sync each chunk's files to disk before flagging it done (default), so
      that a flag survives a power loss only with its data; False is faster, and
      durable against a killed process only.
    - `summaries_only`: per-member variables only, no trajectories (default: the spec's
      ``summaries_only``, False).
    - `order`: ``"given"`` (default: chunks in member order, where a grid's neighbours,
      alike in cost, share a chunk) or ``"cost"`` (sorted by an expected cost: see
      `mole_jax._sweep._order`); results are in member order either way.
    - `workers`, `scheduler`: run the chunks on a local Dask cluster of ``workers``
      processes, or on the running Dask scheduler at ``scheduler`` (needs a ``store``
      every worker can reach, and ``pip install mole_jax[distributed]``); `security`:
      their TLS credentials (``True``: temporary ones for a local cluster; see
      `mole_jax._sweep._distributed.run_on_dask`).

    **Returns:** an `xarray.Dataset` with dimensions ``(*swept keys, "progress")``:
    variables named as the trajectory columns (`mole_jax.TRAJECTORY_COLUMNS` and
    `mole_jax.EXTRA_COLUMNS`, ``units`` attributes), per-member summaries without the
    ``progress`` axis (`SUMMARY_UNITS`, ``status``, ``warnings``), and attributes
    ``configuration`` (the resolved base, JSON), ``mole_jax_version``, ``sweep`` (the
    spec, JSON) and the memory figures. A member whose solver fails does not fail the
    others: its ``status`` says why.
    """
    prepared = prepare(
        base,
        axes,
        mode=mode,
        num_save=num_save,
        chunk_size=chunk_size,
        devices=devices,
        order=order,
    )
    if progress is True:
        progress = TextProgressMeter()
    if summaries_only is None:
        summaries_only = prepared.spec.summaries_only
    return prepared.run(
        progress or None,
        store=store,
        resume=resume,
        summaries_only=summaries_only,
        workers=workers,
        scheduler=scheduler,
        fsync=fsync,
        security=security,
    )


class _InMemory:
    """Every member's results in memory (the sink of a sweep run without a store): the
    same interface as `SweepStore`, for sweeps whose results fit in memory."""

    def __init__(self, sw: Sweep, summaries_only: bool):
        self.sweep = sw
        self.summaries_only = summaries_only
        n, size = sw.num_save, sw.size
        self._cols = {} if summaries_only else {c: np.empty((size, n)) for c in COLUMNS}
        self._summaries: dict[str, np.ndarray] = {}

    def done_chunks(self) -> set[int]:
        return set()

    def write_chunk(self, chunk_index: int, index: np.ndarray, result) -> None:
        for c, a in self._cols.items():
            row = 0
            for block in result.columns.blocks(c):  # as the devices hold them: no join
                a[index[row : row + len(block)]] = block
                row += len(block)
        for name, v in chunk_summaries(self.sweep, index, result).items():
            if name not in self._summaries:
                self._summaries[name] = np.empty(self.sweep.size, dtype=v.dtype)
            self._summaries[name][index] = v

    def finish(self, timing: dict, memory: dict):
        return dataset(
            self.sweep,
            self._cols,
            self._summaries,
            memory,
            timing,
            summaries_only=self.summaries_only,
        )


def preload_zarr() -> None:
    """Import zarr in a daemon thread, for a store about to be written: the store's
    template would otherwise wait for the import (the command line starts this before it
    reads the sweep file)."""
    if "zarr" not in sys.modules:
        threading.Thread(target=importlib.import_module, args=("zarr",), daemon=True).start()


def _preload_xarray() -> None:
    """Import xarray, and let it look up the array libraries its first `xarray.Variable`
    checks for: where dask is installed, that imports ``dask.array``."""
    xr = importlib.import_module("xarray")
    xr.Variable(("member",), np.zeros(1))


def _run(sw: Sweep, progress, sink, runner=None, t_compile=None, start=None):
    """Run the chunks ``sink`` has not recorded as done, one at a time, writing each
    into ``sink`` (a `SweepStore` or `_InMemory`) as it finishes; returns the run's
    timing and memory figures (for the sink's ``finish`` or ``close``).
    ``runner``: a `ChunkRunner` of ``sw`` already compiled (in ``t_compile`` s, the run
    having started at ``start``)."""
    start = time.perf_counter() if start is None else start
    chunks = sw.chunks()
    done = sink.done_chunks()
    todo = [ci for ci in range(len(chunks)) if ci not in done]
    if runner is None:
        runner = ChunkRunner(sw)
        t_compile = runner.compile(progress) if todo else 0.0

    rss0 = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    t_run = time.perf_counter()
    t_write = 0.0
    members = sum(len(chunks[ci]) for ci in done)
    ran = 0
    label = f"sweep of {sw.size} members" + (f", {len(done)} chunk(s) done before" if done else "")
    progress.init(label, total=len(chunks), unit="chunks")

    def write(ci, index, r) -> float:
        t = time.perf_counter()
        sink.write_chunk(ci, index, r)
        return time.perf_counter() - t

    # Chunk i + 1 is submitted before chunk i is fetched, so the devices do not wait for
    # the host between chunks (3 % of the kernel's time here), and chunk i is written
    # in a thread while chunk i + 1 runs: at most three chunks' results are held, and
    # the solve does not wait for the disk.
    with concurrent.futures.ThreadPoolExecutor(1) as writer:
        pending = None
        running = runner.submit(chunks[todo[0]]) if todo else None
        for k, ci in enumerate(todo):
            step = len(done) + k + 1
            index = chunks[ci]
            following = runner.submit(chunks[todo[k + 1]]) if k + 1 < len(todo) else None
            r = runner.fetch(running)
            running = following
            if pending is not None:
                t_write += pending.result()
            pending = writer.submit(write, ci, index, r)
            members += len(index)
            ran += len(index)
            elapsed = time.perf_counter() - t_run
            info = f"{members}/{sw.size} members, {elapsed / ran * 1e3:.1f} ms/member"
            progress.step(step, info)
        if pending is not None:
            t_write += pending.result()
    progress.close()
    t_run = time.perf_counter() - t_run
    rss1 = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    mem = runner.memory
    chunk = sw.chunk_size
    memory = {
        "bytes_per_member": sw.bytes_per_member,
        "chunk_size": chunk,
        "num_chunks": len(chunks),
        "chunk_saved_bytes": sw.bytes_per_member * chunk,
        **{f"xla_{k}": v for k, v in mem.items()},
        "xla_peak_bytes_per_member": (sum(mem.values()) // chunk) if mem else None,
        "max_rss_increase_bytes": max(rss1 - rss0, 0) * 1024,
        "max_rss_bytes": rss1 * 1024,
    }
    timing = {
        "prepare_s": sw.prepare_s,
        "compile_s": t_compile,
        # how the chunk program was obtained (`mole_jax._program.compile_cached`):
        # "executable", "exported" or "traced"; None if this run compiled nothing
        "program": runner.source,
        "run_s": t_run,
        "write_s": t_write,
        "resumed_chunks": len(done),
    }
    timing["total_s"] = time.perf_counter() - start
    return timing, memory


def _run_on_dask(sw: Sweep, progress, store, workers, scheduler, security=None):
    """Run the chunks ``store`` has not recorded as done as Dask tasks; the run's timing
    and memory figures."""
    from ._distributed import run_on_dask  # Dask's client: only for a run on Dask

    start = time.perf_counter()
    resumed = len(store.done_chunks())
    stats = run_on_dask(
        sw, store, workers=workers, scheduler=scheduler, security=security, progress=progress
    )
    memory = {
        "bytes_per_member": sw.bytes_per_member,
        "chunk_size": sw.chunk_size,
        "num_chunks": sw.num_chunks,
        "chunk_saved_bytes": sw.bytes_per_member * sw.chunk_size,
    }
    timing = {
        "prepare_s": sw.prepare_s,
        **stats,
        "resumed_chunks": resumed,
        "total_s": time.perf_counter() - start,
    }
    return timing, memory
