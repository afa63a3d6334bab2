"""Calibration study files (``mole-jax calibrate STUDY.toml``): `load_study` parses and
checks one into a `Study`, so that ``calibrate(study.references, **study.options)`` runs
it.

A study has a ``[fit]`` table (``parameters`` and the fit's options, by the names of
``mole-jax calibrate --help``: the loader builds `calibrate`'s option objects from them,
`_fit_options`), one or more
``[[reference]]`` tables (``config``, ``data``, ``weight``, ``name``, ``channels``,
``scale``, ``missing``, ``offset``, ``bias``; paths relative to the study file) and an
optional ``[posterior]`` table (the fields of `NUTS`, used with ``--posterior``). Every
error is a one-line `ConfigError` naming the file and the key.
"""

import dataclasses
import math
import pathlib

from .._config import read_toml
from .._errors import ConfigError, check_known
from ._checks import check_choice, check_integer, is_number
from ._loss import LOSSES
from ._options import OPTIMIZERS, MultiStart, OptionError, ProfileLikelihood, Robust
from ._posterior import NUTS
from ._references import Reference

_FIT_KEYS = (
    "parameters",
    "optimizer",
    "steps",
    "learning_rate",
    "schedule",
    "loss",
    "robust_scale",
    "robust",
    "outlier_threshold",
    "transform",
    "frozen",
    "bounds",
    "starts",
    "start_spread",
    "seed",
    "profile",
    "profile_points",
    "profile_range",
    "ftol",
    "gtol",
    "patience",
    "checkpoints",
)
_REF_KEYS = ("config", "data", "weight", "name", "channels", "scale", "missing", "offset", "bias")


@dataclasses.dataclass(frozen=True)
class Study:
    """A parsed study: its file, its references (paths resolved against the file's
    folder), the keyword arguments of `calibrate` (``parameters``, ``solver``,
    ``robust``, ``multistart``, ``profile``, ...; built from the ``[fit]`` keys, only
    those the file sets) and the `NUTS` options of its ``[posterior]`` table."""

    path: pathlib.Path
    references: list[Reference]
    options: dict
    posterior: NUTS = dataclasses.field(default_factory=NUTS)


def load_study(path: str | pathlib.Path) -> Study:
    """Parse and check a study file. Raises `ConfigError` ``"<file>: <what>"``."""
    path = pathlib.Path(path)
    raw = read_toml(path)
    try:
        check_known(raw, ("fit", "reference", "posterior"))
        options = _fit_options(raw.get("fit"))
        table = raw.get("posterior", {})
        if not isinstance(table, dict):
            raise ConfigError("[posterior] must be a table")
        check_known(table, [f.name for f in dataclasses.fields(NUTS)], "posterior.")
        posterior = _build(NUTS, "posterior.", table, {k: k for k in table})
        tables = raw.get("reference")
        if not isinstance(tables, list) or not tables:
            raise ConfigError("needs at least one [[reference]] table (config, data)")
        refs = [_reference(t, f"reference[{i}]", path.parent) for i, t in enumerate(tables)]
    except ConfigError as e:
        raise ConfigError(f"{path}: {e}") from None
    return Study(path=path, references=refs, options=options, posterior=posterior)


def _is_strings(value) -> bool:
    return isinstance(value, list) and all(isinstance(k, str) for k in value)


def _build(cls, prefix: str, table: dict, keys: dict, **fixed):
    """``cls(**fields)`` with the fields ``keys`` maps to the table's keys (``field:
    key``, those the table sets) and the ``fixed`` ones; its `OptionError` names the
    study's key (``prefix`` + key)."""
    fields = {field: table[key] for field, key in keys.items() if key in table} | fixed
    try:
        return cls(**fields)
    except OptionError as e:
        raise ConfigError(f"{prefix}{keys.get(e.field, e.field)}{e.sub} {e.requirement}") from None


def _fit_options(fit) -> dict:
    """The ``[fit]`` table as `calibrate`'s keyword arguments: its keys as they are
    (parameters, transform, bounds, frozen, outlier_threshold, checkpoints) and the
    option objects the others build (``solver``, ``robust``, ``multistart``,
    ``profile``); only what the table sets."""
    if not isinstance(fit, dict):
        raise ConfigError("needs a [fit] table with parameters = [...]")
    check_known(fit, _FIT_KEYS, prefix="fit.")
    params = fit.get("parameters")
    if not _is_strings(params) or not params:
        raise ConfigError("fit.parameters must be a non-empty list of dotted keys (strings)")
    options = {"parameters": params}
    options |= {
        k: fit[k] for k in ("transform", "frozen", "outlier_threshold", "checkpoints") if k in fit
    }
    if "bounds" in fit:
        if not isinstance(fit["bounds"], dict):
            raise ConfigError("fit.bounds must be a table: key = [lower, upper]")
        options["bounds"] = {
            k: [_inf(v) for v in pair] if isinstance(pair, list) else pair
            for k, pair in fit["bounds"].items()
        }
    if "frozen" in options and not _is_strings(options["frozen"]):
        raise ConfigError("fit.frozen must be a list of dotted keys")
    if "transform" in options and not isinstance(options["transform"], str | dict):
        raise ConfigError("fit.transform must be a string or a table by key")
    if "outlier_threshold" in options and not is_number(options["outlier_threshold"]):
        raise ConfigError(
            f"fit.outlier_threshold must be a number, got {options['outlier_threshold']!r}"
        )
    if "checkpoints" in options:
        check_integer("fit.checkpoints", options["checkpoints"], minimum=1)
    solver = _solver(fit)
    if solver is not None:
        options["solver"] = solver
    robust = _robust(fit)
    if robust is not None:
        options["robust"] = robust
    if any(k in fit for k in ("starts", "start_spread", "seed")):
        # A study's default is one start (MultiStart's, for a multi-start fit, is 8).
        keys = {"starts": "starts", "spread": "start_spread", "seed": "seed"}
        ms = _build(MultiStart, "fit.", fit, keys, **({} if "starts" in fit else {"starts": 1}))
        if ms.starts > 1:
            options["multistart"] = ms
    if any(k in fit for k in ("profile", "profile_points", "profile_range")):
        if fit.get("profile") == "none":
            options["profile"] = None
        else:
            keys = {"parameters": "profile", "points": "profile_points", "range": "profile_range"}
            options["profile"] = _build(ProfileLikelihood, "fit.", fit, keys)
    return options


_SOLVER_KEYS = ("optimizer", "steps", "learning_rate", "schedule", "ftol", "gtol", "patience")


def _solver(fit: dict):
    """``optimizer`` and its options as an optimiser (None: the table sets none of
    them). ``learning_rate`` is Adam's initial rate and L-BFGS's first step; it and
    ``schedule`` are unused by the others."""
    if not any(k in fit for k in _SOLVER_KEYS):
        return None
    name = fit.get("optimizer", "lm")
    check_choice("fit.optimizer", name, tuple(OPTIMIZERS))
    keys = {k: k for k in ("steps", "ftol", "gtol", "patience")}
    if name == "adam":
        keys |= {"learning_rate": "learning_rate", "schedule": "schedule"}
    elif name == "lbfgs":
        keys |= {"first_step": "learning_rate"}
    return _build(OPTIMIZERS[name], "fit.", fit, keys)


def _robust(fit: dict) -> Robust | None:
    """``loss``, ``robust_scale`` and ``robust`` as a `Robust` loss: ``robust = true``
    estimates its scale (Huber's loss, or Cauchy's if ``loss = "cauchy"``); otherwise a
    ``huber`` or ``cauchy`` loss has the scale ``robust_scale`` (default 0.1); ``l2``
    (the default) is None."""
    loss = fit.get("loss", "l2")
    check_choice("fit.loss", loss, LOSSES)
    robust = fit.get("robust", False)
    if not isinstance(robust, bool):
        raise ConfigError(f"fit.robust must be true or false, got {robust!r}")
    kind = "cauchy" if loss == "cauchy" else "huber"
    if robust:
        return Robust(loss=kind)
    if loss == "l2":
        return None
    return _build(
        Robust,
        "fit.",
        fit,
        {"scale": "robust_scale"},
        loss=kind,
        **({} if "robust_scale" in fit else {"scale": 0.1}),
    )


def _reference(t, where: str, base: pathlib.Path) -> Reference:
    """One ``[[reference]]`` table, its paths relative to ``base``."""
    if not isinstance(t, dict):
        raise ConfigError(f"{where} must be a table")
    check_known(t, _REF_KEYS, prefix=f"{where}.")
    if not isinstance(t.get("data"), str):
        raise ConfigError(f"{where}.data must name a CSV file (relative to the study)")
    config = t.get("config")
    if config is not None and not isinstance(config, str):
        raise ConfigError(f"{where}.config must name a TOML file (relative to the study)")
    weight = t.get("weight", 1.0)
    if not is_number(weight):
        raise ConfigError(f"{where}.weight must be a number, got {weight!r}")
    channels = t.get("channels")
    if channels is not None and not _is_strings(channels):
        raise ConfigError(f"{where}.channels must be a list of channel names")
    scale = t.get("scale")
    if scale is not None and not isinstance(scale, dict):
        raise ConfigError(f"{where}.scale must be a table: channel = scale")
    name = t.get("name")
    if name is not None and not isinstance(name, str):
        raise ConfigError(f"{where}.name must be a string")
    missing = t.get("missing", "ignore")
    if not isinstance(missing, str):
        raise ConfigError(f'{where}.missing must be "ignore" or "error", got {missing!r}')
    offset = t.get("offset", False)
    if not (isinstance(offset, bool) or isinstance(offset, list)):
        raise ConfigError(f"{where}.offset must be true, false or [lower, upper] (s)")
    bias = t.get("bias", [])
    if not _is_strings(bias):
        raise ConfigError(f"{where}.bias must be a list of channel names")
    return Reference(
        config=None if config is None else base / config,
        data=base / t["data"],
        weight=float(weight),
        name=name,
        channels=channels,
        scales=scale,
        missing=missing,
        offset=offset,
        bias=bias,
    )


def _inf(v):
    """The string ``"inf"`` (an unbounded upper bound) as ``math.inf``; TOML's own ``inf``
    passes as it is."""
    if isinstance(v, str) and v.strip().lower() in ("inf", "+inf", "infinity"):
        return math.inf
    return v
