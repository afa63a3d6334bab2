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

import copy
import dataclasses
import math
import pathlib
import resource
import time
from collections.abc import Sequence

import jax
import numpy as np

from .._config import (
    ConfigError,
    MemberError,
    Members,
    RunConfig,
    load_members,
    load_run,
    read_toml,
    with_values,
)
from .._dynamics import N_STATE
from .._progress import AbstractProgressMeter, QuietProgressMeter, TextProgressMeter
from .._simulate import result_message
from ._batch import ChunkRunner
from ._dataset import COLUMNS, dataset
from ._spec import SweepError, SweepSpec, check_spec

#: Default number of saved states per member when the base gives no ``solver.save_interval``
#: (a Table 2 run at t1/10 would save 25,000 states per member).
DEFAULT_NUM_SAVE = 201
#: Default chunk size (members per compiled batch), rounded up to a multiple of the devices.
#: 256: the best throughput measured on 2 cores with one or two XLA devices (RESULTS.md).
DEFAULT_CHUNK_SIZE = 256


@dataclasses.dataclass
class Sweep:
    """A validated sweep, ready to run: the batched members and the batch layout.

    Build with `prepare`; `run` gives the `xarray.Dataset`. ``bytes_per_member`` is the
    memory of one member's saved arrays (states and output columns, float64); a chunk
    holds ``chunk_size`` members' worth while it runs, and the results hold all members'.
    """

    spec: SweepSpec
    members: Members
    num_save: int
    chunk_size: int
    devices: list
    resolved_base: dict

    @property
    def size(self) -> int:
        return self.members.size

    @property
    def num_chunks(self) -> int:
        return math.ceil(self.size / self.chunk_size)

    @property
    def bytes_per_member(self) -> int:
        """Saved arrays per member: ``num_save * (N_STATE + len(COLUMNS) + 1) * 8`` bytes."""
        return self.num_save * (N_STATE + len(COLUMNS) + 1) * 8

    def chunks(self) -> list[np.ndarray]:
        """The members of each chunk, in the order they run (indices into the members)."""
        n, c = self.size, self.chunk_size
        return [np.arange(a, min(a + c, n)) for a in range(0, n, c)]

    def ts(self, index) -> np.ndarray:
        """Save times of members ``index``: ``linspace(0, T_i, num_save)``, s."""
        return np.linspace(0.0, self.members.duration[index], self.num_save, axis=-1)

    def member(self, i: int) -> RunConfig:
        """Member ``i`` loaded on its own as a `RunConfig` (for inspection; the batch
        itself is built without loading members one by one)."""
        i = range(self.size)[i]
        return load_run(with_values(self.spec.base, self.spec.member_values(i)), name=f"member {i}")

    def run(self, progress: AbstractProgressMeter | None = None):
        return _run(self, progress or QuietProgressMeter())


def _spec_of(base, axes, mode, num_save, chunk_size) -> SweepSpec:
    if isinstance(base, SweepSpec):
        return dataclasses.replace(
            base,
            num_save=num_save if num_save is not None else base.num_save,
            chunk_size=chunk_size if chunk_size is not None else base.chunk_size,
        )
    if base is None:
        raw = {}
    elif isinstance(base, dict):
        raw = copy.deepcopy(base)
    else:
        raw = read_toml(base)

    def plain(v):
        v = list(v) if isinstance(v, tuple | np.ndarray) else v
        if not isinstance(v, list):
            return v
        return [x.item() if isinstance(x, np.generic) else x for x in v]

    axes = {k: plain(v) for k, v in (axes or {}).items()}
    return SweepSpec(base=raw, axes=axes, mode=mode, num_save=num_save, chunk_size=chunk_size)


def prepare(
    base: dict | str | pathlib.Path | SweepSpec | None,
    axes: dict[str, Sequence] | None = None,
    *,
    mode: str = "grid",
    num_save: int | None = None,
    chunk_size: int | None = None,
    devices: Sequence | None = None,
) -> Sweep:
    """Validate a sweep and build its batched members (no integration yet).

    ``base`` may be a `SweepSpec` (then the other arguments override its options), a run
    configuration dict, a TOML path, or None (Table 2 defaults). Raises `SweepError` /
    `ConfigError` with a one-line message naming the key (and the member, for a bad value).
    """
    spec = _spec_of(base, axes, mode, num_save, chunk_size)
    check_spec(spec)
    try:
        members = load_members(spec.base, spec.columns(), name="sweep")
    except MemberError as e:
        if e.member is None:
            raise SweepError(f"sweep: {e}") from None
        raise SweepError(f"sweep member {e.member} ({spec.label(e.member)}): {e}") from None
    except ConfigError as e:
        raise SweepError(f"sweep: {e}") from None
    num_save = spec.num_save
    if num_save is None:
        if members.save_interval is not None:
            longest = float(np.max(members.duration))
            num_save = max(int(np.ceil(longest / members.save_interval - 1e-9)), 1) + 1
        else:
            num_save = DEFAULT_NUM_SAVE
    if isinstance(num_save, bool) or not isinstance(num_save, int) or num_save < 2:
        raise SweepError(f"sweep: num_save must be an integer >= 2, got {num_save!r}")
    devices = list(devices) if devices is not None else jax.devices()
    ndev = len(devices)
    chunk = spec.chunk_size
    if chunk is None:
        chunk = min(DEFAULT_CHUNK_SIZE, members.size)
    if isinstance(chunk, bool) or not isinstance(chunk, int) or chunk < 1:
        raise SweepError(f"sweep: chunk_size must be a positive integer, got {chunk!r}")
    chunk = ndev * math.ceil(chunk / ndev)
    try:
        resolved_base = load_run(spec.base, name="base").resolved
    except ConfigError:  # the base may be incomplete without the swept keys
        resolved_base = members.resolved
    return Sweep(
        spec=spec,
        members=members,
        num_save=num_save,
        chunk_size=chunk,
        devices=devices,
        resolved_base=resolved_base,
    )


def sweep(
    base: dict | str | pathlib.Path | SweepSpec | None,
    axes: dict[str, Sequence] | None = None,
    *,
    mode: str = "grid",
    num_save: int | None = None,
    chunk_size: int | None = None,
    devices: Sequence | None = None,
    progress: AbstractProgressMeter | bool | None = None,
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

    **Returns:** an `xarray.Dataset` with dimensions ``(*swept keys, "progress")``:
    variables named as the trajectory columns (`mole_jax.TRAJECTORY_COLUMNS` and
    `mole_jax.EXTRA_COLUMNS`, ``units`` attributes), per-member summaries without the
    ``progress`` axis (`SUMMARY_UNITS`, ``status``, ``warnings``), and attributes
    ``configuration`` (the resolved base, JSON), ``mole_jax_version``, ``sweep`` (the
    spec, JSON) and the memory figures. A member whose solver fails does not fail the
    others: its ``status`` says why.
    """
    prepared = prepare(
        base, axes, mode=mode, num_save=num_save, chunk_size=chunk_size, devices=devices
    )
    if progress is True:
        progress = TextProgressMeter()
    return prepared.run(progress or None)


def _run(sw: Sweep, progress: AbstractProgressMeter):
    start = time.perf_counter()
    n = sw.num_save
    runner = ChunkRunner(sw)
    t_compile = time.perf_counter()
    runner.compile(progress)
    t_compile = time.perf_counter() - t_compile

    cols = {c: np.empty((sw.size, n)) for c in COLUMNS}
    result = np.zeros(sw.size, dtype=int)
    finite = np.zeros(sw.size, dtype=bool)
    num_steps = np.zeros(sw.size, dtype=int)
    rss0 = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    t_run = time.perf_counter()
    done = 0
    chunks = sw.chunks()
    progress.init(f"sweep of {sw.size} members", total=len(chunks), unit="chunks")
    for ci, index in enumerate(chunks):
        r = runner(index)
        for c in COLUMNS:
            cols[c][index] = r.columns[c]
        result[index], finite[index], num_steps[index] = r.result, r.finite, r.num_steps
        done += len(index)
        elapsed = time.perf_counter() - t_run
        progress.step(ci + 1, f"{done}/{sw.size} members, {elapsed / done * 1e3:.1f} ms/member")
    progress.close()
    t_run = time.perf_counter() - t_run
    rss1 = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    status = [
        result_message(int(r)) if r != 0 else ("ok" if f else "non-finite state (NaN or inf)")
        for r, f in zip(result, finite, strict=True)
    ]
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
    timing = {"compile_s": t_compile, "run_s": t_run, "total_s": time.perf_counter() - start}
    return dataset(sw, cols, status, num_steps, memory, timing)
