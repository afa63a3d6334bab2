"""Calibration: fit damping, PD gains and soil parameters to reference trajectories.

The fit minimises a weighted least-squares (optionally robust) misfit between the model
and one or more reference trajectories, by gradient descent through the diffrax solve.

**Loss.** Reference ``r`` holds channels ``c`` (any of ``x, y, theta, P, F, M``; m, m,
rad, N, N, N m) at its own times ``t_i`` (s), which become the solve's save times (the
run's duration is the last one). Each residual is scaled by the channel's scale ``s_rc``
(default: the standard deviation of the channel's values in the reference; override
with ``scales``)::

    res_rci = (model_c(t_i) - data_c(t_i)) / s_rc
    L = sum_r  w_r / N_r  sum_{c,i} rho(res_rci)

``w_r`` is the reference's weight and ``N_r`` its number of (time, channel) values, so
that a reference's weight does not depend on how densely it is sampled. ``rho(r) = r^2``
(``"l2"``), or a robust ``"huber"`` (``r^2`` for ``|r| <= delta``, ``2 delta |r| -
delta^2`` beyond) or ``"cauchy"`` (``delta^2 log(1 + r^2/delta^2)``); ``delta`` is
``robust_scale`` (in channel scales, default 0.1). Open-loop references give ``P, F, M``
as inputs, not predictions: those channels are ignored there (with a warning).

**Parameters.** Dotted configuration keys (``FITTABLE``); a list key (``control.kp``)
fits every component, ``control.kp[1]`` one of them. A key shared by several references
is one parameter. Each free parameter ``p`` is fitted through an unconstrained ``u``:

- ``"log"`` (default): ``p = lo + exp(u)``;
- ``"softplus"``: ``p = lo + p_ref softplus(u)`` with ``p_ref = p_0 - lo`` (the starting
  offset, so that ``u`` is dimensionless);
- with a finite upper bound ``hi`` (either transform): ``log p = log lo + (log hi - log lo)
  sigmoid(u)`` where ``lo > 0`` (log-logistic), ``p = hi sigmoid(u)`` where ``lo = 0``.

``lo`` is the lower bound (default 0: positive by construction). Ties follow the run
configuration's own rules: where a reference's config does not give ``damping.cy``, it
follows ``damping.cx`` (``cy`` defaults to ``cx``) unless ``damping.cy`` is fitted too;
where it gives ``soil.k2_over_k1``, ``soil.k2`` (or ``soil.slope_lateral``) follows the
fitted ``soil.k1`` (``soil.slope_axial``) with that ratio.

**Optimisers** (all on ``u``; one compiled value-and-gradient, parameters as data):

- ``"adam"`` (default): ``optax.scale_by_adam`` times a learning rate with a cosine decay
  from ``learning_rate`` (default 0.05, i.e. about 5 % relative change per step in log
  space) to 1 % of it over the step budget (``schedule = "exponential"``: halving every
  quarter of the budget; ``"constant"``). A step whose run fails is undone and the
  learning rate halved.
- ``"lbfgs"``: the L-BFGS direction of ``optax.scale_by_lbfgs`` (memory 10) with a
  backtracking Armijo line search on the host, each trial reusing the compiled
  value-and-gradient (``optax.lbfgs``'s in-graph zoom line search would compile the solve
  and its gradient a second time).

Convergence: the relative loss change ``|L_k - L_{k-1}| / L_k < ftol`` (default 1e-8) for
``patience`` (5) consecutive steps, or ``max |dL/du| < gtol L`` (default 1e-6: a 1 % change
of any parameter changes the loss by less than ``gtol`` percent, at first order); for
L-BFGS also a predicted decrease ``g.d/2 < ftol L``, or a line search that finds no
decrease while ``g.d/2 < 1e-6 L`` (the loss's noise floor: adaptive steps make it rough at
about 1e-6 relative). Otherwise the step budget ends the fit. Whatever the optimizer says,
the fit counts as converged only if a Gauss-Newton step at the end would lower the loss by
less than ``GN_DECREMENT_TOL`` (0.1 %): this catches plateaus where the gradient vanishes
without a minimum (for example a parameter the data cannot see wandering off).

**Gradients** use reverse mode through the solve with ``diffrax.RecursiveCheckpointAdjoint``
(exact gradient of the discretised solve, never the backsolve adjoint). Its ``checkpoints``
(default None: diffrax's own binomial schedule for ``max_steps``) set the memory: about
``checkpoints x`` the solver's loop state (a few hundred float64s here) plus the saved
trajectory, against recomputing steps in the reverse pass. Measured for the Table 2 case
(5,003 s, 294 solver steps, 200 saved times; ``benchmarks/bench_calibration.py``): XLA
temporaries of the value-and-gradient 0.1 MB with 64 checkpoints, 0.2 MB by default,
0.9 MB with 2,048, at the same ~0.07 s per gradient; the process peak (~1.3 GB) is XLA's
compilation, not the checkpoints.

**Statistics** at the optimum come from the Gauss-Newton approximation, with the Jacobian
``J = d res / d log p`` computed by ``jax.jacfwd`` (``diffrax.ForwardMode``) through the
solve. With ``a_k = w_r/N_r`` and IRLS weights ``omega_k`` (1 for ``"l2"``), ``H = J^T
diag(a omega) J`` and the covariance of ``log p`` is the sandwich
``H^+ (J^T diag(a^2 omega^2 sigma^2) J) H^+``, where ``sigma_rc^2`` is the residual
variance of channel ``c`` of reference ``r`` (``sum omega res^2 / (n_rc (1 - n_p/N))``).
It equals ``s^2 (J^T J)^{-1}`` when all scaled channels share one noise level.
Standard errors are reported in natural units (``p sigma_log p``); the correlation matrix
is the same in either. Directions of ``H`` below ``1e-12`` of its largest eigenvalue
are undetermined: parameters they involve get a ``None`` standard error. Warnings name
combinations (eigenvectors of the covariance) whose relative standard error exceeds 1,
pairs with ``|correlation| > 0.95``, parameters with relative standard error > 1,
parameters at a bound, and a fit that did not converge.
"""

import dataclasses
import math
import pathlib
import re
import sys
import time
from collections.abc import Callable, Sequence
from typing import Any

import diffrax
import equinox as eqx
import jax
import jax.flatten_util
import jax.numpy as jnp
import numpy as np
import optax

from ._config import ConfigError, RunConfig, load_run, read_toml
from ._control import PDTracking
from ._dynamics import Model
from ._regolith import ConstantProfile, LayeredProfile, LinearProfile, TabulatedProfile
from ._simulate import SimulationError, SolverConfig, solve

#: Channels a reference may hold, in order, and their units.
CHANNELS = ("x", "y", "theta", "P", "F", "M")
CHANNEL_UNITS = {"x": "m", "y": "m", "theta": "rad", "P": "N", "F": "N", "M": "N m"}
OPTIMIZERS = ("adam", "lbfgs")
LOSSES = ("l2", "huber", "cauchy")
TRANSFORMS = ("log", "softplus")
SCHEDULES = ("cosine", "exponential", "constant")

#: Thresholds of the identifiability warnings.
CORRELATION_WARN = 0.95
RELATIVE_ERROR_WARN = 1.0
_EIG_RCOND = 1e-12
#: A fit is converged only if a Gauss-Newton step would lower the loss by less than this
#: fraction (checked at the end, whatever the optimizer's own criterion said).
GN_DECREMENT_TOL = 1e-3


def _profile(m: Model, *types):
    profile = m.regolith.profile
    if not isinstance(profile, types):
        names = {ConstantProfile: "constant", LayeredProfile: "layered",
                 LinearProfile: "linear", TabulatedProfile: "table"}  # fmt: skip
        raise _Absent(f"soil.model = {names.get(type(profile), type(profile).__name__)!r}")
    return profile


def _driver(m: Model) -> PDTracking:
    if not isinstance(m.driver, PDTracking):
        raise _Absent("an open-loop [drive] run")
    return m.driver


class _Absent(Exception):
    """The key has no leaf in this reference's model (the message says why)."""


_KSOIL = (ConstantProfile, LayeredProfile, TabulatedProfile)

#: Fittable keys and how each finds its leaf in a `Model` (scalar or vector).
FITTABLE: dict[str, Callable[[Model], Any]] = {
    "damping.cx": lambda m: m.damping.cx,
    "damping.cy": lambda m: m.damping.cy,
    "damping.ctheta": lambda m: m.damping.ctheta,
    "control.kp": lambda m: _driver(m).kp,
    "control.kd": lambda m: _driver(m).kd,
    "soil.k1": lambda m: _profile(m, *_KSOIL).k1,
    "soil.k2": lambda m: _profile(m, *_KSOIL).k2,
    "soil.slope_axial": lambda m: _profile(m, LinearProfile).slope_axial,
    "soil.slope_lateral": lambda m: _profile(m, LinearProfile).slope_lateral,
    "soil.density": lambda m: m.regolith.density,
    "soil.friction": lambda m: m.regolith.friction,
    "gravity": lambda m: m.regolith.gravity,
    "robot.mass": lambda m: m.robot.mass,
    "robot.diameter": lambda m: m.robot.diameter,
    "robot.lateral_arm": lambda m: m.robot.lateral_arm,
    "robot.a_over_b": lambda m: m.robot.a_over_b,
}
_NOT_FITTABLE = {
    "soil.interfaces": "interface depths must stay ordered",
    "soil.depth": "tabulated depths must stay ordered",
    "soil.transition_width": "it may be 0 (sharp layers)",
    "robot.length": "it is the length unit of the plan and scales",
}
_STRUCTURE_PREFIXES = ("soil.model", "soil.projection", "soil.memory", "control.actuation",
                       "solver.", "plan.", "drive.", "name")  # fmt: skip

_KEY_RE = re.compile(r"^([A-Za-z_][A-Za-z0-9_.]*?)(?:\[(\d+)\])?$")


def _parse_key(key: Any) -> tuple[str, int | None]:
    if not isinstance(key, str):
        raise ConfigError(f"parameter keys must be strings, got {key!r}")
    match = _KEY_RE.match(key.strip())
    if not match:
        raise ConfigError(f"{key!r} is not a dotted key (like 'damping.cx' or 'control.kp[1]')")
    base, index = match.group(1), match.group(2)
    if base not in FITTABLE:
        if base in _NOT_FITTABLE:
            why = _NOT_FITTABLE[base]
            raise ConfigError(f"{key}: not fittable ({why}); fittable: {', '.join(FITTABLE)}")
        if base.startswith(_STRUCTURE_PREFIXES) or base in ("soil", "control", "damping"):
            raise ConfigError(
                f"{key}: not fittable (structure, a known input or a table); "
                f"fittable: {', '.join(FITTABLE)}"
            )
        import difflib

        hint = difflib.get_close_matches(base, list(FITTABLE), n=1, cutoff=0.6)
        raise ConfigError(
            f"unknown parameter key {key!r}"
            + (f" (did you mean {hint[0]!r}?)" if hint else "")
            + f"; fittable: {', '.join(FITTABLE)}"
        )
    return base, None if index is None else int(index)


# --------------------------------------------------------------------------------------
# References
# --------------------------------------------------------------------------------------


def read_reference_csv(path: str | pathlib.Path) -> dict[str, np.ndarray]:
    """Read a reference trajectory: a CSV with a header row, column ``t`` (s) and any of
    ``x, y, theta, P, F, M`` (SI). Other columns are ignored (a ``trajectory.csv``
    written by ``mole-jax simulate`` works as it is). Raises `ConfigError` naming the
    file on unreadable files, missing ``t``, no usable column or non-numeric values."""
    import csv

    path = pathlib.Path(path)
    try:
        with open(path, newline="") as f:
            rows = list(csv.reader(f))
    except (OSError, UnicodeDecodeError) as e:
        raise ConfigError(
            f"{path}: cannot read data file ({getattr(e, 'strerror', None) or e})"
        ) from None
    except csv.Error as e:
        raise ConfigError(f"{path}: not a CSV file ({e})") from None
    rows = [r for r in rows if r and any(c.strip() for c in r)]
    if not rows:
        raise ConfigError(f"{path}: empty data file")
    header = [h.strip() for h in rows[0]]
    if "t" not in header:
        raise ConfigError(f"{path}: no column 't' (header: {', '.join(header)})")
    used = [c for c in ("t", *CHANNELS) if c in header]
    if len(used) == 1:
        raise ConfigError(f"{path}: no usable column: need any of {', '.join(CHANNELS)} besides t")
    out = {}
    for name in used:
        j = header.index(name)
        values = []
        for i, row in enumerate(rows[1:], start=2):
            cell = row[j].strip() if j < len(row) else ""
            try:
                values.append(float(cell) if cell else math.nan)
            except ValueError:
                raise ConfigError(
                    f"{path}: line {i}, column {name}: not a number: {cell!r}"
                ) from None
        out[name] = np.asarray(values, dtype=float)
    if out["t"].size == 0:
        raise ConfigError(f"{path}: no data rows")
    return out


@dataclasses.dataclass
class Reference:
    """One reference trajectory and the run configuration that should reproduce it.

    **Arguments:**

    - `config`: the run configuration (TOML path, dict in the INTERFACE.md schema, or
      None for Table 2); its values are the starting guesses.
    - `data`: a CSV path (`read_reference_csv`) or a dict with ``"t"`` (s) and any of
      ``x, y, theta, P, F, M`` (SI), 1-D arrays of equal length.
    - `weight`: ``w_r`` (default 1).
    - `name`: for messages and plots (default: the data file's stem or ``ref<i>``).
    - `channels`: restrict the channels used (default: all present).
    - `scales`: per-channel scale ``s_rc`` in channel units (default: the channel's
      standard deviation in the reference).
    """

    config: Any
    data: Any
    weight: float = 1.0
    name: str | None = None
    channels: Sequence[str] | None = None
    scales: dict[str, float] | None = None


@dataclasses.dataclass
class _Ref:
    name: str
    run: RunConfig
    raw: dict
    ts: np.ndarray
    obs: np.ndarray  # (n, 6), 0 where unused
    mask: np.ndarray  # (n, 6) 0/1
    scale: np.ndarray  # (6,)
    weight: float
    channels: tuple[str, ...]


def _prepare_reference(ref: Reference, i: int, warnings: list[str]) -> _Ref:
    source = ref.config
    if isinstance(source, str | pathlib.Path):
        raw, label = read_toml(source), str(source)
    elif isinstance(source, dict):
        raw, label = source, "config"
    elif source is None:
        raw, label = {}, "default"
    else:
        raise ConfigError(f"reference {i}: config must be a path, a dict or None, got {source!r}")
    run = load_run(raw, name=label)
    if isinstance(ref.data, str | pathlib.Path):
        data, where = read_reference_csv(ref.data), str(ref.data)
        default_name = pathlib.Path(ref.data).stem
    elif isinstance(ref.data, dict):
        data, where = (
            {k: np.asarray(v, dtype=float) for k, v in ref.data.items()},
            f"reference {i} data",
        )
        default_name = f"ref{i}"
    else:
        raise ConfigError(f"reference {i}: data must be a CSV path or a dict of arrays")
    name = ref.name or default_name
    if "t" not in data:
        raise ConfigError(f"{where}: no column 't'")
    t = np.asarray(data["t"], dtype=float)
    if t.ndim != 1 or t.size < 2:
        raise ConfigError(f"{where}: column t must hold at least 2 times")
    present = [c for c in CHANNELS if c in data]
    if ref.channels is not None:
        for c in ref.channels:
            if c not in CHANNELS:
                raise ConfigError(
                    f"{where}: channels: unknown channel {c!r}; allowed: {', '.join(CHANNELS)}"
                )
            if c not in data:
                raise ConfigError(f"{where}: channels: {c!r} is not in the data")
        present = [c for c in CHANNELS if c in ref.channels]
    if not run.tracking:
        inputs = [c for c in present if c in ("P", "F", "M")]
        if inputs:
            warnings.append(
                f"reference {name}: open-loop run: {', '.join(inputs)} are inputs, not "
                "predictions; those channels are not fitted"
            )
            present = [c for c in present if c not in inputs]
    if not present:
        raise ConfigError(f"{where}: no usable column: need any of {', '.join(CHANNELS)}")
    for c in ("t", *present):
        v = np.asarray(data[c], dtype=float)
        if v.shape != t.shape:
            raise ConfigError(f"{where}: column {c} has {v.size} values, t has {t.size}")
        bad = ~np.isfinite(v)
        if bad.any():
            k = int(np.argmax(bad))
            raise ConfigError(
                f"{where}: column {c} has NaN or missing values (first at row {k + 1})"
            )
    if not np.all(np.diff(t) > 0):
        k = int(np.argmax(~(np.diff(t) > 0)))
        raise ConfigError(
            f"{where}: column t must be strictly increasing "
            f"(row {k + 2}: {t[k + 1]:g} after {t[k]:g})"
        )
    if t[0] < 0:
        raise ConfigError(f"{where}: column t must be >= 0 (the run starts at t = 0)")
    weight = ref.weight
    if (
        isinstance(weight, bool)
        or not isinstance(weight, int | float)
        or not weight > 0
        or not math.isfinite(weight)
    ):
        raise ConfigError(f"reference {name}: weight must be a positive number, got {weight!r}")
    user_scales = dict(ref.scales or {})
    for c, s in user_scales.items():
        if c not in CHANNELS:
            raise ConfigError(f"reference {name}: scale: unknown channel {c!r}")
        if (
            isinstance(s, bool)
            or not isinstance(s, int | float)
            or not s > 0
            or not math.isfinite(s)
        ):
            raise ConfigError(f"reference {name}: scale.{c} must be a positive number, got {s!r}")
    n = t.size
    obs, mask, scale = np.zeros((n, 6)), np.zeros((n, 6)), np.ones(6)
    for j, c in enumerate(CHANNELS):
        if c not in present:
            continue
        v = np.asarray(data[c], dtype=float)
        s = float(user_scales.get(c, np.std(v)))
        if not s > 0:
            raise ConfigError(
                f"{where}: column {c} is constant: no default scale; give the reference a "
                f"scale for {c} or leave the channel out"
            )
        obs[:, j], mask[:, j], scale[j] = v, 1.0, s
    return _Ref(name, run, raw, t, obs, mask, scale, float(weight), tuple(present))


# --------------------------------------------------------------------------------------
# Parameters: keys -> components -> leaves
# --------------------------------------------------------------------------------------


@dataclasses.dataclass
class _Component:
    name: str  # "damping.cx" or "control.kp[1]"
    key: str  # the base key
    index: int | None  # component of a list key
    start: float
    lo: float = 0.0
    hi: float = math.inf
    transform: str = "log"
    frozen: bool = False


def _flat_indices(model: Model) -> tuple[Any, int]:
    params, static = eqx.partition(model, eqx.is_inexact_array)
    flat, unravel = jax.flatten_util.ravel_pytree(params)
    marker = unravel(jnp.arange(flat.size, dtype=flat.dtype))
    return eqx.combine(marker, static), flat.size


def _leaf(key: str, model: Model):
    try:
        return FITTABLE[key](model)
    except _Absent as e:
        return e


def _expand(keys, refs: list[_Ref], warnings: list[str]) -> list[_Component]:
    """Components of the requested keys, starting values from the first reference that
    has them."""
    comps: dict[str, _Component] = {}
    for key in keys:
        base, index = _parse_key(key)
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
        if shape == ():
            if index is not None:
                raise ConfigError(f"{key}: {base} is a scalar, not a list")
            names = [(base, None, float(start))]
        else:
            idx = range(shape[0]) if index is None else [index]
            if index is not None and index >= shape[0]:
                raise ConfigError(f"{key}: index out of range ({base} has {shape[0]} values)")
            names = [(f"{base}[{i}]", i, float(start[i])) for i in idx]
        for n, i, s in names:
            if n not in comps:
                comps[n] = _Component(name=n, key=base, index=i, start=s)
    return list(comps.values())


def _component_matches(spec: str, comp: _Component) -> bool:
    base, index = _parse_key(spec)
    return comp.key == base and (index is None or index == comp.index)


def _apply_options(comps, transform, bounds, frozen) -> None:
    if isinstance(transform, str):
        transform = {"*": transform}
    if not isinstance(transform, dict):
        raise ConfigError(
            f"transform must be one of {TRANSFORMS} or a table by key, got {transform!r}"
        )
    for spec, kind in transform.items():
        if kind not in TRANSFORMS:
            raise ConfigError(
                f"transform.{spec} must be one of {', '.join(TRANSFORMS)}, got {kind!r}"
            )
        hits = [c for c in comps if spec == "*" or _component_matches(spec, c)]
        if spec != "*" and not hits:
            raise ConfigError(f"transform: {spec} is not among the fitted parameters")
        for c in hits:
            c.transform = kind
    for spec, pair in (bounds or {}).items():
        ok = (
            isinstance(pair, list | tuple)
            and len(pair) == 2
            and all(not isinstance(v, bool) and isinstance(v, int | float) for v in pair)
        )
        if not ok:
            raise ConfigError(f"bounds.{spec} must be [lower, upper] (numbers; upper may be inf)")
        lo, hi = float(pair[0]), float(pair[1])
        if not (0 <= lo < hi) or math.isnan(hi):
            raise ConfigError(
                f"bounds.{spec} must satisfy 0 <= lower < upper, got [{lo:g}, {hi:g}]"
            )
        hits = [c for c in comps if _component_matches(spec, c)]
        if not hits:
            raise ConfigError(f"bounds: {spec} is not among the fitted parameters")
        for c in hits:
            c.lo, c.hi = lo, hi
    for spec in frozen or ():
        hits = [c for c in comps if _component_matches(spec, c)]
        if not hits:
            raise ConfigError(f"frozen: {spec} is not among the fitted parameters")
        for c in hits:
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


def _assignments(refs: list[_Ref], free: list[_Component]) -> tuple[list, list]:
    """Per reference: the matrix ``A`` mapping natural parameters to flat leaves, and the
    0/1 ``keep`` mask of leaves left at their configured value."""
    mats, keeps = [], []
    fitted_names = {c.name for c in free}
    for r in refs:
        marked, n = _flat_indices(r.run.model)
        a = np.zeros((n, len(free)))
        keep = np.ones(n)

        def assign(key, index, j, factor=1.0, marked=marked, a=a, keep=keep, r=r):
            leaf = _leaf(key, marked)
            if isinstance(leaf, _Absent):
                return
            idx = np.asarray(leaf).astype(int)
            pos = int(idx) if idx.ndim == 0 else int(idx[index])
            a[pos, j] += factor
            keep[pos] = 0.0

        for j, c in enumerate(free):
            assign(c.key, c.index, j)
            # Ties of the configuration's own defaults.
            damp = r.raw.get("damping", {}) if isinstance(r.raw.get("damping", {}), dict) else {}
            if (
                c.key == "damping.cx"
                and "cy" not in damp
                and not any(f.startswith("damping.cy") for f in fitted_names)
            ):
                assign("damping.cy", None, j)
            soil = r.raw.get("soil", {}) if isinstance(r.raw.get("soil", {}), dict) else {}
            ratio = soil.get("k2_over_k1")
            if ratio is not None:
                pairs = {"soil.k1": "soil.k2", "soil.slope_axial": "soil.slope_lateral"}
                lateral = pairs.get(c.key)
                if lateral and lateral not in {f.split("[")[0] for f in fitted_names}:
                    assign(lateral, c.index, j, float(ratio))
        mats.append(a)
        keeps.append(keep)
    return mats, keeps


# --------------------------------------------------------------------------------------
# Traced pieces (parameters as data; structure static)
# --------------------------------------------------------------------------------------

#: How many times each traced function has been traced (compiled): a compile counter.
TRACE_COUNTS: dict[str, int] = {"loss_and_grad": 0, "jacobian": 0}


class _Static(eqx.Module):
    """Hashable structure of a fit: transforms, loss, solver configs."""

    transforms: tuple[str, ...] = eqx.field(
        static=True
    )  # per free parameter: log|softplus|logistic
    loss: str = eqx.field(static=True)
    solvers: tuple = eqx.field(static=True)  # per reference, SolverConfig


def _to_natural(u, static: _Static, lo, hi, ref):
    out = []
    for j, kind in enumerate(static.transforms):
        if kind == "logistic":
            out.append(lo[j] + (hi[j] - lo[j]) * jax.nn.sigmoid(u[j]))
        elif kind == "loglogistic":
            log_lo, log_hi = jnp.log(lo[j]), jnp.log(hi[j])
            out.append(jnp.exp(log_lo + (log_hi - log_lo) * jax.nn.sigmoid(u[j])))
        elif kind == "softplus":
            out.append(lo[j] + ref[j] * jax.nn.softplus(u[j]))
        else:
            out.append(lo[j] + jnp.exp(u[j]))
    return jnp.stack(out)


def _from_natural(p: np.ndarray, transforms, lo, hi, ref) -> np.ndarray:
    u = np.empty(len(p))
    for j, kind in enumerate(transforms):
        if kind in ("logistic", "loglogistic"):
            if kind == "logistic":
                f = (p[j] - lo[j]) / (hi[j] - lo[j])
            else:
                f = math.log(p[j] / lo[j]) / math.log(hi[j] / lo[j])
            u[j] = math.log(f / (1 - f))
        elif kind == "softplus":
            y = (p[j] - lo[j]) / ref[j]
            u[j] = y + math.log(-math.expm1(-y))
        else:
            u[j] = math.log(p[j] - lo[j])
    return u


def _predict(model: Model, ts, solver: SolverConfig):
    """``(n, 6)`` predictions of ``x, y, theta, P, F, M`` at ``ts`` and the run's ok flag."""
    sol = solve(model, ts, solver)
    ys = sol.ys
    p, f, m = jax.vmap(lambda t, z: model.driver.forces(t, z, model.robot))(ts, ys)
    pred = jnp.concatenate([ys[:, :3], jnp.stack([p, f, m], axis=1)], axis=1)
    return pred, sol.ok


def _models(p, data):
    models = []
    for base, a, keep in zip(data["models"], data["A"], data["keep"], strict=True):
        params, static = eqx.partition(base, eqx.is_inexact_array)
        flat, unravel = jax.flatten_util.ravel_pytree(params)
        models.append(eqx.combine(unravel(flat * keep + a @ p), static))
    return models


def _rho(res, loss: str, delta):
    if loss == "huber":
        a = jnp.abs(res)
        return jnp.where(a <= delta, res**2, 2 * delta * a - delta**2)
    if loss == "cauchy":
        return delta**2 * jnp.log1p((res / delta) ** 2)
    return res**2


def _scaled_residuals(p, static: _Static, data):
    out, preds, oks = [], [], []
    for model, solver, ts, obs, mask, scale, rtol, atol in zip(
        _models(p, data), static.solvers, data["ts"], data["obs"], data["mask"], data["scale"],
        data["rtol"], data["atol"], strict=True,
    ):  # fmt: skip
        pred, ok = _predict(model, ts, dataclasses.replace(solver, rtol=rtol, atol=atol))
        out.append(mask * (pred - obs) / scale)
        preds.append(pred)
        oks.append(ok)
    return out, preds, jnp.all(jnp.stack(oks))


def _loss_u(u, static: _Static, data):
    TRACE_COUNTS["loss_and_grad"] += 1  # runs at trace time only
    p = _to_natural(u, static, data["lo"], data["hi"], data["ref"])
    res, _, ok = _scaled_residuals(p, static, data)
    total = sum(a * jnp.sum(_rho(r, static.loss, data["delta"]))
                for a, r in zip(data["a"], res, strict=True))  # fmt: skip
    return total, ok


@eqx.filter_jit
def _loss_and_grad(u, static, data):
    (value, ok), grad = jax.value_and_grad(_loss_u, has_aux=True)(u, static, data)
    return value, grad, ok


@eqx.filter_jit
def _jacobian(q, static, data):
    """``d res / d log p`` by forward mode, with the residuals and predictions."""
    TRACE_COUNTS["jacobian"] += 1
    fwd = _Static(
        transforms=static.transforms,
        loss=static.loss,
        solvers=tuple(
            dataclasses.replace(s, adjoint=diffrax.ForwardMode()) for s in static.solvers
        ),
    )

    def f(q):
        res, preds, ok = _scaled_residuals(jnp.exp(q), fwd, data)
        flat = jnp.concatenate([r.ravel() for r in res])
        return flat, (flat, preds, ok)

    jac, aux = jax.jacfwd(f, has_aux=True)(q)
    return jac, aux


# --------------------------------------------------------------------------------------
# The fit
# --------------------------------------------------------------------------------------


@dataclasses.dataclass
class CalibrationResult:
    """What `calibrate` found. Values in SI; see the module docstring for definitions.

    - `parameters`, `std_error`, `relative_std_error`: by requested key (lists for list
      keys; frozen components keep their value and have ``None`` errors).
    - `names`, `values`, `errors`: per free component (``"control.kp[1]"``).
    - `correlation`: matrix over `names`.
    - `loss_initial`, `loss_final`, `loss_history` (one value per step, the first is the
      start), `converged`, `steps`, `evaluations`, `warnings`.
    - `rms_before`, `rms_after`: per reference, per channel, in channel units.
    - `identifiability`: the covariance's eigen-directions in log parameters
      (relative standard error and normalised direction), least determined first.
    """

    parameters: dict
    std_error: dict
    relative_std_error: dict
    names: list[str]
    values: np.ndarray
    errors: list
    correlation: np.ndarray
    loss_initial: float
    loss_final: float
    loss_history: list[float]
    converged: bool
    stop_reason: str
    gauss_newton_decrement: float
    steps: int
    evaluations: int
    warnings: list[str]
    rms_before: dict
    rms_after: dict
    identifiability: list[dict]
    settings: dict
    wall_time_s: float
    references: list = dataclasses.field(repr=False, default_factory=list)

    def to_json(self) -> dict:
        """The ``fit.json`` content (INTERFACE.md keys plus the extras)."""
        corr = [[_finite_or_none(v) for v in row] for row in self.correlation]
        return {
            "parameters": self.parameters,
            "std_error": self.std_error,
            "relative_std_error": self.relative_std_error,
            "correlation": {"parameters": self.names, "matrix": corr},
            "loss_initial": self.loss_initial,
            "loss_final": self.loss_final,
            "converged": self.converged,
            "stop_reason": self.stop_reason,
            "gauss_newton_decrement": self.gauss_newton_decrement,
            "steps": self.steps,
            "evaluations": self.evaluations,
            "warnings": self.warnings,
            "rms_before": self.rms_before,
            "rms_after": self.rms_after,
            "loss_history": self.loss_history,
            "identifiability": self.identifiability,
            "settings": self.settings,
            "wall_time_s": self.wall_time_s,
            "units": "SI (m, kg, s, N, rad); rms in channel units",
        }


def _finite_or_none(v):
    v = float(v)
    return v if math.isfinite(v) else None


_RUNTIME_ERRORS = (eqx.EquinoxRuntimeError, jax.errors.JaxRuntimeError)


@dataclasses.dataclass
class CalibrationProblem:
    """A prepared fit: references, free parameters and the traced loss (parameters as
    data). `calibrate` builds one; tests and scripts may call its methods directly.

    ``u`` are the transformed parameters (module docstring), ``p`` the natural ones, in
    the order of `names`.
    """

    refs: list
    components: list
    free: list
    static: Any
    data: dict
    counts: list
    p0: np.ndarray
    u0: np.ndarray
    warnings: list

    @property
    def names(self) -> list[str]:
        return [c.name for c in self.free]

    def loss_and_grad(self, u) -> tuple[float, np.ndarray, bool]:
        """``(L, dL/du, ok)`` at ``u``: one call of the compiled value-and-gradient."""
        try:
            value, grad, ok = _loss_and_grad(jnp.asarray(u, dtype=float), self.static, self.data)
            value, grad = float(value), np.asarray(grad)
        except _RUNTIME_ERRORS:
            # A failure inside the implicit solver's linear solves (lineax raises on
            # non-finite output): this point is unusable; the optimisers step back.
            return math.inf, np.full(len(self.free), np.nan), False
        good = bool(ok) and math.isfinite(value) and bool(np.all(np.isfinite(grad)))
        return value, grad, good

    def to_natural(self, u) -> np.ndarray:
        d = self.data
        return np.asarray(
            _to_natural(jnp.asarray(u, dtype=float), self.static, d["lo"], d["hi"], d["ref"])
        )

    def to_transformed(self, p) -> np.ndarray:
        d = self.data
        kinds = self.static.transforms
        return _from_natural(np.asarray(p, dtype=float), kinds, np.asarray(d["lo"]),
                             np.asarray(d["hi"]), np.asarray(d["ref"]))  # fmt: skip

    def jacobian(self, p):
        """``(J, residuals, predictions, ok)`` at natural ``p``: ``J = d res / d log p``."""
        jac, (res, preds, ok) = _jacobian(
            jnp.log(jnp.asarray(p, dtype=float)), self.static, self.data
        )
        return np.asarray(jac), np.asarray(res), [np.asarray(x) for x in preds], bool(ok)


def build_problem(
    references: Sequence[Reference],
    parameters: Sequence[str],
    *,
    loss: str = "l2",
    robust_scale: float = 0.1,
    transform: str | dict = "log",
    bounds: dict | None = None,
    frozen: Sequence[str] = (),
    checkpoints: int | None = None,
) -> CalibrationProblem:
    """Validate the references and parameters (as `calibrate`) and prepare the loss.
    Raises `ConfigError` on bad input; compiles nothing."""
    warnings: list[str] = []
    _check_choice("loss", loss, LOSSES)
    if (
        isinstance(robust_scale, bool)
        or not isinstance(robust_scale, int | float)
        or not robust_scale > 0
    ):
        raise ConfigError(f"robust_scale must be a positive number, got {robust_scale!r}")
    if checkpoints is not None and (
        isinstance(checkpoints, bool) or not isinstance(checkpoints, int) or checkpoints < 1
    ):
        raise ConfigError(f"checkpoints must be a positive integer, got {checkpoints!r}")
    if isinstance(parameters, str) or not parameters:
        raise ConfigError("parameters must be a non-empty list of dotted keys")
    if not references:
        raise ConfigError("give at least one reference")
    refs = [_prepare_reference(r, i, warnings) for i, r in enumerate(references)]
    names = [r.name for r in refs]
    if len(set(names)) != len(names):
        refs = [dataclasses.replace(r, name=f"{r.name}#{i}") for i, r in enumerate(refs)]
    comps = _expand(parameters, refs, warnings)
    _apply_options(comps, transform, bounds, frozen)
    free = [c for c in comps if not c.frozen]
    kinds = tuple(
        c.transform if not math.isfinite(c.hi) else "loglogistic" if c.lo > 0 else "logistic"
        for c in free
    )
    lo = np.array([c.lo for c in free])
    hi = np.array([c.hi if math.isfinite(c.hi) else 1.0 for c in free])
    ref_scale = np.array([max(c.start - c.lo, 1e-300) for c in free])
    p0 = np.array([c.start for c in free])
    u0 = _from_natural(p0, kinds, lo, hi, ref_scale)

    mats, keeps = _assignments(refs, free)
    adjoint = diffrax.RecursiveCheckpointAdjoint(checkpoints=checkpoints)
    # Tolerances travel as data (a new tolerance does not recompile).
    solvers = tuple(
        dataclasses.replace(r.run.solver, adjoint=adjoint, rtol=0.0, atol=0.0) for r in refs
    )
    static = _Static(transforms=kinds, loss=loss, solvers=solvers)
    counts = [float(r.mask.sum()) for r in refs]
    data = {
        "models": [r.run.model for r in refs],
        "A": [jnp.asarray(a) for a in mats],
        "keep": [jnp.asarray(k) for k in keeps],
        "ts": [jnp.asarray(r.ts) for r in refs],
        "obs": [jnp.asarray(r.obs) for r in refs],
        "mask": [jnp.asarray(r.mask) for r in refs],
        "scale": [jnp.asarray(r.scale) for r in refs],
        "a": [jnp.asarray(r.weight / n) for r, n in zip(refs, counts, strict=True)],
        "rtol": [jnp.asarray(float(r.run.solver.rtol)) for r in refs],
        "atol": [jnp.asarray(float(r.run.solver.atol)) for r in refs],
        "lo": jnp.asarray(lo),
        "hi": jnp.asarray(hi),
        "ref": jnp.asarray(ref_scale),
        "delta": jnp.asarray(float(robust_scale)),
    }

    return CalibrationProblem(refs=refs, components=comps, free=free, static=static, data=data,
                              counts=counts, p0=p0, u0=u0, warnings=warnings)  # fmt: skip


def calibrate(
    references: Sequence[Reference],
    parameters: Sequence[str],
    *,
    optimizer: str = "adam",
    steps: int = 500,
    learning_rate: float | None = None,
    schedule: str = "cosine",
    loss: str = "l2",
    robust_scale: float = 0.1,
    transform: str | dict = "log",
    bounds: dict | None = None,
    frozen: Sequence[str] = (),
    ftol: float = 1e-8,
    gtol: float = 1e-6,
    patience: int = 5,
    checkpoints: int | None = None,
    progress: bool | Callable = True,
) -> CalibrationResult:
    """Fit `parameters` (dotted keys, `FITTABLE`) to `references` jointly.

    **Arguments:**

    - `references`: `Reference` objects (each its own run configuration and data).
    - `parameters`: keys; a list key fits every component, ``"control.kp[1]"`` one.
    - `optimizer`: ``"adam"`` (default) or ``"lbfgs"``.
    - `steps`: the step budget (optimizer iterations; 0 only evaluates the start).
    - `learning_rate`: adam's initial rate in ``u`` (default 0.05); L-BFGS's first trial
      step (default 1).
    - `schedule`: adam's decay, ``"cosine"`` (default), ``"exponential"``, ``"constant"``.
    - `loss`: ``"l2"``, ``"huber"`` or ``"cauchy"``; `robust_scale` is ``delta`` in
      channel scales.
    - `transform`: ``"log"`` or ``"softplus"``, or a dict by key.
    - `bounds`: ``{key: [lower, upper]}`` (natural units; upper may be ``inf``).
    - `frozen`: keys or components held at their starting value.
    - `ftol`, `gtol`, `patience`: convergence criteria (module docstring).
    - `checkpoints`: ``diffrax.RecursiveCheckpointAdjoint(checkpoints=...)``.
    - `progress`: print progress on stderr (or a callable ``f(step, loss, gnorm)``).

    Raises `ConfigError` on bad input (before any compilation) and `SimulationError` if
    the run fails at the starting values.
    """
    start_time = time.perf_counter()
    warnings: list[str] = []
    _check_choice("optimizer", optimizer, OPTIMIZERS)
    _check_choice("loss", loss, LOSSES)
    _check_choice("schedule", schedule, SCHEDULES)
    if isinstance(steps, bool) or not isinstance(steps, int) or steps < 0:
        raise ConfigError(f"steps must be a non-negative integer, got {steps!r}")
    for name, v in (("ftol", ftol), ("gtol", gtol)):
        if isinstance(v, bool) or not isinstance(v, int | float) or not v > 0:
            raise ConfigError(f"{name} must be a positive number, got {v!r}")
    if learning_rate is not None and (
        isinstance(learning_rate, bool) or not isinstance(learning_rate, int | float)
        or not learning_rate > 0
    ):  # fmt: skip
        raise ConfigError(f"learning_rate must be a positive number, got {learning_rate!r}")
    if isinstance(patience, bool) or not isinstance(patience, int) or patience < 1:
        raise ConfigError(f"patience must be a positive integer, got {patience!r}")
    problem = build_problem(
        references, parameters, loss=loss, robust_scale=robust_scale, transform=transform,
        bounds=bounds, frozen=frozen, checkpoints=checkpoints,
    )  # fmt: skip
    warnings = problem.warnings
    refs, comps, free = problem.refs, problem.components, problem.free
    counts, p0, u0 = problem.counts, problem.p0, problem.u0

    report = _reporter(progress)
    n_eval = 0

    def evaluate(u):
        nonlocal n_eval
        n_eval += 1
        return problem.loss_and_grad(u)

    from ._progress import phase

    quiet = progress is False or callable(progress)
    with phase(f"compiling the loss and its gradient ({len(refs)} reference(s), "
               f"{len(free)} parameter(s))", quiet=quiet):  # fmt: skip
        value, grad, good = evaluate(u0)
    if not good:
        raise SimulationError(
            "the run failed at the starting values (solver failure or non-finite state); "
            "check the reference configurations"
        )
    history = [value]
    u = u0.copy()
    converged, reason, step = False, "step budget", 0
    quiet_steps = 0
    lr0 = learning_rate or (0.05 if optimizer == "adam" else 1.0)
    if steps == 0:
        reason = "steps = 0: evaluated at the start"
    if optimizer == "adam":
        tx = optax.scale_by_adam()
        opt_state = tx.init(jnp.asarray(u))
        update = _standard_promotion(jax.jit(tx.update))
        factor = 1.0
        for step in range(1, steps + 1):
            lr = _schedule(schedule, lr0, step - 1, steps) * factor
            d, new_state = update(jnp.asarray(grad), opt_state)
            trial = u - lr * np.asarray(d)
            v, g, ok = evaluate(trial)
            if not ok:
                factor *= 0.5
                warnings.append(f"step {step}: the run failed; step undone, learning rate halved")
                history.append(value)
                if factor < 1e-6:
                    reason = "the run fails near the current parameters"
                    break
                continue
            # Convergence on the accepted step.
            rel = abs(v - value) / max(abs(v), 1e-300)
            u, value, grad, opt_state = trial, v, g, new_state
            history.append(value)
            report(step, value, float(np.max(np.abs(grad))))
            quiet_steps = quiet_steps + 1 if rel < ftol else 0
            if quiet_steps >= patience:
                converged, reason = True, f"relative loss change < ftol for {patience} steps"
                break
            if np.max(np.abs(grad)) < gtol * value:
                converged, reason = True, "gradient below gtol"
                break
    else:
        tx = optax.scale_by_lbfgs()
        opt_state = tx.init(jnp.asarray(u))
        update = _standard_promotion(jax.jit(tx.update))
        for step in range(1, steps + 1):
            if np.max(np.abs(grad)) < gtol * value:
                converged, reason, step = True, "gradient below gtol", step - 1
                break
            d, new_state = update(jnp.asarray(grad), opt_state, jnp.asarray(u))
            d = np.asarray(d)
            slope = float(grad @ d)
            if not slope > 0:  # not a descent direction: restart from the gradient
                d, slope = (
                    grad / max(np.linalg.norm(grad), 1e-300),
                    float(grad @ grad) / max(np.linalg.norm(grad), 1e-300),
                )
            # Predicted decrease of a full quasi-Newton step: converged when negligible.
            if 0.5 * slope < ftol * value:
                converged, reason, step = True, "predicted decrease below ftol", step - 1
                break
            eta, accepted = lr0, False
            for _ in range(30):
                trial = u - eta * d
                v, g, ok = evaluate(trial)
                if ok and v <= value - 1e-4 * eta * slope:
                    accepted = True
                    break
                eta *= 0.5
            if not accepted:
                # At the loss's noise floor (adaptive steps make it rough at ~1e-6
                # relative) no step decreases it: converged if little was left to gain.
                converged = 0.5 * slope < 1e-6 * value
                reason = "line search found no decrease" + (
                    " (predicted decrease < 1e-6 of the loss: at its noise floor)"
                    if converged
                    else ""
                )
                step -= 1
                break
            rel = abs(v - value) / max(abs(v), 1e-300)
            u, value, grad, opt_state = trial, v, g, new_state
            history.append(value)
            report(step, value, float(np.max(np.abs(grad))))
            quiet_steps = quiet_steps + 1 if rel < ftol else 0
            if quiet_steps >= patience:
                converged, reason = True, f"relative loss change < ftol for {patience} steps"
                break
            if np.max(np.abs(grad)) < gtol * value:
                converged, reason = True, "gradient below gtol"
                break
    steps_done = step if steps else 0
    if not converged and steps:
        warnings.append(
            f"the fit did not converge ({reason}, {steps_done} steps); the values and errors "
            "below are at the last step"
        )

    p_fit = problem.to_natural(u)
    with phase("Gauss-Newton statistics (forward-mode Jacobian through the solve)", quiet=quiet):
        _, _, preds0, _ = problem.jacobian(p0)
        jac, res, preds, ok = problem.jacobian(p_fit)
    if not ok or not np.all(np.isfinite(jac)):
        raise SimulationError(
            "the run failed (or its Jacobian is not finite) at the fitted values "
            f"{dict(zip(problem.names, map(float, p_fit), strict=True))}"
        )
    stats = _statistics(jac, res, refs, counts, loss, robust_scale,
                        p_fit, [c.name for c in free], warnings)  # fmt: skip
    if converged and stats["decrement"] > GN_DECREMENT_TOL:
        converged = False
        warnings.append(
            f"the optimizer stopped ({reason}) but a Gauss-Newton step would still lower the "
            f"loss by about {stats['decrement']:.1%}: a plateau or poor conditioning, not a "
            "minimum; try other starting values, bounds, or freezing undetermined parameters"
        )
    for c, v in zip(free, p_fit, strict=True):
        span = c.hi - c.lo if math.isfinite(c.hi) else abs(v)
        if abs(v - c.lo) < 1e-6 * span or (math.isfinite(c.hi) and abs(c.hi - v) < 1e-6 * span):
            warnings.append(
                f"{c.name} = {v:.6g} sits at its bound: its standard error is not meaningful"
            )

    def by_key(value_of):
        """By requested key: a list for a whole list key, else one value."""
        out = {}
        for spec in parameters:
            base, index = _parse_key(spec)
            members = [c for c in comps if c.key == base and (index is None or c.index == index)]
            whole_list = index is None and members[0].index is not None
            out[spec.strip()] = (
                [value_of(c) for c in members] if whole_list else value_of(members[0])
            )
        return out

    fitted = {c.name: float(v) for c, v in zip(free, p_fit, strict=True)}
    errs = dict(zip([c.name for c in free], stats["errors"], strict=True))
    result = CalibrationResult(
        parameters=by_key(lambda c: fitted.get(c.name, c.start)),
        std_error=by_key(lambda c: errs.get(c.name)),
        relative_std_error=by_key(
            lambda c: None if errs.get(c.name) is None else errs[c.name] / abs(fitted[c.name])
        ),
        names=[c.name for c in free],
        values=p_fit,
        errors=stats["errors"],
        correlation=stats["correlation"],
        loss_initial=history[0],
        loss_final=value,
        loss_history=history,
        converged=bool(converged),
        stop_reason=reason,
        gauss_newton_decrement=stats["decrement"],
        steps=steps_done,
        evaluations=n_eval,
        warnings=warnings,
        rms_before=_rms(refs, preds0),
        rms_after=_rms(refs, preds),
        identifiability=stats["directions"],
        settings={
            "optimizer": optimizer,
            "step_budget": steps,
            "learning_rate": lr0,
            "schedule": schedule if optimizer == "adam" else None,
            "loss": loss,
            "robust_scale": robust_scale,
            "ftol": ftol,
            "gtol": gtol,
            "patience": patience,
            "checkpoints": checkpoints,
            "transforms": dict(zip(problem.names, problem.static.transforms, strict=True)),
            "bounds": {c.name: [c.lo, c.hi if math.isfinite(c.hi) else None] for c in free},
            "frozen": [c.name for c in comps if c.frozen],
            "starting_values": {c.name: c.start for c in comps},
            "scales": {
                r.name: {c: float(r.scale[CHANNELS.index(c)]) for c in r.channels} for r in refs
            },
        },  # fmt: skip
        wall_time_s=time.perf_counter() - start_time,
        references=[
            {
                "name": r.name,
                "t": r.ts,
                "channels": r.channels,
                "data": {c: r.obs[:, CHANNELS.index(c)] for c in r.channels},
                "before": {c: np.asarray(p0_)[:, CHANNELS.index(c)] for c in r.channels},
                "after": {c: np.asarray(p1_)[:, CHANNELS.index(c)] for c in r.channels},
            }
            for r, p0_, p1_ in zip(refs, preds0, preds, strict=True)
        ],  # fmt: skip
    )
    return result


def _standard_promotion(fn):
    """Run ``fn`` under JAX's standard dtype promotion: optax's L-BFGS mixes int32 and
    int64 indices, which strict promotion (the test suite's setting) rejects."""

    def wrapped(*args):
        with jax.numpy_dtype_promotion("standard"):
            return fn(*args)

    return wrapped


def _check_choice(name, value, allowed):
    if not isinstance(value, str) or value not in allowed:
        raise ConfigError(f"{name} must be one of {', '.join(map(repr, allowed))}; got {value!r}")


def _schedule(kind: str, lr0: float, k: int, n: int) -> float:
    """Learning rate at step ``k`` of ``n``: cosine from ``lr0`` to ``lr0/100``,
    exponential halving every ``n/4`` steps, or constant."""
    if kind == "cosine":
        return lr0 * (0.01 + 0.99 * 0.5 * (1 + math.cos(math.pi * k / max(n, 1))))
    if kind == "exponential":
        return lr0 * 0.5 ** (4 * k / max(n, 1))
    return lr0


def _reporter(progress):
    if callable(progress):
        return progress
    if not progress:
        return lambda *a: None
    last = [0.0]

    def report(step, value, gmax):
        now = time.perf_counter()
        if now - last[0] > 1.0 or step == 1:
            last[0] = now
            print(f"    step {step:5d}  loss {value:.6e}  max|dL/du| {gmax:.3e}", file=sys.stderr)

    return report


def _rms(refs: list[_Ref], preds) -> dict:
    out = {}
    for r, pred in zip(refs, preds, strict=True):
        pred = np.asarray(pred)
        out[r.name] = {
            c: float(
                np.sqrt(np.mean((pred[:, CHANNELS.index(c)] - r.obs[:, CHANNELS.index(c)]) ** 2))
            )
            for c in r.channels
        }
    return out


def _statistics(jac, res, refs, counts, loss, delta, p, names, warnings) -> dict:
    """Gauss-Newton sandwich covariance in log parameters; identifiability warnings."""
    n_p = len(names)
    rows_a, rows_group = [], []
    for i, (r, n) in enumerate(zip(refs, counts, strict=True)):
        size = r.ts.size * 6
        rows_a.append(np.full(size, r.weight / n))
        rows_group.append(i * 6 + np.tile(np.arange(6), r.ts.size))
    a = np.concatenate(rows_a)
    group = np.concatenate(rows_group)
    mask = np.concatenate([r.mask.ravel() for r in refs]) > 0
    jac, res, a, group = jac[mask], res[mask], a[mask], group[mask]
    if loss == "huber":
        omega = np.where(np.abs(res) <= delta, 1.0, delta / np.maximum(np.abs(res), 1e-300))
    elif loss == "cauchy":
        omega = 1.0 / (1.0 + (res / delta) ** 2)
    else:
        omega = np.ones_like(res)
    n_total = res.size
    dof = max(1.0 - n_p / n_total, 1e-3)
    sigma2 = np.empty_like(res)
    for g in np.unique(group):
        sel = group == g
        sigma2[sel] = np.sum(omega[sel] * res[sel] ** 2) / (sel.sum() * dof)
    h = jac.T @ (jac * (a * omega)[:, None])
    score = jac.T @ (a * omega * res)
    b = jac.T @ (jac * (a**2 * omega**2 * sigma2)[:, None])
    lam, vec = np.linalg.eigh(h)
    lam_max = max(float(lam.max()), 1e-300)
    good = lam > _EIG_RCOND * lam_max
    inv = (vec[:, good] / lam[good]) @ vec[:, good].T
    cov = inv @ b @ inv
    # Gauss-Newton decrement: the loss decrease a full Gauss-Newton step would bring.
    loss_value = float(np.sum(a * omega * res**2))
    decrement = float(score @ inv @ score) / max(loss_value, 1e-300)
    # A parameter touched by an undetermined direction has no finite error.
    null = vec[:, ~good]
    undetermined = np.any(np.abs(null) > 1e-6, axis=1) if null.size else np.zeros(n_p, bool)
    sd_log = np.sqrt(np.maximum(np.diag(cov), 0.0))
    errors = [None if undetermined[j] else float(p[j] * sd_log[j]) for j in range(n_p)]
    with np.errstate(invalid="ignore", divide="ignore"):
        corr = cov / np.outer(sd_log, sd_log)
    corr[~np.isfinite(corr)] = np.nan
    np.fill_diagonal(corr, 1.0)

    # Directions: eigenvectors of the covariance (least determined first), plus the
    # numerically undetermined ones.
    directions = []
    for j in np.flatnonzero(~good):
        directions.append(_direction(vec[:, j], math.inf, names))
    c_lam, c_vec = np.linalg.eigh(cov)
    for j in np.argsort(c_lam)[::-1]:
        if null.size and np.linalg.norm(c_vec[:, j] @ null) > 1e-6:
            continue
        directions.append(_direction(c_vec[:, j], math.sqrt(max(c_lam[j], 0.0)), names))
    for d in directions:
        if d["relative_std_error"] is None or d["relative_std_error"] > RELATIVE_ERROR_WARN:
            sd = d["relative_std_error"]
            how = (
                "is not determined at all (a null direction of J^T J)"
                if sd is None
                else f"has relative standard error {sd:.3g}"
            )
            warnings.append(
                f"the data cannot determine the combination {d['combination']}: it {how}; "
                f"dominant parameters: {', '.join(d['dominant'])} (freeze some, or add data "
                "that separates them)"
            )
    for i in range(n_p):
        for j in range(i + 1, n_p):
            if np.isfinite(corr[i, j]) and abs(corr[i, j]) > CORRELATION_WARN:
                warnings.append(
                    f"{names[i]} and {names[j]} are strongly correlated "
                    f"(correlation {corr[i, j]:+.4f}): the data determine mainly a combination"
                )
    for j in range(n_p):
        if errors[j] is None:
            warnings.append(f"{names[j]}: not determined by the data (no finite standard error)")
        elif sd_log[j] > RELATIVE_ERROR_WARN:
            warnings.append(
                f"{names[j]}: relative standard error {sd_log[j]:.3g} > {RELATIVE_ERROR_WARN:g}: "
                "poorly determined by the data"
            )
    return {
        "errors": errors,
        "correlation": corr,
        "directions": directions,
        "decrement": decrement,
        "sigma": {int(g): float(np.sqrt(sigma2[group == g][0])) for g in np.unique(group)},
    }


def _direction(v: np.ndarray, sd: float, names) -> dict:
    v = v / np.linalg.norm(v)
    k = int(np.argmax(np.abs(v)))
    if v[k] < 0:
        v = -v
    order = np.argsort(-np.abs(v))
    dominant = [names[i] for i in order if abs(v[i]) >= 0.3] or [names[order[0]]]
    terms = " ".join(f"{v[i]:+.3f} log({names[i]})" for i in order if abs(v[i]) >= 0.05)
    return {
        "relative_std_error": sd if math.isfinite(sd) else None,
        "direction": {n: float(x) for n, x in zip(names, v, strict=True)},
        "combination": terms,
        "dominant": dominant,
    }


# --------------------------------------------------------------------------------------
# Plots
# --------------------------------------------------------------------------------------


def plot_fit(result: CalibrationResult, out: pathlib.Path) -> list[str]:
    """Write ``fit_<reference>.png`` (per channel: data, before and after; residuals) and
    ``loss_history.png`` into ``out``; returns the file names."""
    from ._plot import _mpl

    plt = _mpl()
    files = []
    for ref in result.references:
        chans = ref["channels"]
        fig, ax = plt.subplots(len(chans), 2, figsize=(12, 2.6 * len(chans) + 0.6),
                               squeeze=False, layout="constrained")  # fmt: skip
        t = ref["t"]
        for i, c in enumerate(chans):
            unit = CHANNEL_UNITS[c]
            a = ax[i, 0]
            a.plot(t, ref["data"][c], ".", ms=3, color="0.4", label="reference data")
            a.plot(t, ref["before"][c], "C1--", lw=1.2, label="start (before)")
            a.plot(t, ref["after"][c], "C0", lw=1.4, label="fitted (after)")
            a.set_ylabel(f"{c} [{unit}]")
            a.grid(alpha=0.3)
            if i == 0:
                a.legend(fontsize=8)
                a.set_title("fit against reference")
            a = ax[i, 1]
            a.plot(t, ref["data"][c] - ref["after"][c], ".", ms=3, color="C0", label="after")
            a.axhline(0.0, color="k", lw=0.8)
            a.set_ylabel(f"data - fit, {c} [{unit}]")
            a.grid(alpha=0.3)
            if i == 0:
                a.set_title("residual after the fit")
        for a in ax[-1]:
            a.set_xlabel("time t [s]")
        fig.suptitle(f"calibration: reference {ref['name']}")
        name = f"fit_{_safe(ref['name'])}.png"
        fig.savefig(out / name, dpi=110)
        plt.close(fig)
        files.append(name)
    fig, a = plt.subplots(figsize=(7, 4), layout="constrained")
    hist = np.asarray(result.loss_history)
    a.semilogy(np.arange(hist.size), hist, "C0.-", ms=3)
    a.set_xlabel("optimizer step")
    a.set_ylabel("loss L [-] (weighted, scaled least squares)")
    a.set_title(f"loss history ({result.settings['optimizer']}; {result.stop_reason})")
    a.grid(alpha=0.3, which="both")
    fig.savefig(out / "loss_history.png", dpi=110)
    plt.close(fig)
    files.append("loss_history.png")
    return files


def _safe(name: str) -> str:
    return re.sub(r"[^A-Za-z0-9_.-]+", "_", name)
