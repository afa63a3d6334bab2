"""One chunk of a sweep's members: the compiled, batched solve.

`ChunkRunner` compiles one function of a chunk's per-member arrays (model leaves, save
times, tolerances) -> per-member outputs and solver statistics, split over the sweep's
devices along the batch axis, and runs it for any chunk of members: one compilation
serves every chunk (the last is padded by repeating a member; the padding is dropped).

**Per-device loops.** The members of a ``vmap``ped solve step in lockstep: one
``while_loop`` runs until its slowest member is done. Sharding that one loop over several
devices (``loop="lockstep"``) makes XLA reduce the loop's condition across devices every
step, so every device waits for the slowest member of the whole chunk. The default,
``loop="per_device"``, runs the ``vmap``ped solve under `jax.shard_map`: each device
solves its own shard of ``chunk_size / devices`` members with its own loop, which ends
when that shard's slowest member is done (no cross-device communication in the loop).

**Lockstep efficiency.** A loop costs its slowest member's steps for every member it
carries, so a chunk's work is ``sum over devices (loop steps x members per device)``
(`ChunkResult.lockstep_steps`, padding included) against the ``sum(num_steps)`` its
members need: their ratio is the lockstep efficiency (1 = no member waited).
For the sweep's metadata (written by the store, not here), the attribute names are
``ds.attrs["lockstep_efficiency"]`` (`lockstep_efficiency` of all chunks' `ChunkResult.stats`)
and ``ds.attrs["chunks"]`` (JSON list of each chunk's `ChunkResult.stats`, in run order);
`loop_steps` gives a chunk's loop steps from its members' stored ``num_steps`` alone (for a
store that keeps ``num_steps`` rather than the `ChunkResult`s).
"""

import time
from collections.abc import Mapping
from typing import Any, NamedTuple

import equinox as eqx
import jax
import numpy as np

from .._outputs import outputs
from .._program import compile_cached
from .._progress import AbstractProgressMeter
from .._simulate import SolverConfig, solve

#: How a chunk's loop is split over devices (see the module docstring).
LOOPS = ("per_device", "lockstep")


class Columns(Mapping):
    """A chunk's trajectory columns, name -> ``(members, num_save)``, held as the devices'
    own buffers: each column is a list of row blocks, one per device's shard (views of
    the device memory on CPU, no copy), cut to the chunk's members. ``columns[name]``
    joins a column's blocks (a copy, made once); `blocks` gives them as they are, which
    is what the store writes and the per-member metrics read. Joining every column of a
    large sweep costs host time that competes with the solve for the cores."""

    def __init__(self, blocks: dict[str, list[np.ndarray]]):
        self._blocks = blocks
        self._joined: dict[str, np.ndarray] = {}

    @classmethod
    def of(cls, columns: dict[str, np.ndarray]) -> "Columns":
        """Columns held as one block each."""
        return cls({c: [np.asarray(v)] for c, v in columns.items()})

    def blocks(self, name: str) -> list[np.ndarray]:
        """Column ``name`` as its row blocks (in row order)."""
        return self._blocks[name]

    def num_blocks(self) -> int:
        return len(next(iter(self._blocks.values()), []))

    def block(self, b: int) -> dict[str, np.ndarray]:
        """Row block ``b`` of every column."""
        return {c: v[b] for c, v in self._blocks.items()}

    def __getitem__(self, name: str) -> np.ndarray:
        if name not in self._joined:
            parts = self._blocks[name]
            self._joined[name] = parts[0] if len(parts) == 1 else np.concatenate(parts)
        return self._joined[name]

    def __iter__(self):
        return iter(self._blocks)

    def __len__(self) -> int:
        return len(self._blocks)


def _shard_blocks(x, k: int) -> list[np.ndarray]:
    """The first ``k`` rows of the batch-sharded array ``x`` as its shards' host views, in
    row order (one device's shard is a view of its buffer where the backend allows)."""
    shards = sorted(x.addressable_shards, key=lambda s: s.index[0].start or 0)
    blocks, rows = [], 0
    for s in shards:
        start = s.index[0].start or 0
        if start >= k:
            break
        if start != rows:  # replicated or uneven shards: fall back to one joined copy
            return [np.asarray(x)[:k]]
        block = np.asarray(s.data)[: k - start]
        blocks.append(block)
        rows = start + block.shape[0]
    return blocks if rows == k else [np.asarray(x)[:k]]


class ChunkResult(NamedTuple):
    """What a chunk gives for exactly its members (padding dropped), plus its loops' cost."""

    columns: Columns  # name -> (members, num_save)
    result: np.ndarray  # int (members,): `Solution.result` codes, 0 = success
    finite: np.ndarray  # bool (members,)
    num_steps: np.ndarray  # int (members,)
    #: int (devices,): steps each device's loop ran (its shard's slowest member, padding
    #: included; with ``loop="lockstep"`` the chunk's slowest member, on every device).
    loop_steps: np.ndarray = np.zeros(0, dtype=int)
    #: members each device's loop carries (``chunk_size / devices``, padding included).
    lanes: int = 0

    @property
    def member_steps(self) -> int:
        """Steps the members need: ``sum(num_steps)``."""
        return int(np.sum(self.num_steps))

    @property
    def lockstep_steps(self) -> int:
        """Member-steps the loops ran: ``sum(loop_steps) * lanes``."""
        return int(np.sum(self.loop_steps)) * int(self.lanes)

    def stats(self) -> dict:
        """JSON-ready cost of this chunk (an entry of ``ds.attrs["chunks"]``)."""
        work = self.lockstep_steps
        return {
            "members": len(self.num_steps),
            "member_steps": self.member_steps,
            "lockstep_steps": work,
            "loop_steps": [int(s) for s in self.loop_steps],
            "lockstep_efficiency": self.member_steps / work if work else None,
        }


def loop_steps(num_steps, chunk_size: int, devices: int, loop: str = "per_device") -> np.ndarray:
    """Steps each device's loop runs for a chunk whose members take ``num_steps`` (the
    chunk padded to ``chunk_size`` by repeating its last member, cut into ``devices``
    contiguous shards): each shard's slowest member, or with ``loop="lockstep"`` the
    chunk's slowest on every device. From stored ``num_steps`` alone, as `ChunkRunner`."""
    steps = np.asarray(num_steps, dtype=np.int64)
    padded = np.concatenate([steps, np.full(chunk_size - len(steps), steps[-1])])
    per = padded.reshape(devices, -1).max(axis=1)
    return np.full_like(per, padded.max()) if loop == "lockstep" else per


def lockstep_efficiency(stats: list[dict]) -> float | None:
    """``sum(member steps) / sum(loop steps x members per loop)`` over chunks' stats
    (`ChunkResult.stats`); None if there were none."""
    work = sum(s["lockstep_steps"] for s in stats)
    return sum(s["member_steps"] for s in stats) / work if work else None


class _Batch(eqx.Module):
    """Per-member arrays of one chunk (leading axis: the batch)."""

    model: Any
    ts: Any
    rtol: Any
    atol: Any


def _batched_run(static, solver, adjoint, max_steps: int):
    """The function of one chunk's (or shard's) dynamic arrays -> per-member outputs."""

    def one(model_dyn, ts, rtol, atol):
        model = eqx.combine(model_dyn, static)
        config = SolverConfig(
            solver=solver, rtol=rtol, atol=atol, max_steps=max_steps, adjoint=adjoint
        )
        sol = solve(model, ts, config)
        out = outputs(model, sol)
        return out, {"result": sol.result, "finite": sol.finite, "num_steps": sol.num_steps}

    def run(batch: _Batch):
        return eqx.filter_vmap(one)(batch.model, batch.ts, batch.rtol, batch.atol)

    return run


def _per_device(fn, mesh, spec):
    """``fn`` under `jax.shard_map`: each device runs it on its own shard of the batch."""
    shard_map = getattr(jax, "shard_map", None)
    if shard_map is not None:
        # check_vma=False: the plan's scan starts from zeros that do not vary over devices.
        return shard_map(fn, mesh=mesh, in_specs=spec, out_specs=spec, check_vma=False)
    from jax.experimental.shard_map import shard_map  # JAX < 0.7

    return shard_map(fn, mesh=mesh, in_specs=spec, out_specs=spec, check_rep=False)


# Compiled executables by structure: a second sweep of the same structure in one process
# reuses the first's (`jax.jit`'s own cache does not hold `.lower().compile()` results,
# which are needed for the memory analysis reported with the sweep).
_COMPILED: dict = {}


def _memory(compiled) -> dict:
    try:
        ma = compiled.memory_analysis()
        return {
            "argument_bytes": int(ma.argument_size_in_bytes),
            "output_bytes": int(ma.output_size_in_bytes),
            "temp_bytes": int(ma.temp_size_in_bytes),
        }
    except Exception:  # noqa: BLE001  (memory analysis is backend-dependent)
        return {}


class ChunkRunner:
    """Runs chunks of ``sweep``'s members through one compiled function over its devices.

    ``loop`` is ``"per_device"`` (default: one loop per device, `jax.shard_map`) or
    ``"lockstep"`` (one loop sharded over the devices); see the module docstring.
    """

    def __init__(self, sweep, *, loop: str = "per_device"):
        if loop not in LOOPS:
            raise ValueError(f"loop must be one of {LOOPS}, got {loop!r}")
        self.sweep = sweep
        self.loop = loop
        members = sweep.members
        self._dyn, static = eqx.partition(members.model, eqx.is_array)
        s = members.solver
        fn = _batched_run(static, s.solver, s.adjoint, s.max_steps)
        mesh = jax.sharding.Mesh(np.array(sweep.devices), ("batch",))
        spec = jax.sharding.PartitionSpec("batch")
        self._fn = _per_device(fn, mesh, spec) if loop == "per_device" else fn
        self._sharding = jax.sharding.NamedSharding(mesh, spec)
        leaves = jax.tree.leaves(self._dyn)
        self.key = (
            jax.tree.structure(self._dyn),
            tuple((np.shape(x)[1:], np.asarray(x).dtype.str) for x in leaves),
            jax.tree.structure(static),
            type(s.solver),
            s.max_steps,
            type(s.adjoint),
            sweep.num_save,
            sweep.chunk_size,
            tuple(str(d) for d in sweep.devices),
            loop,
        )
        self._rtol = np.asarray(members.rtol, dtype=float)
        self._atol = np.asarray(members.atol, dtype=float)
        self.memory: dict = {}
        self.loaded = False  # whether the traced program came from an earlier process
        #: how `compile` got the program: "executable", "exported" or "traced"
        #: (`_program.compile_cached`), or None (not compiled by this runner)
        self.source: str | None = None

    def _description(self) -> list[str]:
        """What identifies the chunk program beyond its arguments' shapes: the model's
        static parts (values included), the solver and the loop."""
        s = self.sweep.members.solver
        static = eqx.partition(self.sweep.members.model, eqx.is_array)[1]
        return [
            "mole_jax._sweep._batch.chunk",
            repr(jax.tree.flatten(static)),
            repr(s.solver),
            repr(s.adjoint),
            str(s.max_steps),
            self.loop,
        ]

    @property
    def compiled(self) -> bool:
        """Whether this structure is already compiled in this process."""
        return self.key in _COMPILED

    @property
    def lanes(self) -> int:
        """Members per device (``chunk_size / devices``)."""
        return self.sweep.chunk_size // len(self.sweep.devices)

    def hlo(self) -> str:
        """The compiled chunk function's optimised HLO text (after `compile`)."""
        return _COMPILED[self.key][0].as_text()

    def _batch(self, index: np.ndarray) -> _Batch:
        b = _Batch(
            model=jax.tree.map(lambda a: np.asarray(a)[index], self._dyn),
            ts=self.sweep.ts(index),
            rtol=self._rtol[index],
            atol=self._atol[index],
        )
        return jax.device_put(b, self._sharding)

    def _padded(self, index: np.ndarray) -> np.ndarray:
        pad = self.sweep.chunk_size - len(index)
        return np.concatenate([index, np.full(pad, index[-1])]) if pad else index

    def compile(self, progress: AbstractProgressMeter) -> float:
        """Compile the chunk function (once per structure and process); returns seconds."""
        sw = self.sweep
        start = time.perf_counter()
        if self.key not in _COMPILED:
            loops = "one loop per device" if self.loop == "per_device" else "one lockstep loop"
            with progress.phase(
                f"compiling the batched solver ({sw.chunk_size} members per chunk, "
                f"{sw.num_save} saved states each, {len(sw.devices)} device(s), {loops})"
            ):
                example = self._batch(self._padded(sw.chunks()[0]))
                leaves, treedef = jax.tree.flatten(example)
                specs = [
                    jax.ShapeDtypeStruct(x.shape, x.dtype, sharding=x.sharding) for x in leaves
                ]

                def flat(*dyn):  # flat arguments: an export keeps no equinox modules
                    return self._fn(jax.tree.unflatten(treedef, dyn))

                # The compiled (or traced) chunk program of an earlier process where it
                # kept it (`_program.compile_cached`: tracing dominates a warm sweep's
                # start, and lowering an export is the next largest part).
                compiled, self.source = compile_cached(
                    jax.jit(flat),
                    specs,
                    "sweep-chunk",
                    [*self._description(), str(treedef)],
                    sw.devices,
                )
                self.loaded = self.source != "traced"
                _COMPILED[self.key] = (compiled, _memory(compiled))
        else:
            with progress.phase("reusing the compiled batched solver"):
                pass
        self.memory = _COMPILED[self.key][1]
        return time.perf_counter() - start

    def __call__(self, index: np.ndarray) -> ChunkResult:
        """Run the members ``index`` (at most one chunk) and fetch their results."""
        return self.fetch(self.submit(index))

    def submit(self, index: np.ndarray):
        """Start the members ``index`` (at most one chunk) on the devices and return at
        once (JAX's asynchronous dispatch); `fetch` waits for their results. A chunk
        submitted before the previous one is fetched keeps the devices busy meanwhile."""
        compiled = _COMPILED[self.key][0]
        return index, compiled(*jax.tree.leaves(self._batch(self._padded(index))))

    def fetch(self, submitted) -> ChunkResult:
        """The results of a `submit`ted chunk, on the host."""
        index, (out, stats) = submitted
        k = len(index)
        stats = jax.device_get(stats)
        steps = np.asarray(stats["num_steps"])[:k]
        ndev = len(self.sweep.devices)
        return ChunkResult(
            columns=Columns({c: _shard_blocks(v, k) for c, v in out.items()}),
            result=np.asarray(stats["result"])[:k],
            finite=np.asarray(stats["finite"])[:k],
            num_steps=steps,
            loop_steps=loop_steps(steps, self.sweep.chunk_size, ndev, self.loop),
            lanes=self.lanes,
        )
