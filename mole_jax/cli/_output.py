"""The output options every writing command shares: ``--out DIR``, ``--force``, ``--quiet``.

`add_output_arguments` adds them to a subcommand's parser; `resolve_output` checks the
folder before the command does any work (a file, a non-empty folder without ``--force``,
an unwritable place: a one-line error, exit 2) and gives the folder and the progress meter.
"""

import argparse
import contextlib
import dataclasses
import pathlib
from collections.abc import Iterator

from .._io import atomic_dir, check_out_dir, default_out_dir
from .._progress import AbstractProgressMeter, progress_meter


def add_output_arguments(parser: argparse.ArgumentParser) -> None:
    """Add ``--out``, ``--force`` and ``--quiet`` to a subcommand's parser."""
    parser.add_argument(
        "--out",
        type=pathlib.Path,
        metavar="DIR",
        help="output folder (default: a new folder under ./mole-out/); an existing folder "
        "must be empty unless --force",
    )
    parser.add_argument(
        "--force",
        action="store_true",
        help="write into a non-empty --out folder: replaces only the files this command "
        "writes, keeps every other file",
    )
    parser.add_argument("--quiet", action="store_true", help="no progress output")


@dataclasses.dataclass(frozen=True)
class Output:
    """Where a command writes, checked, and the meter that reports its progress."""

    path: pathlib.Path
    meter: AbstractProgressMeter

    @contextlib.contextmanager
    def stage(self, *, announce: bool = True) -> Iterator[pathlib.Path]:
        """A staging folder whose files move into `path` if the block succeeds (and none
        do if it fails); ``announce``: report the block as a "writing" phase on the meter
        (off where the block reports its own progress on it)."""
        with contextlib.ExitStack() as stack:
            if announce:
                stack.enter_context(self.meter.phase(f"writing {self.path}"))
            yield stack.enter_context(atomic_dir(self.path))


def resolve_output(args: argparse.Namespace, command: str) -> Output:
    """Check ``args.out`` (or pick a new folder under ``./mole-out/``) before any work;
    raises `mole_jax.ConfigError` (exit 2) if the command could not write there."""
    path = args.out if args.out is not None else default_out_dir(command)
    return Output(path=check_out_dir(path, force=args.force), meter=progress_meter(args.quiet))
