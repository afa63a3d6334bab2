"""Calibration study files (``mole-jax calibrate STUDY.toml``): `load_study` parses and
checks one into a `Study`, so that ``calibrate(study.references, **study.options)`` runs
it.

A study has a ``[fit]`` table (``parameters`` and `calibrate`'s options), one or more
``[[reference]]`` tables (``config``, ``data``, ``weight``, ``name``, ``channels``,
``scale``, ``missing``, ``offset``, ``bias``; paths relative to the study file) and an
optional ``[posterior]`` table (`_posterior.POSTERIOR_OPTIONS`, used with
``--posterior``). Every error is a one-line `ConfigError`
naming the file and the key.
"""

import dataclasses
import math
import pathlib

from .._config import read_toml
from .._errors import ConfigError, check_known
from ._checks import is_number
from ._posterior import check_posterior_options
from ._references import Reference

_FIT_KEYS = ("parameters", "optimizer", "steps", "learning_rate", "schedule", "loss",
             "robust_scale", "robust", "outlier_threshold", "transform", "frozen", "bounds",
             "starts", "start_spread", "seed", "profile", "profile_points", "profile_range",
             "ftol", "gtol", "patience", "checkpoints")  # fmt: skip
_REF_KEYS = ("config", "data", "weight", "name", "channels", "scale", "missing", "offset",
             "bias")  # fmt: skip
_INTEGERS = ("steps", "patience", "checkpoints", "starts", "seed", "profile_points")
_NUMBERS = ("learning_rate", "robust_scale", "ftol", "gtol", "outlier_threshold",
            "start_spread", "profile_range")  # fmt: skip
_STRINGS = ("optimizer", "schedule", "loss")


@dataclasses.dataclass(frozen=True)
class Study:
    """A parsed study: its file, its references (paths resolved against the file's
    folder) and the keyword arguments of `calibrate` (``parameters``, ``optimizer``,
    ``steps``, ...; only those the file gives)."""

    path: pathlib.Path
    references: list[Reference]
    options: dict
    posterior: dict = dataclasses.field(default_factory=dict)  # checked, defaults filled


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
        posterior = check_posterior_options(table)
        tables = raw.get("reference")
        if not isinstance(tables, list) or not tables:
            raise ConfigError("needs at least one [[reference]] table (config, data)")
        refs = [_reference(t, f"reference[{i}]", path.parent) for i, t in enumerate(tables)]
    except ConfigError as e:
        raise ConfigError(f"{path}: {e}") from None
    return Study(path=path, references=refs, options=options, posterior=posterior)


def _is_strings(value) -> bool:
    return isinstance(value, list) and all(isinstance(k, str) for k in value)


def _fit_options(fit) -> dict:
    """The ``[fit]`` table as `calibrate`'s keyword arguments, type-checked (the values
    themselves are checked by `calibrate`)."""
    if not isinstance(fit, dict):
        raise ConfigError("needs a [fit] table with parameters = [...]")
    check_known(fit, _FIT_KEYS, prefix="fit.")
    params = fit.get("parameters")
    if not _is_strings(params) or not params:
        raise ConfigError("fit.parameters must be a non-empty list of dotted keys (strings)")
    options = {"parameters": params} | {k: fit[k] for k in _FIT_KEYS[1:] if k in fit}
    if "bounds" in options:
        if not isinstance(options["bounds"], dict):
            raise ConfigError("fit.bounds must be a table: key = [lower, upper]")
        options["bounds"] = {k: [_inf(v) for v in pair] if isinstance(pair, list) else pair
                             for k, pair in options["bounds"].items()}  # fmt: skip
    if "frozen" in options and not _is_strings(options["frozen"]):
        raise ConfigError("fit.frozen must be a list of dotted keys")
    for key in _INTEGERS:
        v = options.get(key)
        if v is not None and (isinstance(v, bool) or not isinstance(v, int)):
            raise ConfigError(f"fit.{key} must be an integer, got {v!r}")
    for key in _NUMBERS:
        v = options.get(key)
        if v is not None and not is_number(v):
            raise ConfigError(f"fit.{key} must be a number, got {v!r}")
    for key in _STRINGS:
        v = options.get(key)
        if v is not None and not isinstance(v, str):
            raise ConfigError(f"fit.{key} must be a string, got {v!r}")
    if "transform" in options and not isinstance(options["transform"], str | dict):
        raise ConfigError("fit.transform must be a string or a table by key")
    if "robust" in options and not isinstance(options["robust"], bool):
        raise ConfigError(f"fit.robust must be true or false, got {options['robust']!r}")
    prof = options.get("profile")
    if prof is not None and not (isinstance(prof, str) or _is_strings(prof)):
        raise ConfigError('fit.profile must be "poor", "all", "none" or a list of keys')
    return options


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
    return Reference(config=None if config is None else base / config, data=base / t["data"],
                     weight=float(weight), name=name, channels=channels, scales=scale,
                     missing=missing, offset=offset, bias=bias)  # fmt: skip


def _inf(v):
    """The string ``"inf"`` (an unbounded upper bound) as ``math.inf``; TOML's own ``inf``
    passes as it is."""
    if isinstance(v, str) and v.strip().lower() in ("inf", "+inf", "infinity"):
        return math.inf
    return v
