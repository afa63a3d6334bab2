"""The output options every writing command shares: ``--out DIR``, ``--force``, ``--quiet``.

`add_output_arguments` adds them to a subcommand's parser; `resolve_output` checks the
folder before the command does any work (a file, a non-empty folder without ``--force``,
an unwritable place: a one-line error, exit 2), locks it for this process (`mole_jax._lock`:
a second writer of the same folder is refused with a one-line error naming this one, exit
2) and gives the folder and the progress meter. The lock is held until `release_outputs`,
which `mole_jax.cli.main` calls when the command returns or fails, so it covers the whole
command: its work, and its files moved into the folder (or the staged folder renamed onto
it). A command gets all of this by calling `resolve_output` before its work.
"""

import argparse
import contextlib
import dataclasses
import os
import pathlib
import sys
import time
from collections.abc import Iterator

from .._io import OutputError, atomic_dir, check_out_dir, default_out_dir, unwritable
from .._lock import LockedError, OutputLock, hold
from .._progress import AbstractProgressMeter, progress_meter

#: Locks of the outputs this process's command writes, released by `release_outputs`.
_HELD: list[OutputLock] = []
#: Default folders (``./mole-out/<command>-<time>``) tried while other runs hold them.
_DEFAULT_TRIES = 20
#: The command's clock (`start_clock`): its start (``time.perf_counter``) and the seconds
#: the process had run before it.
_CLOCK = {"start": None, "before": 0.0}


def _process_age() -> float:
    """Seconds since this process started (Linux: ``/proc``), else 0."""
    try:
        with open("/proc/self/stat") as f:
            stat = f.read()
        with open("/proc/uptime") as f:
            uptime = float(f.read().split()[0])
        # Field 22, the start in clock ticks since boot; fields counted after the name,
        # which may contain spaces and parentheses.
        ticks = int(stat[stat.rindex(")") + 2 :].split()[19])
        return max(uptime - ticks / os.sysconf("SC_CLK_TCK"), 0.0)
    except (OSError, ValueError, IndexError, AttributeError):
        return 0.0


def start_clock(*, process: bool = False) -> None:
    """Start the command's clock (`mole_jax.cli.main`); ``process``: count from the
    process's start (the console script: the interpreter's start-up and imports are part
    of what the user waits for)."""
    _CLOCK["start"] = time.perf_counter()
    _CLOCK["before"] = _process_age() if process else 0.0


def command_seconds() -> float:
    """Seconds the command has run (`start_clock`), s: what a summary reports as the
    command's wall time, writing included."""
    start = _CLOCK["start"]
    if start is None:  # a command run without `main`: count from now on
        start_clock()
        start = _CLOCK["start"]
    return _CLOCK["before"] + time.perf_counter() - start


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
    lock: OutputLock | None = None

    @contextlib.contextmanager
    def stage(self, *, announce: bool = True) -> Iterator[pathlib.Path]:
        """A staging folder whose files move into `path` if the block succeeds (and none
        do if it fails); ``announce``: report the block as a "writing" phase on the meter
        (off where the block reports its own progress on it)."""
        with contextlib.ExitStack() as stack:
            if announce:
                stack.enter_context(self.meter.phase(f"writing {self.path}"))
            try:
                yield stack.enter_context(atomic_dir(self.path))
            except OutputError as e:
                if e.folder is None:  # the command's own, not its folder's
                    raise
                raise _as_option(e) from None
            except OSError as e:
                # A file system that refuses the files (read-only, full, not permitted):
                # one line naming the folder and the reason, exit 2, as `resolve_output`.
                why = unwritable(e)
                if why is None:
                    raise
                raise OutputError(
                    f"--out {self.path}: could not write its files ({why}); none of those "
                    "staged were moved into it"
                ) from None


def _as_option(e: OutputError) -> OutputError:
    """``e`` (a folder that cannot be used) in the command line's terms: the folder as the
    ``--out`` it came from, and ``--force`` where that would allow it."""
    force = (
        "; pass --force to write into it (only the files this command writes are replaced, "
        "the others are kept), or name a new folder"
    )
    return OutputError(f"--out {e}" + (force if e.forcible else ""))


def resolve_output(args: argparse.Namespace, command: str, what: str | None = None) -> Output:
    """Check ``args.out`` (or pick a new folder under ``./mole-out/``) before any work,
    and lock it until `release_outputs`; raises `mole_jax.ConfigError` (exit 2) if the
    command could not write there, `mole_jax._lock.LockedError` (a ConfigError) if another
    process is writing it. ``what``: how a refused writer's message names the folder
    (default ``--out DIR``). Taking over a lock file a killed run left is said on stderr."""
    for _ in range(_DEFAULT_TRIES):
        path = args.out if args.out is not None else default_out_dir(command)
        try:
            path = check_out_dir(path, force=args.force)
        except OutputError as e:
            raise _as_option(e) from None
        try:
            lock = hold(path, f"mole-jax {command}", what or f"--out {path}")
            break
        except LockedError:
            # A default folder named in the same second by another run: take the next.
            if args.out is not None:
                raise
        except OSError as e:  # its lock file could not be made beside it
            why = unwritable(e)
            if why is None:
                raise
            raise OutputError(f"--out {path}: cannot write into {path.parent} ({why})") from None
    else:
        raise LockedError(f"no free folder under ./mole-out/ for {command}: give --out DIR")
    _HELD.append(lock)
    if lock.took_over:
        print(f"mole-jax {command}: {lock.took_over}", file=sys.stderr)
    return Output(path=path, meter=progress_meter(args.quiet), lock=lock)


def release_outputs() -> None:
    """Release the locks `resolve_output` took (`mole_jax.cli.main` calls it at the end of
    every command)."""
    while _HELD:
        _HELD.pop().release()
