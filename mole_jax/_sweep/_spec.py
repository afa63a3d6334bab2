"""A sweep's specification: a base run configuration, sweep axes and options."""

import copy
import dataclasses
import itertools
import json
import math
import pathlib
from typing import Any

from .._config import BY_NAME, ConfigError, read_toml, sweepable_keys
from .._config._keys import MAX_SAVED_TIMES
from .._errors import closest

#: Default chunk size (members per compiled batch), rounded up to a multiple of the devices.
#: 256: the best throughput of the chunk sizes compared in benchmarks/RESULTS.md.
DEFAULT_CHUNK_SIZE = 256


class SweepError(ConfigError):
    """A bad sweep specification: the one-line message names the key."""


@dataclasses.dataclass(frozen=True)
class SweepSpec:
    """A sweep: base configuration, axes and options, as read from a file or given.

    **Arguments:**

    - `base`: the base run configuration (a dict in the schema of docs/configuration.md).
    - `axes`: dotted key -> list of values, in order (the dataset's dimensions).
    - `mode`: ``"grid"`` (Cartesian product, default) or ``"zip"`` (aligned lists).
    - `num_save`: saved states per member (default: from the base's
      ``solver.save_interval`` if given, else `DEFAULT_NUM_SAVE`).
    - `chunk_size`: members per compiled batch (default `DEFAULT_CHUNK_SIZE`, at most the
      number of members), rounded up to a multiple of the device count.
    - `summaries_only`: keep per-member variables only, no trajectories (for very large
      sweeps).
    - `source`: the sweep file it was read from, which errors name (None: given in
      Python).
    """

    base: dict
    axes: dict[str, list]
    mode: str = "grid"
    num_save: int | None = None
    chunk_size: int | None = None
    summaries_only: bool = False
    source: str | None = dataclasses.field(default=None, compare=False)

    @property
    def size(self) -> int:
        """Number of members: the product of the axes' lengths (grid) or their length (zip)."""
        lengths = [len(v) for v in self.axes.values()]
        if self.mode == "zip":
            return lengths[0] if lengths else 0
        return math.prod(lengths)

    def columns(self) -> dict[str, list]:
        """Each swept key's value for every member, in member order (grid: the last key
        varies fastest)."""
        if self.mode == "zip":
            return {k: list(v) for k, v in self.axes.items()}
        combos = list(itertools.product(*self.axes.values()))
        return {k: [c[i] for c in combos] for i, k in enumerate(self.axes)}

    def member_values(self, i: int) -> dict[str, Any]:
        """The swept values of member ``i``."""
        keys = list(self.axes)
        if self.mode == "zip":
            return {k: self.axes[k][i] for k in keys}
        out, rest = {}, i
        for k in reversed(keys):
            n = len(self.axes[k])
            out[k] = self.axes[k][rest % n]
            rest //= n
        return {k: out[k] for k in keys}

    def label(self, i: int) -> str:
        return ", ".join(f"{k}={json.dumps(v)}" for k, v in self.member_values(i).items())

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


_OPTIONS = {"num_save": 2, "chunk_size": 1}  # option -> its minimum


def load_sweep(path: str | pathlib.Path) -> SweepSpec:
    """Read a sweep file: a run configuration (inline, or ``base = "run.toml"`` relative to
    the sweep file, with inline tables overriding it) plus a ``[sweep]`` table of dotted
    keys -> value lists and the options ``mode``, ``num_save``, ``chunk_size``,
    ``summaries_only``."""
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
    for opt, least in _OPTIONS.items():
        if opt in sweep_t:
            v = sweep_t.pop(opt)
            if isinstance(v, bool) or not isinstance(v, int) or v < least:
                raise SweepError(f"{path}: sweep.{opt} must be an integer >= {least}, got {v!r}")
            options[opt] = v
    if "summaries_only" in sweep_t:
        v = sweep_t.pop("summaries_only")
        if not isinstance(v, bool):
            raise SweepError(f"{path}: sweep.summaries_only must be true or false, got {v!r}")
        options["summaries_only"] = v
    spec = SweepSpec(base=raw, axes=_flatten(sweep_t), mode=mode, source=str(path), **options)
    try:
        check_spec(spec)
    except SweepError as e:
        raise SweepError(f"{path}: {e}") from None
    return spec


def _soil_model(base: dict) -> str:
    soil = base.get("soil", {})
    default = BY_NAME["soil.model"].default
    return soil.get("model", default) if isinstance(soil, dict) else default


def check_spec(spec: SweepSpec) -> None:
    """Validate the axes' shape (the values are validated with the members): raises
    `SweepError` naming the key."""
    if spec.mode not in ("grid", "zip"):
        raise SweepError(f"sweep.mode must be 'grid' or 'zip', got {spec.mode!r}")
    if not isinstance(spec.base, dict):
        raise SweepError(f"the base configuration must be a table, got {type(spec.base).__name__}")
    if not spec.axes:
        raise SweepError(
            "sweep: no axes; give dotted keys -> value lists, e.g. "
            '"plan.radius" = [30.0, 100.0, 300.0]'
        )
    soil_model = _soil_model(spec.base)
    for name, values in spec.axes.items():
        key = BY_NAME.get(name)
        if key is None:
            hint = closest(name, sweepable_keys())
            raise SweepError(
                f"sweep: unknown key {name}"
                + (f" (did you mean {hint}?)" if hint else "")
                + "; sweepable keys are dotted configuration keys such as plan.radius"
            )
        if not key.sweepable:
            raise SweepError(f"sweep: {name} is not sweepable ({key.not_sweepable})")
        if not isinstance(values, list):
            raise SweepError(
                f"sweep: {name} must be a list of values, got {type(values).__name__} {values!r}"
            )
        if not values:
            raise SweepError(f"sweep: {name} is an empty list; give at least one value")
        if key.is_list(soil_model):
            for v in values:
                if not isinstance(v, list):
                    raise SweepError(
                        f"sweep: {name} takes a list per member (a list of lists, e.g. "
                        f"[[1.0, 100.0, 1.0], [1.0, 50.0, 1.0]]); got element {v!r}"
                    )
        elif key.kind == "gravity":
            for v in values:
                if not isinstance(v, str | int | float) or isinstance(v, bool):
                    raise SweepError(f"sweep: gravity values must be names or numbers, got {v!r}")
        else:
            for v in values:
                if isinstance(v, bool) or not isinstance(v, int | float):
                    raise SweepError(f"sweep: {name} values must be numbers, got {v!r}")
    if spec.mode == "zip":
        lengths = {k: len(v) for k, v in spec.axes.items()}
        if len(set(lengths.values())) > 1:
            detail = ", ".join(f"{k} has {n}" for k, n in lengths.items())
            raise SweepError(f"sweep: mode 'zip' needs lists of equal length; {detail}")
    _check_sizes(spec)


def _check_sizes(spec: SweepSpec) -> None:
    """Options that pass as integers but would not fit in memory: saved states past one
    run's budget, and chunks of padding far beyond the members."""

    n = spec.num_save
    if isinstance(n, int) and not isinstance(n, bool) and n > MAX_SAVED_TIMES:
        raise SweepError(
            f"sweep: num_save must be at most {MAX_SAVED_TIMES:.0e} (saved states per member, "
            f"as for one run), got {n!r}"
        )
    chunk, limit = spec.chunk_size, max(spec.size, DEFAULT_CHUNK_SIZE)
    if isinstance(chunk, int) and not isinstance(chunk, bool) and chunk > limit:
        raise SweepError(
            f"sweep: chunk_size = {chunk} is more than the sweep's members ({spec.size}) and "
            f"the default chunk ({DEFAULT_CHUNK_SIZE}): the rest of each chunk would be "
            f"padding, solved and dropped; give at most {limit}"
        )
