"""``mole-jax simulate [CONFIG.toml] [--out DIR] [--force] [--quiet]``: one run."""

import argparse
import json
import pathlib
import sys

from ._output import add_output_arguments, command_seconds, resolve_output

_HELP = """\
Simulate one run. CONFIG.toml is a run configuration (docs/configuration.md): [robot],
[soil], [damping], and either [drive] (open loop: thrust, lateral force, torque) or
[control] + [plan] (PD tracking of a dogleg plan), and [solver]. With no CONFIG it runs
the paper's Table 2 tracking case on the Moon (kick-off 2 m, R_s = 100 m, 3 deg, total
depth 10 m, 2 mm/s; about 5,000 s simulated).

Writes into --out: trajectory.csv (one row per saved time; SI units, listed in
summary.json), summary.json (resolved configuration, solver statistics, headline
figures and what each means, warnings, and the wall times: solver.wall_time_s for the
solve and its outputs, command_wall_time_s for the whole command from the process's
start, writing the files included) and trajectory.png (trajectory against plan, F/P and
Rc/R along depth). Warnings about the plan (e.g. a total depth reached within the arc)
are printed on stderr as "warning: ...".
"""


def add_parser(sub) -> None:
    p = sub.add_parser(
        "simulate",
        help="simulate one run (default: the paper's Table 2 tracking case)",
        description=_HELP,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument(
        "config",
        nargs="?",
        type=pathlib.Path,
        metavar="CONFIG.toml",
        help="run configuration (default: Table 2 tracking on the Moon)",
    )
    add_output_arguments(p)
    p.set_defaults(func=run)


def run(args) -> int:
    from .._config import load_run
    from .._run import plan_warnings, run as run_config, write_run
    from .._simulate import SimulationError

    output = resolve_output(args, "simulate")
    config = load_run(args.config)
    for w in plan_warnings(config):
        print(f"warning: {w}", file=sys.stderr)
    try:
        result = run_config(config, progress=output.meter)
    except SimulationError as e:
        raise SimulationError(f"{args.config or 'default run'}: {e}") from None
    with output.stage() as stage:
        write_run(result, stage)
        # The whole command, its files written (all but their move into --out): the
        # solver's wall time leaves out start-up and writing, most of all the plot.
        total = command_seconds()
        summary = stage / "summary.json"
        doc = json.loads(summary.read_text())
        doc["command_wall_time_s"] = total
        summary.write_text(json.dumps(doc, indent=2, allow_nan=False) + "\n")

    m = result.summary["metrics"]
    s = result.summary["solver"]
    print(f"wrote {output.path}/ (trajectory.csv, summary.json, trajectory.png)")
    line = (
        f"  final depth {m['final_x']:.4g} m, y {m['final_y']:.4g} m, "
        f"theta {m['final_theta_deg']:.4g} deg"
    )
    if m["rms_error"] is not None:
        line += f"; tracking error RMS {m['rms_error']:.3g} m, max Rc/R {m['max_Rc_over_R']:.5g}"
    print(line)
    print(
        f"  {s['num_steps']} solver steps ({s['method']}), {s['wall_time_s']:.2f} s solving; "
        f"{total:.2f} s wall in all (writing the files included)"
    )
    return 0
