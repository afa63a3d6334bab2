"""``mole-jax calibrate STUDY.toml [--out DIR]``: fit parameters to reference trajectories."""

import argparse
import json
import math
import pathlib

_HELP = """\
Fit run-configuration parameters (damping, PD gains, soil stiffness, density, ...) to
one or more reference trajectories by gradient descent through the solver, and report
how well the data determine them.

STUDY.toml:

  [fit]
  parameters = ["damping.cx", "control.kp", "control.kd[0]"]  # dotted keys; a list key
                                      # fits every component, "control.kp[1]" one
  optimizer = "adam"                  # "adam" (default) | "lbfgs"
  steps = 500                         # step budget (0: only evaluate the start)
  learning_rate = 0.05                # adam: in log-parameter units; lbfgs: first trial step
  schedule = "cosine"                 # adam: "cosine" | "exponential" | "constant"
  loss = "l2"                         # "l2" | "huber" | "cauchy"
  robust_scale = 0.1                  # huber/cauchy delta, in channel scales
  transform = "log"                   # "log" | "softplus", or a table by key
  frozen = ["control.kp[2]"]          # held at their configured value
  ftol = 1e-8                         # relative loss change (patience steps in a row)
  gtol = 1e-6                         # max |dL/du| < gtol * L
  patience = 5
  checkpoints = 1024                  # RecursiveCheckpointAdjoint checkpoints (default: diffrax's)
  [fit.bounds]
  "control.kp" = [100.0, 1e5]         # natural units; upper may be "inf"

  [[reference]]
  config = "run.toml"                 # run configuration, relative to the study file; its
                                      # values are the starting guesses
  data = "observed.csv"               # column t (s) plus any of x, y, theta, P, F, M (SI)
  weight = 1.0
  channels = ["x", "P"]               # optional: use only these columns
  scale = { x = 0.01 }                # optional: channel scales (default: the channel's std)

Writes into --out: fit.json (fitted values, standard errors, correlation, losses,
per-channel RMS before/after, loss history, warnings about parameters the data cannot
determine), fit_<reference>.png (fit against reference per channel, before and after)
and loss_history.png.
"""

_FIT_KEYS = ("parameters", "optimizer", "steps", "learning_rate", "schedule", "loss",
             "robust_scale", "transform", "frozen", "bounds", "ftol", "gtol", "patience",
             "checkpoints")  # fmt: skip
_REF_KEYS = ("config", "data", "weight", "name", "channels", "scale")


def add_parser(sub) -> None:
    p = sub.add_parser(
        "calibrate",
        help="fit damping, gains and soil parameters to reference trajectories",
        description=_HELP,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("study", type=pathlib.Path, metavar="STUDY.toml", help="calibration study")
    p.add_argument("--out", type=pathlib.Path, metavar="DIR",
                   help="output folder (default: a new folder under ./mole-out/)")  # fmt: skip
    p.add_argument("--quiet", action="store_true", help="no progress output")
    p.set_defaults(func=run)


def load_study(path: pathlib.Path) -> tuple[list, dict]:
    """Parse and validate a study file: ``(references, keyword arguments of calibrate)``.
    Every error is a `ConfigError` naming the file and the key."""
    from ._calibrate import Reference
    from ._config import ConfigError, _unknown, read_toml

    raw = read_toml(path)
    label = str(path)
    base = path.parent
    try:
        _unknown(raw, ("fit", "reference"))
        fit = raw.get("fit")
        if not isinstance(fit, dict):
            raise ConfigError("needs a [fit] table with parameters = [...]")
        _unknown(fit, _FIT_KEYS, prefix="fit.")
        params = fit.get("parameters")
        if (
            not isinstance(params, list)
            or not params
            or not all(isinstance(k, str) for k in params)
        ):
            raise ConfigError("fit.parameters must be a non-empty list of dotted keys (strings)")
        kwargs = {"parameters": params}
        for key in _FIT_KEYS[1:]:
            if key in fit:
                kwargs[key] = fit[key]
        if "bounds" in kwargs:
            b = kwargs["bounds"]
            if not isinstance(b, dict):
                raise ConfigError("fit.bounds must be a table: key = [lower, upper]")
            kwargs["bounds"] = {k: [_inf(v) for v in pair] if isinstance(pair, list) else pair
                                for k, pair in b.items()}  # fmt: skip
        if "frozen" in kwargs and not (
            isinstance(kwargs["frozen"], list) and all(isinstance(k, str) for k in kwargs["frozen"])
        ):
            raise ConfigError("fit.frozen must be a list of dotted keys")
        for key, kind in (("steps", int), ("patience", int), ("checkpoints", int)):
            v = kwargs.get(key)
            if v is not None and (isinstance(v, bool) or not isinstance(v, kind)):
                raise ConfigError(f"fit.{key} must be an integer, got {v!r}")
        for key in ("learning_rate", "robust_scale", "ftol", "gtol"):
            v = kwargs.get(key)
            if v is not None and (isinstance(v, bool) or not isinstance(v, int | float)):
                raise ConfigError(f"fit.{key} must be a number, got {v!r}")
        for key in ("optimizer", "schedule", "loss"):
            v = kwargs.get(key)
            if v is not None and not isinstance(v, str):
                raise ConfigError(f"fit.{key} must be a string, got {v!r}")
        if "transform" in kwargs and not isinstance(kwargs["transform"], str | dict):
            raise ConfigError("fit.transform must be a string or a table by key")

        tables = raw.get("reference")
        if not isinstance(tables, list) or not tables:
            raise ConfigError("needs at least one [[reference]] table (config, data)")
        refs = []
        for i, t in enumerate(tables):
            where = f"reference[{i}]"
            if not isinstance(t, dict):
                raise ConfigError(f"{where} must be a table")
            _unknown(t, _REF_KEYS, prefix=f"{where}.")
            if "data" not in t or not isinstance(t["data"], str):
                raise ConfigError(f"{where}.data must name a CSV file (relative to the study)")
            config = t.get("config")
            if config is not None and not isinstance(config, str):
                raise ConfigError(f"{where}.config must name a TOML file (relative to the study)")
            weight = t.get("weight", 1.0)
            if isinstance(weight, bool) or not isinstance(weight, int | float):
                raise ConfigError(f"{where}.weight must be a number, got {weight!r}")
            channels = t.get("channels")
            if channels is not None and not (
                isinstance(channels, list) and all(isinstance(c, str) for c in channels)
            ):
                raise ConfigError(f"{where}.channels must be a list of channel names")
            scale = t.get("scale")
            if scale is not None and not isinstance(scale, dict):
                raise ConfigError(f"{where}.scale must be a table: channel = scale")
            name = t.get("name")
            if name is not None and not isinstance(name, str):
                raise ConfigError(f"{where}.name must be a string")
            refs.append(
                Reference(
                    config=None if config is None else base / config,
                    data=base / t["data"],
                    weight=float(weight),
                    name=name,
                    channels=channels,
                    scales=scale,
                )
            )
    except ConfigError as e:
        raise ConfigError(f"{label}: {e}") from None
    return refs, kwargs


def _inf(v):
    if isinstance(v, str) and v.strip().lower() in ("inf", "+inf", "infinity"):
        return math.inf
    return v


def run(args) -> int:
    from ._calibrate import calibrate, plot_fit
    from ._config import ConfigError
    from ._io import atomic_dir, default_out_dir
    from ._progress import phase

    refs, kwargs = load_study(args.study)
    try:  # calibrate validates everything (data files, keys, bounds) before compiling
        result = calibrate(refs, progress=not args.quiet, **kwargs)
    except ConfigError as e:
        raise ConfigError(f"{args.study}: {e}") from None
    out = args.out or default_out_dir("calibrate")
    with phase(f"writing {out}", quiet=args.quiet), atomic_dir(out) as stage:
        doc = result.to_json()
        doc["study"] = str(args.study)
        from . import __version__

        doc["mole_jax_version"] = __version__
        (stage / "fit.json").write_text(json.dumps(doc, indent=2, allow_nan=False) + "\n")
        files = plot_fit(result, stage)
    print(f"wrote {out}/ (fit.json, {', '.join(files)})")
    width = max(len(n) for n in result.names)
    for name, value, err in zip(result.names, result.values, result.errors, strict=True):
        e = "undetermined" if err is None else f"+- {err:.3g} ({err / abs(value):.2%})"
        print(f"  {name:<{width}} = {value:.6g} {e}")
    status = "converged" if result.converged else "NOT converged"
    print(f"  loss {result.loss_initial:.4g} -> {result.loss_final:.4g} in {result.steps} steps "
          f"({status}: {result.stop_reason}); {result.wall_time_s:.1f} s wall")  # fmt: skip
    for w in result.warnings:
        print(f"  warning: {w}")
    return 0
