"""``mole-jax simulate [CONFIG.toml] [--out DIR]``."""

import argparse
import pathlib

_HELP = """\
Simulate one run. CONFIG.toml is a run configuration (INTERFACE.md): [robot], [soil],
[damping], and either [drive] (open loop: thrust, lateral force, torque) or
[control] + [plan] (PD tracking of a dogleg plan), and [solver]. With no CONFIG it runs
the paper's Table 2 tracking case on the Moon (kick-off 2 m, R_s = 100 m, 3 deg, total
depth 10 m, 2 mm/s; about 5,000 s simulated).

Writes into --out: trajectory.csv (one row per saved time; SI units, listed in
summary.json), summary.json (resolved configuration, solver statistics, headline
figures) and trajectory.png (trajectory against plan, F/P and Rc/R along depth).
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
    p.add_argument(
        "--out",
        type=pathlib.Path,
        metavar="DIR",
        help="output folder (default: a new folder under ./mole-out/)",
    )
    p.add_argument("--quiet", action="store_true", help="no progress output")
    p.set_defaults(func=run)


def run(args) -> int:
    from ._config import load_run
    from ._io import atomic_dir, default_out_dir
    from ._progress import phase
    from ._run import run as run_config, write_run
    from ._simulate import SimulationError

    config = load_run(args.config)
    try:
        result = run_config(config, quiet=args.quiet)
    except SimulationError as e:
        raise SimulationError(f"{args.config or 'default run'}: {e}") from None
    out = args.out or default_out_dir("simulate")
    with phase(f"writing {out}", quiet=args.quiet), atomic_dir(out) as stage:
        write_run(result, stage)
    m = result.summary["metrics"]
    s = result.summary["solver"]
    print(f"wrote {out}/ (trajectory.csv, summary.json, trajectory.png)")
    line = (
        f"  final depth {m['final_x']:.4g} m, y {m['final_y']:.4g} m, "
        f"theta {m['final_theta_deg']:.4g} deg"
    )
    if m["rms_error"] is not None:
        line += f"; tracking error RMS {m['rms_error']:.3g} m, max Rc/R {m['max_Rc_over_R']:.5g}"
    print(line)
    print(f"  {s['num_steps']} solver steps ({s['method']}), {s['wall_time_s']:.2f} s wall")
    return 0
