"""Fitted parameters: dotted keys (`FITTABLE`), their components, options and ties.

A parameter is a dotted configuration key; a list key (``control.kp``) fits every
component, ``control.kp[1]`` one of them. A key shared by several references is one
parameter. Each component has a lower bound ``lo`` (default 0: positive by construction),
an optional upper bound ``hi``, a transform (`_transforms`) and may be frozen at its
configured value.

Ties follow the run configuration's own rules: where a reference's config does not give
``damping.cy``, it follows ``damping.cx`` (``cy`` defaults to ``cx``) unless
``damping.cy`` is fitted too; where it gives ``soil.k2_over_k1``, ``soil.k2`` (or
``soil.slope_lateral``) follows the fitted ``soil.k1`` (``soil.slope_axial``) with that
ratio. `assignments` writes both as a linear map from the natural parameters to the
model's flat leaves.
"""

import dataclasses
import math
import re
from collections.abc import Callable, Sequence
from typing import Any

import equinox as eqx
import jax.flatten_util
import jax.numpy as jnp
import numpy as np

from .._config import BY_NAME, KEYS, Key, soil_model_of
from .._control import PDTracking
from .._dynamics import Model
from .._errors import ConfigError, closest
from ._references import CHANNEL_UNITS, CHANNELS as _CHANNELS, PreparedReference
from ._transforms import TRANSFORMS


class _Absent(Exception):
    """The key has no leaf in this reference's model (the message says why)."""


def _accessor(key: Key) -> Callable[[Model], Any]:
    """The registry's leaf of ``key``, or `_Absent` where this model has none (a soil
    key of another soil model, a tracking key in an open-loop run)."""

    def leaf(model: Model):
        if key.mode == "tracking" and not isinstance(model.driver, PDTracking):
            raise _Absent("an open-loop [drive] run")
        soil = soil_model_of(model.regolith.profile)
        if key.soil_models is not None and soil not in key.soil_models:
            raise _Absent(f"soil.model = {soil!r}")
        return key.leaf(model)

    return leaf


#: Fittable keys (the registry's ``fittable``) and how each finds its leaf in a `Model`.
FITTABLE: dict[str, Callable[[Model], Any]] = {k.name: _accessor(k) for k in KEYS if k.fittable}
_KEY_RE = re.compile(r"^([A-Za-z_][A-Za-z0-9_.]*?)(?:\[(\d+)\])?$")


def parse_key(key: Any) -> tuple[str, int | None]:
    """``"control.kp[1]"`` -> ``("control.kp", 1)``; `ConfigError` unless fittable."""
    if not isinstance(key, str):
        raise ConfigError(f"parameter keys must be strings, got {key!r}")
    match = _KEY_RE.match(key.strip())
    if not match:
        raise ConfigError(f"{key!r} is not a dotted key (like 'damping.cx' or 'control.kp[1]')")
    base, index = match.group(1), match.group(2)
    if base not in FITTABLE:
        fittable = ", ".join(FITTABLE)
        known = BY_NAME.get(base)
        if known is not None:
            why = known.not_fittable or (
                "it changes the model's structure" if known.structural else "a table or a name"
            )
            raise ConfigError(f"{key}: not fittable ({why}); fittable: {fittable}")
        if base in ("soil", "control", "damping", "robot", "plan", "drive", "solver"):
            raise ConfigError(f"{key}: not fittable (a table); fittable: {fittable}")
        hint = closest(base, FITTABLE)
        raise ConfigError(
            f"unknown parameter key {key!r}"
            + (f" (did you mean {hint!r}?)" if hint else "")
            + f"; fittable: {fittable}"
        )
    return base, None if index is None else int(index)


@dataclasses.dataclass
class Component:
    """One scalar parameter: a key, or one component of a list key; or a sensor
    parameter of one reference (``kind`` ``"offset"``: its time offset, s; ``"bias"``: a
    channel's bias, in channel units), which may have either sign."""

    name: str  # "damping.cx", "control.kp[1]", "push.offset", "push.bias.P"
    key: str  # the base key ("offset" or "bias" for sensor parameters)
    index: int | None  # component of a list key
    start: float
    lo: float = 0.0
    hi: float = math.inf
    transform: str = "log"
    frozen: bool = False
    kind: str = "model"  # "model", "offset" or "bias"
    reference: int | None = None  # the sensor parameter's reference
    channel: str | None = None  # the bias's channel
    scale: float = 1.0  # a sensor parameter's natural unit (the "linear" transform's)

    @property
    def signed(self) -> bool:
        """A sensor parameter: either sign, statistics in ``p`` rather than ``log p``."""
        return self.kind != "model"

    @property
    def unit(self) -> str:
        """Its unit: the key's (a list key's own component's), s for a time offset, the
        channel's for a bias; "" where the key has none."""
        if self.kind == "offset":
            return "s"
        if self.kind == "bias":
            return CHANNEL_UNITS[self.channel]
        unit = getattr(BY_NAME.get(self.key), "unit", "") or ""
        parts = [u.strip() for u in unit.split(",")]
        if self.index is not None and len(parts) > 1 and self.index < len(parts):
            return parts[self.index]
        return unit

    def matches(self, spec: str) -> bool:
        """Whether the key ``spec`` (``"control.kp"`` or ``"control.kp[1]"``) names it."""
        if self.signed:
            return spec.strip() == self.name
        base, index = parse_key(spec)
        return self.key == base and (index is None or index == self.index)


def _leaf(key: str, model: Model):
    try:
        return FITTABLE[key](model)
    except _Absent as e:
        return e


def _start(key: str, base: str, refs: list[PreparedReference], warnings: list[str]):
    """The starting value of ``base`` (from the first reference that has it)."""
    shape, start, why = None, None, []
    for r in refs:
        leaf = _leaf(base, r.run.model)
        if isinstance(leaf, _Absent):
            why.append(f"{r.name}: {leaf}")
            continue
        value = np.asarray(leaf, dtype=float)
        if shape is None:
            shape, start = value.shape, value
        elif value.shape != shape:
            raise ConfigError(
                f"{key}: shared by references with different shapes ({shape} and "
                f"{value.shape}); give each its own configuration structure"
            )
        elif not np.allclose(value, start, rtol=1e-12, atol=0):
            warnings.append(
                f"{key}: the references' configurations give different values; the fit "
                "starts from the first one's"
            )
    if shape is None:
        raise ConfigError(f"{key}: no reference has this parameter ({'; '.join(why)})")
    return start


def expand(
    keys: Sequence[str], refs: list[PreparedReference], warnings: list[str]
) -> list[Component]:
    """Components of the requested keys (each once), in the order asked."""
    comps: dict[str, Component] = {}
    for key in keys:
        base, index = parse_key(key)
        start = _start(key, base, refs, warnings)
        if start.shape == ():
            if index is not None:
                raise ConfigError(f"{key}: {base} is a scalar, not a list")
            members = [(base, None, float(start))]
        else:
            if index is not None and index >= start.shape[0]:
                raise ConfigError(f"{key}: index out of range ({base} has {start.shape[0]} values)")
            idx = range(start.shape[0]) if index is None else [index]
            members = [(f"{base}[{i}]", i, float(start[i])) for i in idx]
        for name, i, s in members:
            comps.setdefault(name, Component(name=name, key=base, index=i, start=s))
    return list(comps.values())


def sensor_components(refs: list[PreparedReference]) -> list[Component]:
    """The references' fitted time offsets and channel biases (`Reference.offset`,
    `Reference.bias`), starting at 0."""
    comps = []
    for i, r in enumerate(refs):
        if r.offset is not None:
            lo, hi = r.offset
            comps.append(
                Component(
                    name=f"{r.name}.offset",
                    key="offset",
                    index=None,
                    start=0.0,
                    lo=lo,
                    hi=hi,
                    kind="offset",
                    reference=i,
                    scale=max(abs(lo), abs(hi)),
                )
            )
        for c in r.bias:
            j = _CHANNELS.index(c)
            comps.append(
                Component(
                    name=f"{r.name}.bias.{c}",
                    key="bias",
                    index=None,
                    start=0.0,
                    lo=-math.inf,
                    hi=math.inf,
                    transform="linear",
                    kind="bias",
                    reference=i,
                    channel=c,
                    scale=float(r.scale[j]),
                )
            )
    return comps


def by_key(keys: Sequence[str], comps: list[Component], value_of: Callable) -> dict:
    """``value_of(component)`` by requested key: a list for a whole list key."""
    out = {}
    for spec in keys:
        base, index = parse_key(spec)
        members = [c for c in comps if c.key == base and (index is None or c.index == index)]
        whole_list = index is None and members[0].index is not None
        out[spec.strip()] = [value_of(c) for c in members] if whole_list else value_of(members[0])
    return out


def apply_options(comps: list[Component], transform, bounds, frozen) -> None:
    """Set each component's transform, bounds and frozen flag; check the starts."""
    _apply_transforms(comps, transform)
    _apply_bounds(comps, bounds or {})
    for spec in frozen or ():
        for c in _hits(comps, spec, "frozen"):
            c.frozen = True
    for c in comps:
        if not c.frozen and not (c.lo < c.start < c.hi):
            raise ConfigError(
                f"{c.name}: starting value {c.start:g} must lie strictly inside its range "
                f"({c.lo:g}, {c.hi:g}) for the {c.transform} transform; change the "
                "configuration's value or the bounds"
            )
    if all(c.frozen for c in comps):
        raise ConfigError("every fitted parameter is frozen: nothing to fit")


def _hits(comps: list[Component], spec: str, option: str) -> list[Component]:
    sensor = [c for c in comps if c.signed and c.matches(spec)]
    if sensor:
        return sensor
    hits = [c for c in comps if not c.signed and c.matches(spec)]
    if not hits:
        raise ConfigError(f"{option}: {spec} is not among the fitted parameters")
    return hits


def _apply_transforms(comps: list[Component], transform) -> None:
    if isinstance(transform, str):
        transform = {"*": transform}
    if not isinstance(transform, dict):
        raise ConfigError(
            f"transform must be one of {TRANSFORMS} or a table by key, got {transform!r}"
        )
    model = [c for c in comps if not c.signed]
    for spec, kind in transform.items():
        if kind not in TRANSFORMS:
            raise ConfigError(
                f"transform.{spec} must be one of {', '.join(TRANSFORMS)}, got {kind!r}"
            )
        for c in model if spec == "*" else _hits(model, spec, "transform"):
            c.transform = kind


def _apply_bounds(comps: list[Component], bounds: dict) -> None:
    for spec, pair in bounds.items():
        ok = (
            isinstance(pair, list | tuple)
            and len(pair) == 2
            and all(not isinstance(v, bool) and isinstance(v, int | float) for v in pair)
        )
        if not ok:
            raise ConfigError(f"bounds.{spec} must be [lower, upper] (numbers; upper may be inf)")
        lo, hi = float(pair[0]), float(pair[1])
        hits = _hits(comps, spec, "bounds")
        signed = all(c.signed for c in hits)
        if not ((signed or 0 <= lo) and lo < hi) or math.isnan(hi):
            need = "lower < upper" if signed else "0 <= lower < upper"
            raise ConfigError(f"bounds.{spec} must satisfy {need}, got [{lo:g}, {hi:g}]")
        for c in hits:
            c.lo, c.hi = lo, hi
            if c.kind == "bias" and math.isfinite(lo) and math.isfinite(hi):
                c.transform = "log"  # resolved to "logistic" by the bounds


# --------------------------------------------------------------------------------------
# Natural parameters -> model leaves
# --------------------------------------------------------------------------------------


def flat_leaves(model: Model) -> tuple[Any, Callable]:
    """The model's inexact-array leaves as one flat vector, and its inverse."""
    params, static = eqx.partition(model, eqx.is_inexact_array)
    flat, unravel = jax.flatten_util.ravel_pytree(params)
    return flat, lambda v: eqx.combine(unravel(v), static)


def assignments(refs: list[PreparedReference], free: list[Component]) -> tuple[list, list]:
    """Per reference: the matrix ``A`` mapping natural parameters to flat leaves, and the
    0/1 ``keep`` mask of leaves left at their configured value (leaves = ``keep * flat +
    A p``)."""
    fitted_bases = {c.key for c in free}
    mats, keeps = [], []
    for r in refs:
        flat, unflatten = flat_leaves(r.run.model)
        marked = unflatten(jnp.arange(flat.size, dtype=flat.dtype))  # leaf -> its position
        a, keep = np.zeros((flat.size, len(free))), np.ones(flat.size)
        for j, c in enumerate(free):
            if c.signed:
                continue  # a sensor parameter sets no model leaf
            for key, factor in [(c.key, 1.0), *_ties(r.raw, c.key, fitted_bases)]:
                leaf = _leaf(key, marked)
                if isinstance(leaf, _Absent):
                    continue
                idx = np.asarray(leaf).astype(int)
                pos = int(idx) if idx.ndim == 0 else int(idx[c.index])
                a[pos, j] += factor
                keep[pos] = 0.0
        mats.append(a)
        keeps.append(keep)
    return mats, keeps


_LATERAL = {"soil.k1": "soil.k2", "soil.slope_axial": "soil.slope_lateral"}


def _ties(raw: dict, key: str, fitted_bases: set[str]) -> list[tuple[str, float]]:
    """Keys that follow ``key`` in this configuration, with their factors."""
    damping, soil = raw.get("damping", {}), raw.get("soil", {})
    damping = damping if isinstance(damping, dict) else {}
    soil = soil if isinstance(soil, dict) else {}
    ties = []
    if key == "damping.cx" and "cy" not in damping and "damping.cy" not in fitted_bases:
        ties.append(("damping.cy", 1.0))
    ratio = soil.get("k2_over_k1")
    lateral = _LATERAL.get(key)
    if ratio is not None and lateral and lateral not in fitted_bases:
        ties.append((lateral, float(ratio)))
    return ties
