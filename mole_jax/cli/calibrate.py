"""``mole-jax calibrate STUDY.toml [--out DIR] [--force] [--quiet]``: fit parameters to
reference trajectories."""

import argparse
import json
import pathlib
import sys
import time

from .._progress import AbstractProgressMeter
from ._output import add_output_arguments, resolve_output

_HELP = """\
Fit run-configuration parameters (damping, PD gains, soil stiffness, density, ...) to
one or more reference trajectories by optimisation through the solver's derivatives
(Levenberg-Marquardt by default; Adam or L-BFGS on request), and report how well the
data determine them.

STUDY.toml:

  [fit]
  parameters = ["damping.cx", "control.kp", "control.kd[0]"]  # dotted keys; a list key
                                      # fits every component, "control.kp[1]" one
  optimizer = "lm"                    # "lm" (default: Levenberg-Marquardt) | "adam" | "lbfgs"
  steps = 500                         # step budget (0: only evaluate the start)
  learning_rate = 0.05                # adam: in log-parameter units; lbfgs: first trial step
  schedule = "cosine"                 # adam: "cosine" | "exponential" | "constant"
  loss = "l2"                         # "l2" | "huber" | "cauchy"
  robust_scale = 0.1                  # huber/cauchy delta, in channel scales
  robust = false                      # true: Huber loss, delta from the residuals' MAD
  outlier_threshold = 5.0             # report samples beyond this many robust sd
  transform = "log"                   # "log" | "softplus", or a table by key
  frozen = ["control.kp[2]"]          # held at their configured value
  starts = 1                          # N > 1: fit from N starting points at once
  start_spread = 10.0                 # unbounded parameters start within this factor
  seed = 0                            # of the random starting points
  profile = "poor"                    # profile likelihoods: "poor" | "all" | "none" | [keys]
  profile_points = 9                  # grid values per profile
  profile_range = 30.0                # profile grids stay within this factor of the fit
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
  missing = "ignore"                  # empty cells/NaN: "ignore" (left out) | "error"
  offset = true                       # fit the log's time offset (s; or [lower, upper])
  bias = ["P"]                        # fit these channels' constant biases

  [posterior]                         # with --posterior (needs mole_jax[posterior])
  chains = 4
  warmup = 200
  draws = 400
  seed = 0
  noise = { observed = { x = 1e-3 } } # per reference and channel (default: estimated)
  target_accept = 0.8
  max_tree_depth = 8

Writes into --out: fit.json (fitted values, standard errors, correlation, losses,
per-channel RMS before/after, loss history, warnings about parameters the data cannot
determine, outliers, left-out samples, multi-start optima, profile likelihoods),
fit.html (the report to read), fit_<reference>.png (fit against reference per channel,
before and after, residuals with outliers circled), profiles.png and loss_history.png;
with --posterior also posterior.nc (ArviZ InferenceData: NUTS draws, R-hat, ESS,
divergences) and posterior_corner.png, and the posterior's summary in fit.json.

Once the fit exists it is always written. An analysis of it that fails (statistics,
outliers, multi-start bookkeeping, a profile, the sensor report, the plots, the
posterior, the report) is left out: fit.json's analysis_errors names it with the reason,
a "warning: ..." line on stderr says so, and everything else is written.

Exit status: 0 all written; 2 bad input (nothing written); 3 the run fails at the
starting values (nothing written); 4 partial: the fit and the other results are written
but an analysis failed (fit.json: analysis_errors).
"""

#: The exit status of a run that wrote the fit but not every analysis of it.
PARTIAL = 4


def add_parser(sub) -> None:
    p = sub.add_parser(
        "calibrate",
        help="fit damping, gains and soil parameters to reference trajectories",
        description=_HELP,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("study", type=pathlib.Path, metavar="STUDY.toml", help="calibration study")
    p.add_argument(
        "--posterior",
        action="store_true",
        help="after the fit, sample the posterior by NUTS (the [posterior] table's options; "
        "needs pip install 'mole_jax[posterior]'); writes posterior.nc",
    )
    add_output_arguments(p)
    p.set_defaults(func=run)


def run(args) -> int:
    from .. import __version__
    from .._calibrate import calibrate, load_study, plot_fit
    from .._calibrate._report import report_document, write_report
    from .._errors import ConfigError

    started = time.perf_counter()
    output = resolve_output(args, "calibrate")
    study = load_study(args.study)
    if args.posterior:
        from .._calibrate._posterior import require_packages

        require_packages()  # before any work
    timed = _TimedMeter(output.meter)
    meter = False if args.quiet else timed
    try:  # calibrate validates everything (data files, keys, bounds) before compiling
        result = calibrate(study.references, progress=meter, **study.options)
    except ConfigError as e:
        raise type(e)(f"{args.study}: {e}") from None
    # From here on the fit is written whatever fails: each step after it is isolated.
    errors = dict(result.analysis_errors)
    posterior = None
    if args.posterior:
        posterior = _isolated(errors, "posterior", lambda: _posterior(study, result, meter))
    with output.stage(announce=False) as stage:
        doc = result.to_json()
        doc["study"] = str(args.study)
        doc["mole_jax_version"] = __version__
        with timed.phase("plots"):
            files = _isolated(errors, "plots", lambda: plot_fit(result, stage))
        if files is None:  # those written before the failure
            files = sorted(p.name for p in stage.glob("*.png"))
        if posterior is not None:
            with timed.phase("posterior.nc and posterior_corner.png"):
                summary = _isolated(errors, "posterior",
                                    lambda: _write_posterior(posterior, stage))  # fmt: skip
                if summary is not None:
                    doc["posterior"] = summary
                    files.append("posterior.nc")
                corner = _isolated(errors, "posterior plot", lambda: posterior.corner_plot(
                    stage / "posterior_corner.png", covariance=_covariance(result)))  # fmt: skip
                if corner is not None:
                    files.append("posterior_corner.png")
        with timed.phase(f"report and fit.json, into {output.path}"):
            doc["analysis_errors"] = errors
            pngs = [f for f in files if f.endswith(".png")]
            page = _isolated(errors, "report",
                             lambda: write_report(report_document(doc, result), pngs))  # fmt: skip
            doc["analysis_errors"] = errors  # with the report's, if it failed
            (stage / "fit.json").write_text(json.dumps(doc, indent=2, allow_nan=False) + "\n")
            if page is not None:
                (stage / "fit.html").write_text(page)
    total = time.perf_counter() - started
    timed.message(f"{total:.1f} s in all: {timed.spent:.1f} s in the {timed.phases} phases "
                  f"above, {max(total - timed.spent, 0.0):.1f} s outside them (loading the "
                  "study, preparing the references, the summary)")  # fmt: skip

    written = ["fit.json", *(["fit.html"] if page is not None else []), *files]
    print(f"wrote {output.path}/ ({', '.join(written)})")
    width = max(len(n) for n in result.names)
    for name, value, err in zip(result.names, result.values, result.errors, strict=True):
        rel = f" ({err / abs(value):.2%})" if value else ""
        e = "undetermined" if err is None else f"+- {err:.3g}{rel}"
        print(f"  {name:<{width}} = {value:.6g} {e}")
    status = "converged" if result.converged else "NOT converged"
    print(
        f"  loss {result.loss_initial:.4g} -> {result.loss_final:.4g} in {result.steps} steps "
        f"({status}: {result.stop_reason}); {result.wall_time_s:.1f} s wall"
    )
    for ref, items in result.sensor.items():
        for what, item in [("offset", items.get("offset")), *items.get("bias", {}).items()]:
            if item is None:
                continue
            label = "time offset" if what == "offset" else f"bias of {what}"
            e = "undetermined" if item["std_error"] is None else f"+- {item['std_error']:.3g}"
            print(f"  {ref}: {label} = {item['value']:.6g} {e} {item['unit']}")
    if result.multistart:
        ms = result.multistart
        print(f"  {ms['starts']} starts: {ms['reached_best']} reached the best optimum; "
              f"{len(ms['optima'])} distinct optima; {ms['failed']} failed")  # fmt: skip
    for pr in result.profiles:
        lo, hi = ("open" if v is None else f"{v:.4g}" for v in pr["interval_95"])
        print(f"  profile {pr['parameter']}: 95 % interval [{lo}, {hi}]")
    for w in result.warnings:
        print(f"  warning: {w}")
    if posterior is not None:
        s = posterior.summary()
        wall = s["wall_time_s"]["total"]
        print(f"  posterior: {s['divergences']} divergences, {wall:.1f} s")
        for name, q in s["parameters"].items():
            rhat = "n/a" if q["rhat"] is None else f"{q['rhat']:.3f}"
            ess = "n/a" if q["ess_bulk"] is None else f"{q['ess_bulk']:.0f}"
            print(f"    {name}: mean {q['mean']:.6g}, sd {q['sd']:.3g}, R-hat {rhat}, "
                  f"bulk ESS {ess}")  # fmt: skip
        for w in s["warnings"]:
            print(f"  posterior warning: {w}")
    for name, reason in errors.items():
        print(f"warning: {name} failed: {reason}; the rest is written (fit.json: "
              f"analysis_errors; exit status {PARTIAL})", file=sys.stderr)  # fmt: skip
    return PARTIAL if errors else 0


class _TimedMeter(AbstractProgressMeter):
    """``meter``, adding up the time of the tasks it reports (``spent``, over
    ``phases``): the closing line says how much of the command they account for."""

    def __init__(self, meter: AbstractProgressMeter):
        self.meter, self.spent, self.phases, self._start = meter, 0.0, 0, None

    def init(self, label, total=None, unit=""):
        self._start = time.perf_counter()
        self.meter.init(label, total, unit)

    def step(self, done, info=""):
        self.meter.step(done, info)

    def close(self, info=""):
        if self._start is not None:
            self.spent += time.perf_counter() - self._start
            self.phases += 1
            self._start = None
        self.meter.close(info)

    def message(self, text):
        self.meter.message(text)


def _isolated(errors: dict, name: str, fn):
    """``fn()``, or None with ``errors[name]`` set to the reason if it raises."""
    from .._calibrate._calibrate import failure_reason

    try:
        return fn()
    except Exception as e:  # noqa: BLE001 (any failure after the fit is reported, not fatal)
        errors[name] = failure_reason(e)
        return None


def _write_posterior(posterior, stage: pathlib.Path) -> dict:
    """``posterior.nc`` in ``stage``; returns the summary for ``fit.json``."""
    summary = posterior.summary()
    posterior.write(stage / "posterior.nc")
    return summary


_PROBLEM_OPTIONS = ("loss", "robust_scale", "transform", "bounds", "frozen", "checkpoints")


def _posterior(study, result, meter):
    """NUTS from the fitted values, on the fit's problem (same parameters, bounds,
    transforms)."""
    from .._calibrate import build_problem
    from .._calibrate._posterior import sample_posterior

    options = {k: v for k, v in study.options.items() if k in _PROBLEM_OPTIONS}
    problem = build_problem(study.references, study.options["parameters"], **options)
    return sample_posterior(problem, result.values, **study.posterior, progress=meter)


def _covariance(result):
    """The Gauss-Newton covariance in natural units, or None where an error is missing."""
    import numpy as np

    if any(e is None for e in result.errors):
        return None
    errors = np.asarray(result.errors, dtype=float)
    corr = np.nan_to_num(np.asarray(result.correlation, dtype=float))
    return np.outer(errors, errors) * corr
