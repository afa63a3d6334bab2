"""Output folders: checked before any work, written atomically, never clobbering a
user's other files.

`check_out_dir` refuses, before a command computes anything, an output path that names a
file, lies under a file, cannot be written, or is a non-empty folder (unless ``force``).
`atomic_dir` stages the command's files beside the output folder and moves them in only
when all of them are written, so a failed run leaves no partial results; with ``force``
it replaces only its namesakes in an existing folder and keeps everything else.
"""

import contextlib
import datetime
import errno
import os
import pathlib
import shutil
import tempfile
from collections.abc import Iterator

from ._errors import ConfigError


class OutputError(ConfigError):
    """An output folder that cannot be used: the one-line message says why and what to do.
    ``folder``: the output folder, where the message starts with it (`check_out_dir`,
    `atomic_dir`); ``forcible``: it is refused only for not being empty, which
    `check_out_dir`'s ``force`` allows (the command line says how to ask for it)."""

    def __init__(self, message: str, *, folder=None, forcible: bool = False):
        super().__init__(message)
        self.folder = folder
        self.forcible = forcible


#: The errors of a file system that refuses a command's files, by errno: `unwritable`
#: names them as the C library does (``os.strerror``), lower case.
_REFUSALS = tuple(
    getattr(errno, name)
    for name in ("EROFS", "EACCES", "EPERM", "ENOSPC", "EDQUOT")
    if hasattr(errno, name)
)


def unwritable(error: OSError) -> str | None:
    """Why ``error`` refused a write, in words (``read-only file system``, ``permission
    denied``, ``no space left on device``, ...), or None for an error of another kind."""
    if error.errno not in _REFUSALS:
        return None
    return os.strerror(error.errno).lower()


def _why_not_writable(folder: pathlib.Path) -> str:
    """Why ``os.access`` finds ``folder`` unwritable: a read-only mount, or permissions."""
    try:
        if os.statvfs(folder).f_flag & os.ST_RDONLY:
            return os.strerror(errno.EROFS).lower()
    except (OSError, AttributeError):  # no statvfs (not POSIX): say what access(2) says
        pass
    return os.strerror(errno.EACCES).lower()


def default_out_dir(command: str) -> pathlib.Path:
    """A new folder under ``./mole-out/``: ``mole-out/<command>-<timestamp>``."""
    stamp = datetime.datetime.now().strftime("%Y%m%d-%H%M%S")
    base = pathlib.Path("mole-out") / f"{command}-{stamp}"
    out, i = base, 1
    # A lock file beside a name: another run's folder, being written (`mole_jax._lock`).
    while out.exists() or out.with_name(f"{out.name}.lock").exists():
        out = base.with_name(f"{base.name}-{i}")
        i += 1
    return out


def check_out_dir(out: str | os.PathLike, *, force: bool = False) -> pathlib.Path:
    """Raise `OutputError` unless ``out`` can receive a command's files; create nothing.

    Allowed: a path that does not exist yet (below a writable folder), an empty folder,
    or, with ``force``, a non-empty folder (its other files are kept; see `atomic_dir`).
    """
    out = pathlib.Path(out)
    if out.exists() and not out.is_dir():
        raise OutputError(f"{out} is an existing file, not a folder; name a folder", folder=out)
    if out.is_dir():
        entries = sorted(p.name for p in out.iterdir())
        if entries and not force:
            shown = ", ".join(entries[:3]) + (", ..." if len(entries) > 3 else "")
            raise OutputError(
                f"{out} is a folder that is not empty ({len(entries)} "
                f"{'entry' if len(entries) == 1 else 'entries'}: {shown})",
                folder=out,
                forcible=True,
            )
        # The staging folder is made beside ``out``, so its parent must be writable too.
        folders = [out, out.absolute().parent]
    else:
        parent = out.absolute().parent
        while not parent.exists():
            parent = parent.parent
        if not parent.is_dir():
            raise OutputError(f"{out}: {parent} is a file, not a folder", folder=out)
        folders = [parent]
    for folder in folders:
        if not os.access(folder, os.W_OK | os.X_OK):
            why = _why_not_writable(folder)
            raise OutputError(f"{out}: cannot write into {folder} ({why})", folder=out)
    return out


def _conflicts(stage: pathlib.Path, out: pathlib.Path) -> Iterator[str]:
    """Paths under ``out`` where a staged file would meet a folder, or a staged folder a
    file: replacing those would delete something the command did not write."""
    for item in stage.iterdir():
        target = out / item.name
        if not target.exists() and not target.is_symlink():
            continue
        if item.is_dir() and target.is_dir():
            yield from _conflicts(item, target)
        elif item.is_dir() or target.is_dir():
            yield str(target)


def _merge(stage: pathlib.Path, out: pathlib.Path) -> None:
    """Move the staged files into ``out``, each replacing its namesake (``os.replace`` is
    atomic per file); staged folders are merged, so a user's files in them stay."""
    for item in stage.iterdir():
        target = out / item.name
        if item.is_dir() and target.is_dir():
            _merge(item, target)
        else:
            os.replace(item, target)


@contextlib.contextmanager
def atomic_dir(out: str | os.PathLike) -> Iterator[pathlib.Path]:
    """Yield a staging folder; on success its files move into ``out``, on error none do.

    If ``out`` does not exist the staging folder is renamed to it in one step. Otherwise
    (an empty folder, or one the caller allowed with `check_out_dir`'s ``force``) each
    staged file replaces its namesake in ``out``; files the command did not write are
    kept, and a staged path that would replace a folder (or a folder a file) is an
    `OutputError` before anything moves.
    """
    out = pathlib.Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    stage = pathlib.Path(tempfile.mkdtemp(prefix=f".{out.name}.", dir=out.parent))
    try:
        yield stage
        if not out.exists():
            try:
                os.rename(stage, out)
                return
            except OSError:
                if not out.exists():
                    raise
        if not out.is_dir():  # made meanwhile, as a file
            raise OutputError(
                f"{out} is an existing file, not a folder; nothing was written", folder=out
            )
        bad = list(_conflicts(stage, out))
        if bad:
            raise OutputError(
                f"{out}: would replace {bad[0]} (a folder with a file or a file with a "
                f"folder); move it away or name another folder; nothing was written",
                folder=out,
            )
        _merge(stage, out)
    finally:
        shutil.rmtree(stage, ignore_errors=True)
