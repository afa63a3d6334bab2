"""``mole-jax config``: the complete default run configuration, as TOML, on stdout."""

import argparse
import sys

_HELP = """\
Print the complete default run configuration as TOML (every table and key, with its
default: the paper's Table 2 tracking case on the Moon). Save it, edit what you need and
pass it to 'mole-jax simulate CONFIG.toml'; every key is described in
docs/configuration.md (which 'mole-jax config --markdown' regenerates). Units are SI;
dogleg severity is in deg/30 m.
"""


def add_parser(sub) -> None:
    p = sub.add_parser(
        "config",
        help="print the complete default configuration as TOML, to edit",
        description=_HELP,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument(
        "--markdown",
        action="store_true",
        help="print the table of every key (docs/configuration.md) instead",
    )
    p.set_defaults(func=run)


def run(args) -> int:
    from .._config import configuration_markdown, default_config_toml

    sys.stdout.write(configuration_markdown() if args.markdown else default_config_toml())
    return 0
