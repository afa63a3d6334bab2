"""Preparing a sweep: validating it and building its batched members, before any solve.

`prepare` checks the spec, loads every member through `mole_jax._config.load_members`
(the swept keys validated as arrays, the model built by one traced function: no
configuration load per member), fixes the number of saved states and the chunk size, and
orders the members into chunks (`mole_jax._sweep._order`). The result, `PreparedSweep`,
is what every way of running a sweep starts from: `mole_jax._sweep._sweep.Sweep` (in one
process) adds the running to it, and a Dask worker rebuilds it from the spec
(`mole_jax._sweep._distributed.run_chunk_task`).
"""

import copy
import dataclasses
import importlib
import math
import pathlib
import sys
import threading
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
from .._program import prefetch_keys
from .._simulate import save_times
from ._dataset import COLUMNS
from ._order import ORDERS, run_order
from ._spec import DEFAULT_CHUNK_SIZE, SweepError, SweepSpec, check_spec

#: Default number of saved states per member when the base gives no ``solver.save_interval``
#: (a Table 2 run at t1/10 would save 25,000 states per member).
DEFAULT_NUM_SAVE = 201


@dataclasses.dataclass
class PreparedSweep:
    """A validated sweep: the batched members and the batch layout (`prepare`).

    ``bytes_per_member`` is the memory of one member's saved arrays (states and output
    columns, float64); a chunk holds ``chunk_size`` members' worth while it runs, and the
    results hold all members'.
    """

    spec: SweepSpec
    members: Members
    num_save: int
    chunk_size: int
    devices: list
    resolved_base: dict
    #: Member indices in the order they run (`run_order`: by expected cost); None: as given.
    order: np.ndarray | None = None
    #: Seconds `prepare` took (validating the members and building their batched model).
    prepare_s: float | None = None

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
        """The members of each chunk, in the order they run (indices into the members).

        Consecutive runs of `order`: members of similar expected cost share a chunk, so
        a chunk's indices need not be contiguous nor increasing.
        """
        n, c = self.size, self.chunk_size
        order = np.arange(n) if self.order is None else self.order
        return [order[a : a + c] for a in range(0, n, c)]

    def ts(self, index) -> np.ndarray:
        """Save times of members ``index``: ``linspace(0, T_i, num_save)``, s."""
        return np.linspace(0.0, self.members.duration[index], self.num_save, axis=-1)

    def member(self, i: int) -> RunConfig:
        """Member ``i`` loaded on its own as a `RunConfig` (for inspection; the batch
        itself is built without loading members one by one)."""
        i = range(self.size)[i]
        return load_run(with_values(self.spec.base, self.spec.member_values(i)), name=f"member {i}")


def _spec_of(base, axes, mode, num_save, chunk_size) -> SweepSpec:
    if isinstance(base, SweepSpec):
        return dataclasses.replace(
            base,
            num_save=num_save if num_save is not None else base.num_save,
            chunk_size=chunk_size if chunk_size is not None else base.chunk_size,
        )
    source = None
    if base is None:
        raw = {}
    elif isinstance(base, dict):
        raw = copy.deepcopy(base)
    else:
        raw, source = read_toml(base), str(base)

    def plain(v):
        v = list(v) if isinstance(v, tuple | np.ndarray) else v
        if not isinstance(v, list):
            return v
        return [x.item() if isinstance(x, np.generic) else x for x in v]

    axes = {k: plain(v) for k, v in (axes or {}).items()}
    return SweepSpec(
        base=raw, axes=axes, mode=mode, num_save=num_save, chunk_size=chunk_size, source=source
    )


def prepare(
    base: dict | str | pathlib.Path | SweepSpec | None,
    axes: dict[str, Sequence] | None = None,
    *,
    mode: str = "grid",
    num_save: int | None = None,
    chunk_size: int | None = None,
    devices: Sequence | None = None,
    order: str = "given",
) -> PreparedSweep:
    """Validate a sweep and build its batched members (no integration yet): the
    arguments and errors of `mole_jax._sweep.prepare`, which makes the result a `Sweep`
    ready to run; a Dask worker rebuilds its chunks' sweep from the spec with this."""
    start = time.perf_counter()
    if order not in ORDERS:
        raise SweepError(f"sweep: order must be one of {ORDERS}, got {order!r}")
    spec = _spec_of(base, axes, mode, num_save, chunk_size)
    check_spec(spec)
    # Loading the chunk program initialises JAX's LAPACK kernels, which imports
    # scipy.linalg (jax.export does so for any exported program on CPU). In a thread from
    # here, it is done while the members are validated.
    if "scipy.linalg.cython_lapack" not in sys.modules:
        threading.Thread(target=_preload_lapack, daemon=True).start()
    # So is the key of the compiled chunk program (mostly reading files).
    prefetch_keys()
    # Errors name the sweep file, where there is one.
    where = f"{spec.source}: " if spec.source else "sweep: "
    member = f"{spec.source}: member" if spec.source else "sweep member"
    try:
        members = load_members(spec.base, spec.columns(), name="sweep")
    except MemberError as e:
        if e.member is None:
            raise SweepError(f"{where}{e}") from None
        raise SweepError(f"{member} {e.member} ({spec.label(e.member)}): {e}") from None
    except ConfigError as e:
        raise SweepError(f"{where}{e}") from None
    num_save = spec.num_save
    if num_save is None:
        if members.save_interval is not None:
            # As many as `save_times` gives the longest member (one count of saved times).
            num_save = save_times(float(np.max(members.duration)), members.save_interval).size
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
    return PreparedSweep(
        spec=spec,
        members=members,
        num_save=num_save,
        chunk_size=chunk,
        devices=devices,
        resolved_base=resolved_base,
        order=run_order(members, order),
        prepare_s=time.perf_counter() - start,
    )


def _preload_lapack() -> None:
    """Import what JAX's CPU LAPACK kernels load on first use (see `prepare`)."""
    importlib.import_module("scipy.linalg.cython_lapack")
