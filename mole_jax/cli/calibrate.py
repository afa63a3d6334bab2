"""``mole-jax calibrate STUDY.toml [--out DIR] [--force] [--quiet]``: fit parameters to
reference trajectories."""

import argparse
import json
import pathlib
import sys
import threading
import time

from .._progress import AbstractProgressMeter, QuietProgressMeter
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

The fit and its statistics are written before the profile likelihoods run (fit.json at
once, the figures and fit.html while the profiles run), then again with them: a run
stopped during the profiles keeps the fit (fit.json's profiles_pending names the profiles
it lacks).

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
#: The meter of the figures' thread: its time is said in one line when it ends.
_QUIET = QuietProgressMeter()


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
    from .._calibrate import calibrate, load_study
    from .._errors import ConfigError

    started = time.perf_counter()
    output = resolve_output(args, "calibrate")
    study = load_study(args.study)
    if args.posterior:
        from .._calibrate._posterior import require_packages

        require_packages()  # before any work
    timed = _TimedMeter(output.meter)
    meter = False if args.quiet else timed
    # The figures of the fit, once written before the profiles (they stay in --out).
    drawn: list[str] = []
    background = _Background()

    def fit_first(result) -> None:
        # The fit and its statistics, written before the profiles: a run stopped during
        # them keeps these files, and the final write replaces them. fit.json at once,
        # then the figures and fit.html in a thread while the profiles run (matplotlib
        # holds the interpreter while it draws; the profiles' solves run outside it).
        _write(args, output, timed, drawn, result, figures=False)
        timed.message(
            f"the fit is written to {output.path}/fit.json; its figures and fit.html are "
            f"drawn while the profiles of {', '.join(result.profiles_pending)} run, then "
            "those files are rewritten with them"
        )
        background.start(lambda: _write(args, output, _TimedMeter(_QUIET), [], result), timed)

    try:  # calibrate validates everything (data files, keys, bounds) before compiling
        result = calibrate(study.references, progress=meter, on_fit=fit_first, **study.options)
    except ConfigError as e:
        raise ConfigError(f"{args.study}: {e}") from None
    finally:
        written_first = background.join(timed)
    failed = {}
    if written_first is not None:
        errors, files, _ = written_first
        if "plots" not in errors:
            drawn.extend(files)
    elif background.reason is not None:
        failed["on_fit"] = background.reason
    # From here on the fit is written whatever fails: each step after it is isolated.
    posterior = None
    if args.posterior:
        posterior = _isolated(failed, "posterior", lambda: _posterior(study, result, meter))
    errors, files, page = _write(args, output, timed, drawn, result, posterior, failed)
    total = time.perf_counter() - started
    timed.message(
        f"{total:.1f} s in all: {timed.spent:.1f} s in the {timed.phases} phases above, "
        f"{max(total - timed.spent, 0.0):.1f} s outside them (loading the study, preparing "
        "the references, the summary)"
    )
    written = ["fit.json", *(["fit.html"] if page is not None else []), *files]
    print(f"wrote {output.path}/ ({', '.join(written)})")
    _print_result(result)
    if posterior is not None:
        _print_posterior(posterior)
    for name, reason in errors.items():
        print(
            f"warning: {name} failed: {reason}; the rest is written (fit.json: "
            f"analysis_errors; exit status {PARTIAL})",
            file=sys.stderr,
        )
    return PARTIAL if errors else 0


def _write(
    args, output, timed, drawn, result, posterior=None, failed=None, figures=True
) -> tuple[dict, list, str | None]:
    """fit.json, the plots and fit.html of ``result`` into --out (each file replaced in
    one step), with the analyses ``failed`` before; returns the analysis errors, the files
    and the page. ``figures=False``: fit.json alone. ``drawn``: the fit's figures written
    before the profiles (only ``profiles.png`` is drawn again)."""
    from .._calibrate import plot_fit
    from .._calibrate._report import report_document, write_report
    from .._version import __version__

    errors = {**result.analysis_errors, **(failed or {})}
    with output.stage(announce=False) as stage:
        doc = result.to_json()
        doc["study"] = str(args.study)
        doc["mole_jax_version"] = __version__
        if not figures:
            doc["analysis_errors"] = errors
            (stage / "fit.json").write_text(json.dumps(doc, indent=2, allow_nan=False) + "\n")
            return errors, [], None
        with timed.phase("plots" if not drawn else "profiles.png"):
            files = _isolated(
                errors, "plots", lambda: drawn + plot_fit(result, stage, fit=not drawn)
            )
        if files is None:  # those written before the failure
            files = drawn + sorted(p.name for p in stage.glob("*.png"))
        if posterior is not None:
            with timed.phase("posterior.nc and posterior_corner.png"):
                files += _write_posterior_files(posterior, result, stage, doc, errors)
        with timed.phase(f"report and fit.json, into {output.path}"):
            doc["analysis_errors"] = errors
            pngs = [f for f in files if f.endswith(".png")]
            page = _isolated(
                errors, "report", lambda: write_report(report_document(doc, result), pngs)
            )
            doc["analysis_errors"] = errors  # with the report's, if it failed
            (stage / "fit.json").write_text(json.dumps(doc, indent=2, allow_nan=False) + "\n")
            if page is not None:
                (stage / "fit.html").write_text(page)
    return errors, files, page


def _write_posterior_files(posterior, result, stage, doc, errors) -> list[str]:
    """posterior.nc (its summary into ``doc``) and the corner plot, each isolated."""
    files = []
    summary = _isolated(errors, "posterior", lambda: _write_posterior(posterior, stage))
    if summary is not None:
        doc["posterior"] = summary
        files.append("posterior.nc")
    corner = _isolated(
        errors,
        "posterior plot",
        lambda: posterior.corner_plot(
            stage / "posterior_corner.png", covariance=_covariance(result)
        ),
    )
    if corner is not None:
        files.append("posterior_corner.png")
    return files


def _print_result(result) -> None:
    """The fitted values, the loss, sensor terms, multi-start, profiles and warnings."""
    from .._calibrate import CHI2_95

    width = max(len(n) for n in result.names)
    for name, value, err in zip(result.names, result.values, result.errors, strict=True):
        rel = f" ({err / abs(value):.2%})" if value else ""
        e = "undetermined" if err is None else f"+- {err:.3g}{rel}"
        print(f"  {name:<{width}} = {value:.6g} {e}")
    status = "converged" if result.converged else "NOT converged"
    # The fit's loss L is the weighted mean square of the scaled residuals; the profiles
    # (on the meter above) report the noise model's chi2, a sum on another scale.
    print(
        f"  loss L {result.loss_initial:.4g} -> {result.loss_final:.4g} (weighted mean square "
        f"of scaled residuals) in {result.steps} steps ({status}: {result.stop_reason}); "
        f"{result.wall_time_s:.1f} s wall"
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
        print(
            f"  {ms['starts']} starts: {ms['reached_best']} reached the best optimum; "
            f"{len(ms['optima'])} distinct optima; {ms['failed']} failed"
        )
    for pr in result.profiles:
        lo, hi = ("open" if v is None else f"{v:.4g}" for v in pr["interval_95"])
        print(
            f"  profile {pr['parameter']}: 95 % interval [{lo}, {hi}] "
            f"(chi2 - chi2_min <= {CHI2_95:.2f})"
        )
    for w in result.warnings:
        print(f"  warning: {w}")


def _print_posterior(posterior) -> None:
    s = posterior.summary()
    print(f"  posterior: {s['divergences']} divergences, {s['wall_time_s']['total']:.1f} s")
    for name, q in s["parameters"].items():
        rhat = "n/a" if q["rhat"] is None else f"{q['rhat']:.3f}"
        ess = "n/a" if q["ess_bulk"] is None else f"{q['ess_bulk']:.0f}"
        print(f"    {name}: mean {q['mean']:.6g}, sd {q['sd']:.3g}, R-hat {rhat}, bulk ESS {ess}")
    for w in s["warnings"]:
        print(f"  posterior warning: {w}")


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


class _Background:
    """The fit's figures and ``fit.html``, written in a thread while the profiles run
    (`start`); `join` waits for them and returns what ``_write`` returned, or None with
    ``reason`` set if it raised. Its time is said on the meter as its own line, outside
    the phases that add up to the command's time (it overlaps the profiles)."""

    def __init__(self):
        self.thread, self.value, self.reason = None, None, None

    def start(self, fn, timed: "_TimedMeter") -> None:
        def work():
            began = time.perf_counter()
            try:
                self.value = fn()
            except Exception as e:  # noqa: BLE001 (reported by join's caller, not fatal)
                from .._calibrate._calibrate import failure_reason

                self.reason = failure_reason(e)
                return
            timed.message(
                f"the fit's figures and fit.html are written ({time.perf_counter() - began:.1f} s, "
                "while the profiles ran)"
            )

        # Not a daemon: a run interrupted during the profiles still finishes these files.
        self.thread = threading.Thread(target=work, name="mole_jax-fit-figures")
        self.thread.start()

    def join(self, timed: "_TimedMeter"):
        """Wait for the thread; a wait is a phase of its own on ``timed`` (the profiles
        ended before the drawing did)."""
        if self.thread is not None and self.thread.is_alive():
            with timed.phase("waiting for the fit's figures and fit.html"):
                self.thread.join()
        elif self.thread is not None:
            self.thread.join()
        return self.value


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


#: The study options that shape the posterior's problem (its likelihood is Gaussian
#: whatever the fit's loss, so ``robust`` is not among them).
_PROBLEM_OPTIONS = ("transform", "bounds", "frozen", "checkpoints")


def _posterior(study, result, meter):
    """NUTS (the study's `NUTS` options) from the fitted values, on the fit's problem
    (same parameters, bounds, transforms)."""
    from .._calibrate import build_problem
    from .._calibrate._posterior import sample_posterior

    options = {k: v for k, v in study.options.items() if k in _PROBLEM_OPTIONS}
    problem = build_problem(study.references, study.options["parameters"], **options)
    return sample_posterior(problem, result.values, study.posterior, progress=meter)


def _covariance(result):
    """The Gauss-Newton covariance in natural units, or None where an error is missing."""
    import numpy as np

    if any(e is None for e in result.errors):
        return None
    errors = np.asarray(result.errors, dtype=float)
    corr = np.nan_to_num(np.asarray(result.correlation, dtype=float))
    return np.outer(errors, errors) * corr
