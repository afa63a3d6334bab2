"""The ``mole-jax`` command line: one module per command, each ``add_parser`` + ``run``.

Every command that writes takes the shared output options (``--out``, ``--force``,
``--quiet``; see `_output`), checks its output folder before any work and writes it
atomically, holding a lock on it (``DIR.lock`` beside it) for the whole command. Exit
statuses:

- 0: done.
- 2: bad input, with one line ``mole-jax CMD: error: ...``; also an output folder that
  another run is writing (the line names its PID and host).
- 3: a solver failure (``simulate``, ``calibrate``); a sweep all of whose members failed.
- 4: a calibration whose fit was written but one of whose analyses failed (partial).
- 5: a sweep some of whose members failed (its files are written; stderr names them).
- 130: Ctrl-C, having written nothing (a sweep keeps its finished chunks).

``sweep --verify`` exits 1 for a store with chunks missing or corrupt. The console script
is `entry`, which exits as soon as `main` returns, without the interpreter's teardown.
"""

import argparse
import importlib
import os
import sys
import threading

#: Subcommands and the modules implementing them; each module has ``add_parser(sub)`` and
#: ``run(args) -> int``. The modules import the numerical code only inside ``run``, so
#: ``--help`` stays quick.
COMMANDS = {
    "simulate": "mole_jax.cli.simulate",
    "sweep": "mole_jax.cli.sweep",
    "calibrate": "mole_jax.cli.calibrate",
    "design": "mole_jax.cli.design",
    "figures": "mole_jax.cli.figures",
    "config": "mole_jax.cli.config",
}

_DESCRIPTION = """\
mole-jax: a differentiable simulator of a mole-type burrowing robot in layered regolith
(the 3-DOF rigid-rod model of the paper, as set out in docs/model.md; every configuration
key is in docs/configuration.md).

Units are SI (m, kg, s, N, rad) throughout; dogleg severity (DLS) is in deg/30 m.
Every command that writes puts its files into --out (default: a new folder under
./mole-out/; an existing folder must be empty unless --force) and prints where; bad input
gets a one-line error naming the key or file, before any work is done.

Exit status: 0 done; 2 bad input, or an --out folder another run is writing (one writer
per folder); 3 solver failure, or a sweep whose members all failed; 4 calibration
written, an analysis failed; 5 sweep written, some members failed; 130 interrupted.
"""

_EPILOG = "Run 'mole-jax COMMAND --help' for a command's options and files."
#: Whether `main` runs as the console script (`entry`): then a command's wall time counts
#: from the process's start (`_output.start_clock`).
_ENTRY = {"console": False}


class _Formatter(argparse.RawDescriptionHelpFormatter):
    """Keeps each command's one-line description on the line of its name."""

    def __init__(self, prog: str) -> None:
        super().__init__(prog, max_help_position=16)

    def add_argument(self, action: argparse.Action) -> None:
        super().add_argument(action)
        # argparse sizes the name column without the subcommands' extra indent.
        self._action_max_length = max(self._action_max_length, 15)


def build_parser() -> argparse.ArgumentParser:
    """The ``mole-jax`` parser with every subcommand of `COMMANDS`."""
    from .._version import __version__

    parser = argparse.ArgumentParser(
        prog="mole-jax",
        description=_DESCRIPTION,
        epilog=_EPILOG,
        formatter_class=_Formatter,
    )
    parser.add_argument("--version", action="version", version=f"mole-jax {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)
    for module in COMMANDS.values():
        importlib.import_module(module).add_parser(sub)
    return parser


def parse(parser: argparse.ArgumentParser, argv: list[str] | None) -> argparse.Namespace:
    """``parser.parse_args(argv)``, but an option the command does not know is reported by
    that command's parser (its usage, ``mole-jax simulate: error: ...``), not the top
    level's: argparse leaves the subcommand's unknown arguments to the top level."""
    args, extra = parser.parse_known_args(argv)
    if extra:
        subparsers = next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction))
        subparsers.choices[args.command].error(f"unrecognized arguments: {' '.join(extra)}")
    return args


def main(argv: list[str] | None = None) -> int:
    """Run ``mole-jax`` with ``argv`` (default ``sys.argv[1:]``); returns the exit status.

    The process is set up first (`mole_jax.setup`: the compilation cache, equinox's error
    mode, one CPU device per core), which importing mole_jax does not do."""
    from ._output import start_clock

    start_clock(process=_ENTRY["console"])
    parser = build_parser()
    args = parse(parser, argv)
    from .._cache import setup

    setup()
    from .._errors import ConfigError
    from .._simulate import SimulationError
    from ._output import release_outputs

    try:
        return int(args.func(args) or 0)
    except (ConfigError, SimulationError) as e:
        print(f"mole-jax {args.command}: error: {e}", file=sys.stderr)
        return 2 if isinstance(e, ConfigError) else 3
    except KeyboardInterrupt:
        if args.command == "sweep":
            # The streamed store keeps every finished chunk, by design.
            what = "finished chunks are kept in sweep.zarr: continue with --resume"
        else:
            what = "nothing written"
        print(f"mole-jax {args.command}: interrupted; {what}", file=sys.stderr)
        return 130
    finally:
        release_outputs()


def entry() -> None:
    """The ``mole-jax`` console script (and ``python -m mole_jax``): `main`, then exit.

    Once `main` has returned, its files are written and closed and its threads joined; the
    interpreter's teardown after JAX, XLA, xarray and matplotlib have been imported would
    still take a large fraction of a second (destroying modules and objects), which a user
    waits for at every command. So the process exits at once, after flushing its output,
    unless a thread that was not marked disposable (a daemon) is still running: then it
    exits normally, waiting for that thread. `main` itself returns, for callers in Python.
    """
    _ENTRY["console"] = True
    status = main()
    sys.stdout.flush()
    sys.stderr.flush()
    if any(
        t.is_alive() and not t.daemon
        for t in threading.enumerate()
        if t is not threading.main_thread()
    ):
        sys.exit(status)
    os._exit(status)


__all__ = ["COMMANDS", "build_parser", "entry", "main"]
