"""Parametric sweeps: many runs of one model structure as one batched, jitted computation.

A sweep is a base run configuration (INTERFACE.md schema) plus sweep axes: dotted keys
mapped to lists of values, combined as a Cartesian product (``mode="grid"``) or element by
element (``mode="zip"``). Each member's configuration is the base with its keys set; it
is validated by `mole_jax.load_run`, so every key the configuration accepts (including
derived ones such as ``plan.dls``, ``soil.k2_over_k1``, ``drive.thrust_bar`` and
``gravity``, and list keys such as a layered ``soil.k1``) can be swept.

All members share one structure (soil model, projection, memory, driver, actuation,
number of layers), so they are stacked into one `Model` pytree with a leading batch axis
and run by one jitted ``vmap`` of `mole_jax.solve` + `mole_jax.outputs`. The batch is cut
into chunks of a fixed size (the last one padded by repeating a member, padding dropped),
so one compilation serves every chunk and memory stays bounded: about
`Sweep.bytes_per_member` of saved arrays per member, times the chunk size, while a chunk
runs. Each chunk is placed on ``jax.devices()`` with a `jax.sharding.NamedSharding` over
a 1-D mesh whose axis is the batch, so several devices share the batch.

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
import itertools
import json
import math
import pathlib
import resource
import sys
import time
from collections.abc import Callable, Sequence
from typing import Any

import equinox as eqx
import jax
import numpy as np

from ._config import _SOIL_COMMON, _SOIL_KEYS, _TABLES, ConfigError, RunConfig, load_run, read_toml
from ._dynamics import N_STATE
from ._outputs import EXTRA_COLUMNS, TRAJECTORY_COLUMNS, UNITS, outputs
from ._simulate import SolverConfig, _result_message, solve

#: Default number of saved states per member when the base gives no ``solver.save_interval``
#: (a Table 2 run at its default interval t1/10 would save 25,000 states per member).
DEFAULT_NUM_SAVE = 201
#: Default chunk size (members per compiled batch), rounded up to a multiple of the devices.
#: 256: the best throughput measured on 2 cores with one or two XLA devices (RESULTS.md).
DEFAULT_CHUNK_SIZE = 256

#: Keys that change the model's structure (or the saved-time grid): one sweep each.
NOT_SWEEPABLE = {
    "name": "it names the run",
    "soil.model": "it changes the model's structure; run one sweep per soil model",
    "soil.projection": "it changes the model's structure; run one sweep per projection",
    "soil.memory": "it changes the model's structure; run one sweep per memory",
    "control.actuation": "it changes the model's structure; run one sweep per actuation",
    "solver.method": "it changes the compiled solver; run one sweep per method",
    "solver.max_steps": "it changes the compiled step budget; set it in the base",
    "solver.save_interval": (
        "members share one number of saved states; set [sweep] num_save or the base's "
        "solver.save_interval"
    ),
}

#: Keys that give the same quantity two ways: a swept key replaces its alternative in
#: the base (sweeping ``plan.dls`` over a base with ``plan.radius`` works).
_ALTERNATIVES = {
    "plan.radius": ("plan.dls",),
    "plan.dls": ("plan.radius",),
    "drive.thrust": ("drive.thrust_bar",),
    "drive.thrust_bar": ("drive.thrust",),
    "drive.torque": ("drive.torque_bar",),
    "drive.torque_bar": ("drive.torque",),
    "soil.k2_over_k1": ("soil.k2", "soil.slope_lateral"),
    "soil.k2": ("soil.k2_over_k1",),
    "soil.slope_lateral": ("soil.k2_over_k1",),
}

_SOIL_ALL = tuple(dict.fromkeys((*_SOIL_COMMON, *itertools.chain(*_SOIL_KEYS.values()))))
#: Every configuration key, dotted.
ALL_KEYS = (
    "name",
    "gravity",
    *(f"soil.{k}" for k in _SOIL_ALL),
    *(f"{t}.{k}" for t, keys in _TABLES.items() for k in keys),
)
SWEEPABLE_KEYS = tuple(k for k in ALL_KEYS if k not in NOT_SWEEPABLE)

#: Per-member summary variables (no progress axis) and their units.
SUMMARY_UNITS = {
    "final_x": "m",
    "final_y": "m",
    "final_theta": "rad",
    "final_theta_deg": "deg",
    "max_Rc_over_R": "1",
    "mean_Rc_over_R": "1",
    "max_F_over_P": "1",
    "max_FM_over_P": "1",
    "rms_error": "m",
    "max_error": "m",
    "max_P": "N",
    "max_F": "N",
    "max_M": "N m",
    "total_work": "J",
    "total_dissipation": "J",
    "duration": "s",
    "path_length": "m",
    "num_steps": "1",
}
#: Summary variables named apart from the trajectory columns they total (``work``).
_SUMMARY_SOURCE = {"total_work": "work", "total_dissipation": "dissipation"}
#: Columns of ``summary.csv`` after the swept values (INTERFACE.md's, then more).
SUMMARY_CSV_COLUMNS = (
    "final_x",
    "final_y",
    "final_theta",
    "max_Rc_over_R",
    "max_F_over_P",
    "rms_error",
    "max_P",
    "work",
    "status",
    "mean_Rc_over_R",
    "max_error",
    "max_F",
    "max_FM_over_P",
    "final_theta_deg",
    "duration",
    "num_steps",
)
COLUMNS = (*TRAJECTORY_COLUMNS, *EXTRA_COLUMNS)
_CSV_SOURCE = {"work": "total_work"}


class SweepError(ConfigError):
    """A bad sweep specification: the one-line message names the key."""


# --------------------------------------------------------------------------------------
# Specification
# --------------------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class SweepSpec:
    """A sweep: base configuration, axes and options, as read from a file or given.

    **Arguments:**

    - `base`: the base run configuration (a dict in the INTERFACE.md schema).
    - `axes`: dotted key -> list of values, in order (the dataset's dimensions).
    - `mode`: ``"grid"`` (Cartesian product, default) or ``"zip"`` (aligned lists).
    - `num_save`: saved states per member (default: from the base's
      ``solver.save_interval`` if given, else `DEFAULT_NUM_SAVE`).
    - `chunk_size`: members per compiled batch (default `DEFAULT_CHUNK_SIZE`, at most the
      number of members), rounded up to a multiple of the device count.
    """

    base: dict
    axes: dict[str, list]
    mode: str = "grid"
    num_save: int | None = None
    chunk_size: int | None = None

    def to_json(self) -> str:
        return json.dumps(
            {
                "mode": self.mode,
                "axes": self.axes,
                "num_save": self.num_save,
                "chunk_size": self.chunk_size,
            },
        )


def _flatten(table: dict, prefix: str = "") -> dict[str, Any]:
    """``{"plan": {"radius": [...]}}`` -> ``{"plan.radius": [...]}`` (unquoted TOML keys)."""
    out = {}
    for k, v in table.items():
        if isinstance(v, dict):
            out.update(_flatten(v, f"{prefix}{k}."))
        else:
            out[f"{prefix}{k}"] = v
    return out


def _deep_merge(base: dict, over: dict) -> dict:
    out = copy.deepcopy(base)
    for k, v in over.items():
        if isinstance(v, dict) and isinstance(out.get(k), dict):
            out[k] = _deep_merge(out[k], v)
        else:
            out[k] = copy.deepcopy(v)
    return out


def load_sweep(path: str | pathlib.Path) -> SweepSpec:
    """Read a sweep file: a run configuration (inline, or ``base = "run.toml"`` relative to
    the sweep file, with inline tables overriding it) plus a ``[sweep]`` table of dotted
    keys -> value lists and the options ``mode``, ``num_save``, ``chunk_size``."""
    path = pathlib.Path(path)
    raw = read_toml(path)
    sweep_t = raw.pop("sweep", None)
    if sweep_t is None:
        raise SweepError(f"{path}: no [sweep] table (dotted keys -> value lists)")
    if not isinstance(sweep_t, dict):
        raise SweepError(f"{path}: sweep must be a table, got {type(sweep_t).__name__}")
    if "base" in raw:
        ref = raw.pop("base")
        if not isinstance(ref, str):
            raise SweepError(f"{path}: base must be a file name (string), got {ref!r}")
        base_path = path.parent / ref
        if not base_path.is_file():
            raise SweepError(f"{path}: base file {base_path} not found")
        raw = _deep_merge(read_toml(base_path), raw)
    sweep_t = dict(sweep_t)
    mode = sweep_t.pop("mode", "grid")
    options = {}
    for opt in ("num_save", "chunk_size"):
        if opt in sweep_t:
            v = sweep_t.pop(opt)
            if isinstance(v, bool) or not isinstance(v, int) or v < (2 if opt == "num_save" else 1):
                raise SweepError(
                    f"{path}: sweep.{opt} must be an integer >= {2 if opt == 'num_save' else 1}, "
                    f"got {v!r}"
                )
            options[opt] = v
    spec = SweepSpec(base=raw, axes=_flatten(sweep_t), mode=mode, **options)
    try:
        _check_spec(spec)
    except SweepError as e:
        raise SweepError(f"{path}: {e}") from None
    return spec


def _close(word: str, allowed) -> str | None:
    import difflib

    match = difflib.get_close_matches(word, list(allowed), n=1, cutoff=0.6)
    return match[0] if match else None


def _soil_model(base: dict) -> str:
    soil = base.get("soil", {})
    return soil.get("model", "constant") if isinstance(soil, dict) else "constant"


def _list_keys(base: dict) -> set[str]:
    """Keys whose value is a list (so a sweep over them takes a list of lists)."""
    keys = {"control.kp", "control.kd", "soil.interfaces", "soil.depth"}
    if _soil_model(base) in ("layered", "table"):
        keys |= {"soil.k1", "soil.k2"}
    return keys


def _check_spec(spec: SweepSpec) -> None:
    """Validate the axes (not the members): raises `SweepError` naming the key."""
    if spec.mode not in ("grid", "zip"):
        raise SweepError(f"sweep.mode must be 'grid' or 'zip', got {spec.mode!r}")
    if not isinstance(spec.base, dict):
        raise SweepError(f"the base configuration must be a table, got {type(spec.base).__name__}")
    if not spec.axes:
        raise SweepError(
            "sweep: no axes; give dotted keys -> value lists, e.g. "
            '"plan.radius" = [30.0, 100.0, 300.0]'
        )
    list_keys = _list_keys(spec.base)
    for key, values in spec.axes.items():
        if key in NOT_SWEEPABLE:
            raise SweepError(f"sweep: {key} is not sweepable ({NOT_SWEEPABLE[key]})")
        if key not in ALL_KEYS:
            hint = _close(key, SWEEPABLE_KEYS)
            raise SweepError(
                f"sweep: unknown key {key}"
                + (f" (did you mean {hint}?)" if hint else "")
                + "; sweepable keys are dotted configuration keys such as plan.radius"
            )
        if not isinstance(values, list):
            raise SweepError(
                f"sweep: {key} must be a list of values, got {type(values).__name__} {values!r}"
            )
        if not values:
            raise SweepError(f"sweep: {key} is an empty list; give at least one value")
        for v in values:
            if key in list_keys:
                if not isinstance(v, list):
                    raise SweepError(
                        f"sweep: {key} takes a list per member (a list of lists, e.g. "
                        f"[[1.0, 100.0, 1.0], [1.0, 50.0, 1.0]]); got element {v!r}"
                    )
            elif key == "gravity":
                if not isinstance(v, str | int | float) or isinstance(v, bool):
                    raise SweepError(f"sweep: gravity values must be names or numbers, got {v!r}")
            elif isinstance(v, bool) or not isinstance(v, int | float):
                raise SweepError(f"sweep: {key} values must be numbers, got {v!r}")
    if spec.mode == "zip":
        lengths = {k: len(v) for k, v in spec.axes.items()}
        if len(set(lengths.values())) > 1:
            detail = ", ".join(f"{k} has {n}" for k, n in lengths.items())
            raise SweepError(f"sweep: mode 'zip' needs lists of equal length; {detail}")


# --------------------------------------------------------------------------------------
# Members
# --------------------------------------------------------------------------------------


def _set_dotted(raw: dict, key: str, value: Any) -> None:
    if "." not in key:
        raw[key] = copy.deepcopy(value)
        return
    table, name = key.split(".", 1)
    t = raw.setdefault(table, {})
    if not isinstance(t, dict):
        raise SweepError(f"sweep: {key}: [{table}] in the base is not a table")
    t[name] = copy.deepcopy(value)


def _del_dotted(raw: dict, key: str) -> None:
    table, name = key.split(".", 1)
    t = raw.get(table)
    if isinstance(t, dict):
        t.pop(name, None)


def _member_values(spec: SweepSpec) -> list[dict[str, Any]]:
    keys = list(spec.axes)
    if spec.mode == "zip":
        return [
            dict(zip(keys, vals, strict=True)) for vals in zip(*spec.axes.values(), strict=True)
        ]
    return [dict(zip(keys, vals, strict=True)) for vals in itertools.product(*spec.axes.values())]


def member_config(base: dict, values: dict[str, Any]) -> dict:
    """The configuration dict of one member: ``base`` with the dotted keys of ``values``
    set (a swept key replaces its alternative in the base, e.g. ``plan.dls`` the base's
    ``plan.radius``)."""
    raw = copy.deepcopy(base)
    for key in values:
        for alt in _ALTERNATIVES.get(key, ()):
            if alt not in values:
                _del_dotted(raw, alt)
    for key, v in values.items():
        _set_dotted(raw, key, v)
    return raw


def _label(values: dict[str, Any]) -> str:
    return ", ".join(f"{k}={json.dumps(v)}" for k, v in values.items())


def _structure(model) -> tuple:
    leaves, treedef = jax.tree.flatten(model)
    return treedef, tuple((np.shape(x), np.asarray(x).dtype.str) for x in leaves)


def _value_signature(v: Any) -> Any:
    return (
        ("list", len(v), tuple(_value_signature(x) for x in v)) if isinstance(v, list) else "scalar"
    )


# --------------------------------------------------------------------------------------
# The compiled batch
# --------------------------------------------------------------------------------------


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


_COMPILED: dict = {}


def _compiled(key, fn, example):
    """Compile ``fn`` for ``example`` once per structure; returns (compiled, memory stats)."""
    if key not in _COMPILED:
        compiled = jax.jit(fn).lower(example).compile()
        try:
            ma = compiled.memory_analysis()
            mem = {
                "argument_bytes": int(ma.argument_size_in_bytes),
                "output_bytes": int(ma.output_size_in_bytes),
                "temp_bytes": int(ma.temp_size_in_bytes),
            }
        except Exception:  # noqa: BLE001  (memory analysis is backend-dependent)
            mem = {}
        _COMPILED[key] = (compiled, mem)
    return _COMPILED[key]


# --------------------------------------------------------------------------------------
# Progress
# --------------------------------------------------------------------------------------


class ProgressBar:
    """A progress bar over chunks on stderr: updated in place on a terminal, one plain
    line per chunk elsewhere (logs, pipes)."""

    def __init__(self, stream=None, width: int = 30):
        self.stream = stream or sys.stderr
        self.width = width
        self.tty = hasattr(self.stream, "isatty") and self.stream.isatty()

    def message(self, text: str) -> None:
        self.stream.write(f"... {text}\n")
        self.stream.flush()

    def __call__(self, done_chunks: int, chunks: int, done: int, members: int, elapsed: float):
        frac = done_chunks / chunks if chunks else 1.0
        bar = "#" * round(frac * self.width) + "." * (self.width - round(frac * self.width))
        rate = f", {elapsed / done * 1e3:.1f} ms/member" if done else ""
        line = (
            f"[{bar}] chunk {done_chunks}/{chunks}, {done}/{members} members, {elapsed:.1f} s{rate}"
        )
        if self.tty:
            end = "\n" if done_chunks == chunks else ""
            self.stream.write(f"\r{line}{end}")
        else:
            self.stream.write(f"    {line}\n")
        self.stream.flush()


# --------------------------------------------------------------------------------------
# Running
# --------------------------------------------------------------------------------------


@dataclasses.dataclass
class Sweep:
    """A validated sweep, ready to run: members' configurations and the batch layout.

    Build with `prepare`; `run` gives the `xarray.Dataset`. ``bytes_per_member`` is the
    memory of one member's saved arrays (states and output columns, float64); a chunk
    holds ``chunk_size`` members' worth while it runs, and the results hold all members'.
    """

    spec: SweepSpec
    values: list[dict[str, Any]]
    configs: list[RunConfig]
    num_save: int
    chunk_size: int
    devices: list
    resolved_base: dict

    @property
    def size(self) -> int:
        return len(self.configs)

    @property
    def num_chunks(self) -> int:
        return math.ceil(self.size / self.chunk_size)

    @property
    def bytes_per_member(self) -> int:
        """Saved arrays per member: ``num_save * (N_STATE + len(COLUMNS)) * 8`` bytes."""
        return self.num_save * (N_STATE + len(COLUMNS) + 1) * 8

    def ts(self, i: int) -> np.ndarray:
        """Save times of member ``i``: ``linspace(0, T_i, num_save)``, s."""
        return np.linspace(0.0, self.configs[i].duration, self.num_save)

    def run(self, progress: Callable | None = None) -> "Any":
        return _run(self, progress)


def prepare(
    base: dict | str | pathlib.Path | None,
    axes: dict[str, Sequence] | None = None,
    *,
    mode: str = "grid",
    num_save: int | None = None,
    chunk_size: int | None = None,
    devices: Sequence | None = None,
) -> Sweep:
    """Validate a sweep and build every member's configuration (no integration yet).

    ``base`` may be a `SweepSpec` (then the other arguments override its options), a run
    configuration dict, a TOML path, or None (Table 2 defaults). Raises `SweepError` /
    `ConfigError` with a one-line message naming the key.
    """
    if isinstance(base, SweepSpec):
        spec = dataclasses.replace(
            base,
            num_save=num_save if num_save is not None else base.num_save,
            chunk_size=chunk_size if chunk_size is not None else base.chunk_size,
        )
    else:
        if base is None:
            raw = {}
        elif isinstance(base, dict):
            raw = copy.deepcopy(base)
        else:
            raw = read_toml(base)
        axes = {
            k: list(v) if isinstance(v, tuple | np.ndarray) else v for k, v in (axes or {}).items()
        }
        axes = {
            k: [x.item() if isinstance(x, np.generic) else x for x in v]
            if isinstance(v, list)
            else v
            for k, v in axes.items()
        }
        spec = SweepSpec(base=raw, axes=axes, mode=mode, num_save=num_save, chunk_size=chunk_size)
    _check_spec(spec)
    values = _member_values(spec)
    configs = []
    for i, v in enumerate(values):
        try:
            configs.append(load_run(member_config(spec.base, v), name=f"member {i}"))
        except ConfigError as e:
            raise SweepError(
                f"sweep member {i} ({_label(v)}): {str(e).split(': ', 1)[-1]}"
            ) from None
    # Structure: the same for every member, else name the key that changes it.
    ref = _structure(configs[0].model)
    for i, c in enumerate(configs[1:], start=1):
        if _structure(c.model) != ref:
            culprit = next(
                (
                    k
                    for k, vals in spec.axes.items()
                    if len({repr(_value_signature(x)) for x in vals}) > 1
                ),
                None,
            )
            if culprit is None:
                culprit = next((k for k in spec.axes if values[i][k] != values[0][k]), "?")
            raise SweepError(
                f"sweep: {culprit}: members differ in model structure (e.g. the number of "
                f"layers or list lengths; member 0 vs member {i}); run one sweep per structure"
            )
    s0 = configs[0].solver
    for i, c in enumerate(configs):
        if (type(c.solver.solver), c.solver.max_steps) != (type(s0.solver), s0.max_steps):
            raise SweepError(f"sweep member {i}: solver method and max_steps must match the base")
    if num_save is None:
        num_save = spec.num_save
    if num_save is None:
        solver_t = spec.base.get("solver", {})
        explicit = isinstance(solver_t, dict) and "save_interval" in solver_t
        num_save = max(len(c.ts) for c in configs) if explicit else DEFAULT_NUM_SAVE
    if isinstance(num_save, bool) or not isinstance(num_save, int) or num_save < 2:
        raise SweepError(f"sweep: num_save must be an integer >= 2, got {num_save!r}")
    devices = list(devices) if devices is not None else jax.devices()
    ndev = len(devices)
    chunk = spec.chunk_size if chunk_size is None else chunk_size
    if chunk is None:
        chunk = min(DEFAULT_CHUNK_SIZE, len(configs))
    if isinstance(chunk, bool) or not isinstance(chunk, int) or chunk < 1:
        raise SweepError(f"sweep: chunk_size must be a positive integer, got {chunk!r}")
    chunk = ndev * math.ceil(chunk / ndev)
    try:
        resolved_base = load_run(spec.base, name="base").resolved
    except ConfigError:  # the base may be incomplete without the swept keys
        resolved_base = configs[0].resolved
    return Sweep(
        spec=spec,
        values=values,
        configs=configs,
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
    progress: Callable | bool | None = None,
):
    """Run a parametric sweep and return its results as an `xarray.Dataset`.

    **Arguments:**

    - `base`: the base run configuration (dict in the INTERFACE.md schema, TOML path, or
      None for Table 2), or a `SweepSpec` (from `load_sweep`).
    - `axes`: dotted key -> list of values, e.g. ``{"plan.radius": [30.0, 100.0, 300.0]}``;
      list keys take a list of lists (``{"soil.k1": [[1.0, 100.0, 1.0], ...]}``).
    - `mode`: ``"grid"`` (Cartesian product; one dimension per key) or ``"zip"`` (aligned
      lists; one ``member`` dimension with the keys as coordinates on it).
    - `num_save`: saved states per member (see `SweepSpec`).
    - `chunk_size`: members per compiled batch (see `SweepSpec`).
    - `devices`: devices to shard each chunk over (default ``jax.devices()``).
    - `progress`: a callable ``(done_chunks, chunks, done_members, members, elapsed_s)``,
      or True for a `ProgressBar` on stderr.

    **Returns:** an `xarray.Dataset` with dimensions ``(*swept keys, "progress")``:
    variables named as the trajectory columns (`mole_jax.TRAJECTORY_COLUMNS` and
    `mole_jax.EXTRA_COLUMNS`, ``units`` attributes), per-member summaries without the
    ``progress`` axis (`SUMMARY_UNITS`, ``status``), and attributes ``configuration``
    (the resolved base, JSON), ``mole_jax_version``, ``sweep`` (the spec, JSON) and the
    memory figures. A member whose solver fails does not fail the others: its ``status``
    says why.
    """
    prepared = prepare(
        base, axes, mode=mode, num_save=num_save, chunk_size=chunk_size, devices=devices
    )
    if progress is True:
        progress = ProgressBar()
    return prepared.run(progress or None)


def _stack(items: list) -> Any:
    return jax.tree.map(lambda *xs: np.stack([np.asarray(x) for x in xs]), *items)


def _run(sw: Sweep, progress: Callable | None):
    start = time.perf_counter()
    configs = sw.configs
    n, chunk = sw.num_save, sw.chunk_size
    dyn0, static = eqx.partition(configs[0].model, eqx.is_array)
    dyns = [eqx.partition(c.model, eqx.is_array)[0] for c in configs]
    s0 = configs[0].solver
    fn = _batched_run(static, s0.solver, s0.adjoint, s0.max_steps)
    mesh = jax.sharding.Mesh(np.array(sw.devices), ("batch",))
    sharding = jax.sharding.NamedSharding(mesh, jax.sharding.PartitionSpec("batch"))

    def batch_of(index: list[int]) -> _Batch:
        b = _Batch(
            model=_stack([dyns[i] for i in index]),
            ts=np.stack([sw.ts(i) for i in index]),
            rtol=np.array([configs[i].solver.rtol for i in index], dtype=float),
            atol=np.array([configs[i].solver.atol for i in index], dtype=float),
        )
        return jax.device_put(b, sharding)

    chunks = [list(range(a, min(a + chunk, sw.size))) for a in range(0, sw.size, chunk)]
    key = (
        _structure(dyn0),
        jax.tree.structure(static),
        type(s0.solver),
        s0.max_steps,
        type(s0.adjoint),
        n,
        chunk,
        tuple(str(d) for d in sw.devices),
    )
    if progress is not None and hasattr(progress, "message") and key not in _COMPILED:
        progress.message(
            f"compiling the batched solver ({chunk} members per chunk, {n} saved "
            f"states each, {len(sw.devices)} device(s))"
        )
    t_compile = time.perf_counter()
    first = chunks[0] + [chunks[0][-1]] * (chunk - len(chunks[0]))
    compiled, mem = _compiled(key, fn, batch_of(first))
    t_compile = time.perf_counter() - t_compile

    cols = {c: np.empty((sw.size, n)) for c in COLUMNS}
    result = np.zeros(sw.size, dtype=int)
    finite = np.zeros(sw.size, dtype=bool)
    num_steps = np.zeros(sw.size, dtype=int)
    rss0 = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    t_run = time.perf_counter()
    done = 0
    if progress is not None:
        progress(0, len(chunks), 0, sw.size, 0.0)
    for ci, index in enumerate(chunks):
        padded = index + [index[-1]] * (chunk - len(index))
        out, stats = compiled(batch_of(padded))
        k = len(index)
        for c in COLUMNS:
            cols[c][index] = np.asarray(out[c])[:k]
        result[index] = np.asarray(stats["result"])[:k]
        finite[index] = np.asarray(stats["finite"])[:k]
        num_steps[index] = np.asarray(stats["num_steps"])[:k]
        done += k
        if progress is not None:
            progress(ci + 1, len(chunks), done, sw.size, time.perf_counter() - t_run)
    t_run = time.perf_counter() - t_run
    rss1 = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    status = [
        _result_message(int(r)) if r != 0 else ("ok" if f else "non-finite state (NaN or inf)")
        for r, f in zip(result, finite, strict=True)
    ]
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
    return _dataset(sw, cols, status, num_steps, memory, timing)


# --------------------------------------------------------------------------------------
# Results
# --------------------------------------------------------------------------------------


def _coord(values: list) -> np.ndarray:
    if all(isinstance(v, int | float) and not isinstance(v, bool) for v in values):
        return np.asarray(values, dtype=float)
    return np.asarray([v if isinstance(v, str) else json.dumps(v) for v in values], dtype=object)


def _member_metrics(o: dict[str, np.ndarray]) -> dict[str, float]:
    from ._run import metrics

    with np.errstate(all="ignore"):
        m = metrics(o)
    return {k: (np.nan if v is None else v) for k, v in m.items()}


def _dataset(sw: Sweep, cols, status, num_steps, memory, timing):
    import xarray as xr

    from . import __version__

    spec = sw.spec
    keys = list(spec.axes)
    n = sw.num_save
    if spec.mode == "grid":
        dims = keys
        shape = tuple(len(spec.axes[k]) for k in keys)
        coords = {k: (k, _coord(spec.axes[k])) for k in keys}
    else:
        dims = ["member"]
        shape = (sw.size,)
        coords = {"member": ("member", np.arange(sw.size))}
        coords.update({k: ("member", _coord(spec.axes[k])) for k in keys})
    coords["progress"] = (
        "progress",
        np.linspace(0.0, 1.0, n),
        {
            "units": "1",
            "long_name": "fraction of the run's duration, t / t_end (each member saves at "
            "t = progress * duration)",
        },
    )
    data = {}
    for c in COLUMNS:
        data[c] = ([*dims, "progress"], cols[c].reshape(*shape, n), {"units": UNITS[c]})
    per = [_member_metrics({c: cols[c][i] for c in COLUMNS}) for i in range(sw.size)]
    for name, unit in SUMMARY_UNITS.items():
        if name == "duration":
            v = np.array([c.duration for c in sw.configs])
        elif name == "path_length":
            v = np.array(
                [c.resolved.get("plan", {}).get("path_length", np.nan) for c in sw.configs]
            )
        elif name == "num_steps":
            v = np.asarray(num_steps)
        else:
            v = np.array([m[_SUMMARY_SOURCE.get(name, name)] for m in per], dtype=float)
        data[name] = (dims, v.reshape(shape), {"units": unit, "long_name": f"per member: {name}"})
    data["status"] = (
        dims,
        np.asarray(status, dtype=object).reshape(shape),
        {"long_name": "solver status: 'ok' or why the member failed"},
    )
    data["t"][2]["long_name"] = "time of each saved state, s (progress * duration)"
    attrs = {
        "title": "mole_jax parametric sweep",
        "mole_jax_version": __version__,
        "configuration": json.dumps(sw.resolved_base),
        "sweep": spec.to_json(),
        "sweep_mode": spec.mode,
        "swept_keys": json.dumps(keys),
        "num_members": sw.size,
        "num_save": n,
        "num_devices": len(sw.devices),
        "devices": json.dumps([str(d) for d in sw.devices]),
        "num_failed": int(sum(s != "ok" for s in status)),
        "memory": json.dumps(memory),
        "bytes_per_member": memory["bytes_per_member"],
        "timing": json.dumps(timing),
        "alignment": "members share the progress axis (t / t_end); t, s_ref (planned arc "
        "length, m) and x_ref (planned depth, m) are variables on it",
        "units": "SI (m, kg, s, N, rad); DLS in deg/30 m",
    }
    return xr.Dataset(data, coords=coords, attrs=attrs)


def member_table(ds) -> tuple[list[str], list[list]]:
    """Rows of ``summary.csv``: swept values, then `SUMMARY_CSV_COLUMNS`, then the member
    index (last, so the first columns are the swept keys as INTERFACE.md says)."""
    keys = json.loads(ds.attrs["swept_keys"])
    flat = ds.stack(_m=list(ds["status"].dims)) if ds["status"].ndim > 1 else ds
    dim = flat["status"].dims[0]
    rows = []
    for i in range(flat.sizes[dim]):
        row = []
        for k in keys:
            v = flat[k].values[i]
            row.append(v.item() if hasattr(v, "item") else v)
        for c in SUMMARY_CSV_COLUMNS:
            v = flat[_CSV_SOURCE.get(c, c)].values[i]
            v = v.item() if hasattr(v, "item") else v
            row.append(v)
        row.append(i)
        rows.append(row)
    return [*keys, *SUMMARY_CSV_COLUMNS, "member"], rows


def write_summary_csv(ds, path: pathlib.Path) -> None:
    import csv

    header, rows = member_table(ds)
    with open(path, "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(header)
        for row in rows:
            w.writerow(
                [
                    ""
                    if isinstance(v, float) and not math.isfinite(v)
                    else (f"{v:.10g}" if isinstance(v, float) else v)
                    for v in row
                ]
            )


def write_netcdf(ds, path: pathlib.Path) -> str:
    """Write the dataset as netCDF; returns the engine used.

    Tries ``h5netcdf`` (needs ``h5py``), then ``netcdf4`` (both netCDF-4: strings and
    int64 kept), then ``scipy`` (netCDF-3: int64 stored as int32, strings as chars).
    """
    errors = []
    for engine in ("h5netcdf", "netcdf4"):
        try:
            ds.to_netcdf(path, engine=engine)
            return engine
        except (ImportError, ValueError, ModuleNotFoundError) as e:
            errors.append(f"{engine}: {e}")
            pathlib.Path(path).unlink(missing_ok=True)
    ds3 = ds.copy()
    for name, var in ds3.variables.items():
        if var.dtype == np.int64:
            ds3[name] = var.astype(np.int32)
    ds3.to_netcdf(path, engine="scipy")
    return "scipy"


def flat_members(ds):
    """The dataset with its swept dimensions stacked into one ``member`` dimension."""
    dims = list(ds["status"].dims)
    if dims == ["member"]:
        return ds
    return ds.stack(member=dims).reset_index("member", drop=False).transpose("member", ...)
