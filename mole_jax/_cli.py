"""The ``mole-jax`` command line (INTERFACE.md)."""

import argparse
import importlib
import sys

#: Subcommands and the modules implementing them; each module has ``add_parser`` and
#: ``run``. Imported lazily so ``--help`` stays quick.
COMMANDS = {
    "simulate": "mole_jax._cli_simulate",
    "calibrate": "mole_jax._cli_calibrate",
    "sweep": "mole_jax._cli_sweep",
    "figures": "mole_jax._cli_figures",
    # other commands register here, one line each
}

_DESCRIPTION = """\
mole-jax: a differentiable simulator of a mole-type burrowing robot in layered regolith
(the 3-DOF rigid-rod model of the paper, as fixed by MODEL.md). Units are SI; dogleg
severity is in deg/30 m. Every command writes into --out (default: a new folder under
./mole-out/) and prints where; bad input gets a one-line error naming the key or file.
"""


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="mole-jax",
        description=_DESCRIPTION,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    from . import __version__

    parser.add_argument("--version", action="version", version=f"mole-jax {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)
    for module in COMMANDS.values():
        importlib.import_module(module).add_parser(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    from ._config import ConfigError
    from ._simulate import SimulationError

    try:
        return int(args.func(args) or 0)
    except (ConfigError, SimulationError) as e:
        print(f"mole-jax {args.command}: error: {e}", file=sys.stderr)
        return 2 if isinstance(e, ConfigError) else 3
    except KeyboardInterrupt:
        print(f"mole-jax {args.command}: interrupted; nothing written", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
