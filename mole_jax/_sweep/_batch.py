"""One chunk of a sweep's members: the compiled, batched solve.

`ChunkRunner` compiles one function of a chunk's per-member arrays (model leaves, save
times, tolerances) -> per-member outputs and solver statistics, sharded over the sweep's
devices along the batch axis, and runs it for any chunk of members: one compilation
serves every chunk (the last is padded by repeating a member; the padding is dropped).
"""

from typing import Any, NamedTuple

import equinox as eqx
import jax
import numpy as np

from .._outputs import outputs
from .._progress import AbstractProgressMeter
from .._simulate import SolverConfig, solve


class ChunkResult(NamedTuple):
    """What a chunk gives for exactly its members (padding dropped)."""

    columns: dict[str, np.ndarray]  # name -> (members, num_save)
    result: np.ndarray  # int (members,): `Solution.result` codes, 0 = success
    finite: np.ndarray  # bool (members,)
    num_steps: np.ndarray  # int (members,)


class _Batch(eqx.Module):
    """Per-member arrays of one chunk (leading axis: the batch)."""

    model: Any
    ts: Any
    rtol: Any
    atol: Any


def _batched_run(static, solver, adjoint, max_steps: int):
    """The function of one chunk's dynamic arrays -> per-member outputs, to be jitted."""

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
    """Runs chunks of ``sweep``'s members through one compiled, sharded function."""

    def __init__(self, sweep):
        self.sweep = sweep
        members = sweep.members
        self._dyn, static = eqx.partition(members.model, eqx.is_array)
        s = members.solver
        self._fn = _batched_run(static, s.solver, s.adjoint, s.max_steps)
        mesh = jax.sharding.Mesh(np.array(sweep.devices), ("batch",))
        self._sharding = jax.sharding.NamedSharding(mesh, jax.sharding.PartitionSpec("batch"))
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
        )
        self._rtol = np.asarray(members.rtol, dtype=float)
        self._atol = np.asarray(members.atol, dtype=float)
        self.memory: dict = {}

    @property
    def compiled(self) -> bool:
        """Whether this structure is already compiled in this process."""
        return self.key in _COMPILED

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

    def compile(self, progress: AbstractProgressMeter) -> None:
        """Compile the chunk function (once per structure and process)."""
        sw = self.sweep
        if self.key not in _COMPILED:
            with progress.phase(
                f"compiling the batched solver ({sw.chunk_size} members per chunk, "
                f"{sw.num_save} saved states each, {len(sw.devices)} device(s))"
            ):
                example = self._batch(self._padded(sw.chunks()[0]))
                compiled = jax.jit(self._fn).lower(example).compile()
                _COMPILED[self.key] = (compiled, _memory(compiled))
        else:
            with progress.phase("reusing the compiled batched solver"):
                pass
        self.memory = _COMPILED[self.key][1]

    def __call__(self, index: np.ndarray) -> ChunkResult:
        """Run the members ``index`` (at most one chunk) and fetch their results."""
        compiled = _COMPILED[self.key][0]
        out, stats = compiled(self._batch(self._padded(index)))
        k = len(index)
        out, stats = jax.device_get((out, stats))
        return ChunkResult(
            columns={c: np.asarray(v)[:k] for c, v in out.items()},
            result=np.asarray(stats["result"])[:k],
            finite=np.asarray(stats["finite"])[:k],
            num_steps=np.asarray(stats["num_steps"])[:k],
        )
