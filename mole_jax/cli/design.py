"""``mole-jax design STUDY.toml [--out DIR] [--force] [--quiet]``: constrained design
optimisation through the solver's derivatives."""

import argparse
import pathlib
import sys

from ._output import add_output_arguments, resolve_output

#: Exit status of a design that did not converge (its files are written).
NOT_CONVERGED = 6

_HELP = """\
Find the design values (robot, gains, plan, drive: any numeric key that builds the
model) that minimise or maximise a run metric under constraints on other metrics, by
SLSQP on the solver's forward-mode derivatives, in one or several scenarios at once.

STUDY.toml is a run configuration (inline, or base = "run.toml" relative to the study)
plus:

  [design]
  minimize = "work"                  # or maximize = ...; a metric of summary.json, or
                                     # "duration" (s)
  aggregate = "mean"                 # over scenarios: "mean" | "max" (the worst case)
  starts = 1                         # N > 1: also N - 1 random starts within the bounds
  seed = 0
  lockstep = false                   # true: the starts as one batch (one more compile)
  num_save = 201                     # saved times per run (default: the configuration's)
  max_iterations = 100               # SLSQP iterations per start and temperature
  tolerance = 1e-8                   # SLSQP's tolerance on the scaled objective
  temperature = [1e-3, 1e-4]         # smooth-maximum temperatures, relative to a bound
  [design.variables]                 # start: the configuration's value
  "robot.lateral_arm" = [0.1, 0.9]   # [lo, hi] in the key's unit
  "control.kp" = [100.0, 1e5]        # a list key: every component; "control.kp[1]": one
  "plan.speed" = { min = 0.001, max = 0.01, scale = "log" }
  [[design.constraint]]
  metric = "max_error"               # m
  max = 0.01
  [design.scenarios]                 # optional: every constraint in every scenario
  "soil.k1" = [5.0, 10.0, 20.0]
  mode = "grid"                      # "grid" | "zip"

Maxima (max_error, max_F_over_P, max_Rc_over_R, ...) are optimised through a smooth
log-sum-exp surrogate, never below the maximum, made sharper at each temperature; the
reported values are the exact metrics. docs/design.md explains the method and when to
trust a result.

Writes into --out: design.json (converged or not, variables and whether each sits at a
bound, constraints with their values, activity and prices d(objective*)/d(bound), the
optimum's sensitivities to the other keys, every start), design.html, design.png (start
against optimum per scenario: trajectory, |F/P|, Rc/R, thrust), convergence.png and
history.csv. Exit status 0 converged, 6 not converged (the result is still written),
2 bad input (or a start that cannot be solved), 3 solver failure.
"""


def add_parser(sub) -> None:
    p = sub.add_parser(
        "design",
        help="optimise a design under constraints (SLSQP through the solver's derivatives)",
        description=_HELP,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("study", type=pathlib.Path, metavar="STUDY.toml", help="design study file")
    p.add_argument(
        "--pareto",
        metavar="METRIC",
        help="trace the front of the objective against METRIC by epsilon constraints "
        "(writes pareto.csv and pareto.png instead of the design files)",
    )
    p.add_argument(
        "--points",
        type=int,
        default=16,
        metavar="N",
        help="points of the --pareto front, its ends included (default 16)",
    )
    add_output_arguments(p)
    p.set_defaults(func=run)


def run(args) -> int:
    from .._design import design, load_design
    from .._design._files import write_design

    output = resolve_output(args, "design")
    study = load_design(args.study)
    for w in study.warnings:
        print(f"warning: {w}", file=sys.stderr)
    if args.pareto is not None:
        return _pareto(args, study, output)
    result = design(study, progress=output.meter)
    with output.stage() as stage:
        doc = write_design(result, stage)
    print(
        f"wrote {output.path}/ (design.json, design.html, design.png, convergence.png, history.csv)"
    )
    o = doc["objective"]
    print(
        f"  {'converged' if doc['converged'] else 'NOT converged'}: {o['metric']} "
        f"{o['start']:.6g} -> {o['optimum']:.6g} {o['unit']}"
    )
    for v in doc["variables"]:
        at = f" (at its {v['at_bound']} bound)" if v["at_bound"] else ""
        print(f"  {v['name']} = {v['optimum']:.6g} {v['unit']}{at}")
    for c in doc["constraints"]:
        state = "active" if c["active"] else "inactive"
        print(
            f"  {c['metric']}: {', '.join(f'{x:.5g}' for x in c['values'])} ({state}, "
            f"price {c['price']:.4g} {c['price_unit']})"
        )
    for name, why in doc.get("output_errors", {}).items():
        print(f"warning: {name} not written: {why}", file=sys.stderr)
    if not doc["converged"]:
        print(f"mole-jax design: {doc['status']}", file=sys.stderr)
        return NOT_CONVERGED
    return 0


def _pareto(args, study, output) -> int:
    from .._design import DesignError
    from .._design._pareto import ParetoArgumentError, pareto, write_pareto

    try:
        result = pareto(study, args.pareto, args.points, progress=output.meter)
    except ParetoArgumentError as e:  # in the command line's terms: the option given
        flag = {"metric": "--pareto", "points": "--points"}[e.argument]
        raise DesignError(f"{flag} {e.value}: {e.detail}") from None
    with output.stage() as stage:
        errors = write_pareto(result, stage)
    print(f"wrote {output.path}/ (pareto.csv, pareto.png)")
    n_ok = int(result.feasible.sum())
    print(
        f"  {len(result.eps)} points ({n_ok} feasible): {args.pareto} "
        f"{result.second.min():.5g} to {result.second.max():.5g}, {study.objective} "
        f"{result.objective.min():.5g} to {result.objective.max():.5g}; "
        f"{result.wall_s:.1f} s"
    )
    for name, why in errors.items():
        print(f"warning: {name} not written: {why}", file=sys.stderr)
    return 0
