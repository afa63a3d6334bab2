"""One writer per output: an OS-level lock on a file beside the path being written.

`hold` takes an exclusive ``flock`` on ``<path>.lock`` without waiting, and writes into it
who holds it (PID, host, command, since when), so that a second writer is refused with a
one-line `LockedError` naming the holder, and never waits behind a run that may take
hours. The kernel releases the lock when its holder's process ends, however it ends (a
SIGKILL, a crash), so a lock is never left held by a dead process; a lock *file* can be
left by one, though, since a clean `OutputLock.release` deletes it and a killed process
does not: the next writer takes it over and says so (`OutputLock.took_over`).

The lock file is beside the path, not in it, so that it also covers replacing the path
as a whole (a staged folder renamed onto it). A file deleted while it is being released
could be locked by a writer who opened it just before, while a third writer locks a new
file of the same name: so a writer that gets the lock checks that the path still names
the file it locked, and tries again if not.

``flock`` works on local file systems and, on Linux, on NFS (as a POSIX lock), which is
where a cluster's runs share folders. It is POSIX-only; where ``fcntl`` is missing
(Windows) outputs are not locked.
"""

import contextlib
import datetime
import errno
import json
import os
import pathlib
import socket
import time

from ._errors import ConfigError

try:
    import fcntl
except ImportError:  # Windows: no flock
    fcntl = None

#: Tries at a lock whose file is replaced while being taken (see the module docstring).
_TRIES = 50
#: A refused writer reads the holder from the file: written just after the holder took the
#: lock, so an empty file is read again this many times, this far apart (s).
_READS, _READ_PAUSE = 20, 0.05


class LockedError(ConfigError):
    """Another process is writing the output: the message names it (exit status 2)."""


def lock_path(path: str | os.PathLike) -> pathlib.Path:
    """The lock file of ``path``: ``<path>.lock`` beside it, in its real parent folder (so
    that two spellings of one folder share a lock)."""
    path = pathlib.Path(path).absolute()
    return path.parent.resolve() / f"{path.name}.lock"


def _holder_text(holder: dict) -> str:
    """``PID 1234 on host node7 (mole-jax sweep, since 2026-12-21 15:02:11 UTC)``."""
    pid, host = holder.get("pid", "?"), holder.get("host", "?")
    extra = [str(holder[k]) for k in ("command",) if holder.get(k)]
    if holder.get("since"):
        extra.append(f"since {holder['since']}")
    return f"PID {pid} on host {host}" + (f" ({', '.join(extra)})" if extra else "")


def _parse(text: str) -> dict | None:
    """The holder recorded in a lock file, or None if it records none (empty, or not a
    lock of ours)."""
    try:
        holder = json.loads(text)
    except ValueError:
        return None
    return holder if isinstance(holder, dict) and "pid" in holder else None


def _alive(pid) -> bool:
    """Whether process ``pid`` exists on this host (one of another user counts)."""
    try:
        os.kill(int(pid), 0)
    except (OSError, ValueError, TypeError, OverflowError) as e:
        return isinstance(e, PermissionError)
    return True


def _read(fd: int) -> str:
    os.lseek(fd, 0, os.SEEK_SET)
    chunks = []
    while chunk := os.read(fd, 65536):
        chunks.append(chunk)
    return b"".join(chunks).decode("utf-8", "replace")


class OutputLock:
    """An exclusive lock on ``<path>.lock``, held until `release` (or the process ends).

    ``took_over``: None, or a sentence saying whose lock file this one replaced: one a
    process left without releasing it (killed, or crashed)."""

    def __init__(
        self,
        fd: int | None,
        file: pathlib.Path,
        made: list[pathlib.Path],
        took_over: str | None = None,
    ):
        self._fd = fd
        self.file = file
        self._made = made
        self.took_over = took_over

    @property
    def held(self) -> bool:
        return self._fd is not None

    def release(self) -> None:
        """Delete the lock file and release the lock (deleted first, while held: see the
        module docstring); remove the folders taking it made, if they are still empty."""
        if self._fd is None:
            return
        fd, self._fd = self._fd, None
        with contextlib.suppress(OSError):
            self.file.unlink()
        os.close(fd)
        for folder in reversed(self._made):
            with contextlib.suppress(OSError):
                folder.rmdir()

    def __enter__(self) -> "OutputLock":
        return self

    def __exit__(self, *exc) -> None:
        self.release()

    def __del__(self) -> None:
        # An unreleased lock of a dropped object goes with its descriptor, as at exit.
        if getattr(self, "_fd", None) is not None:
            with contextlib.suppress(OSError):
                os.close(self._fd)


def _made_parents(folder: pathlib.Path) -> list[pathlib.Path]:
    """Make ``folder`` and its missing parents; the folders made, outermost first."""
    missing = []
    while not folder.exists():
        missing.append(folder)
        folder = folder.parent
    for f in reversed(missing):
        with contextlib.suppress(FileExistsError):
            f.mkdir()
    return list(reversed(missing))


def hold(path: str | os.PathLike, command: str, what: str | None = None) -> OutputLock:
    """Lock ``path`` for writing (its lock file, `lock_path`); never waits.

    ``command``: recorded for a refused writer's message (``mole-jax sweep``); ``what``:
    how that message names the path (default ``path`` itself). Raises `LockedError` if
    another process holds the lock. Folders missing above the lock file are made (and
    removed again on release if still empty)."""
    file = lock_path(path)
    what = what or str(path)
    made = _made_parents(file.parent)
    if fcntl is None:
        return OutputLock(None, file, made)
    record = {
        "pid": os.getpid(),
        "host": socket.gethostname(),
        "command": command,
        "since": datetime.datetime.now(datetime.UTC).strftime("%Y-%m-%d %H:%M:%S UTC"),
    }
    for _ in range(_TRIES):
        try:
            fd = os.open(file, os.O_RDWR | os.O_CREAT | getattr(os, "O_CLOEXEC", 0), 0o644)
        except FileNotFoundError:  # its folder removed meanwhile by a releasing writer
            made += _made_parents(file.parent)
            continue
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError as e:
            if e.errno not in (errno.EWOULDBLOCK, errno.EAGAIN, errno.EACCES):
                os.close(fd)
                raise
            holder = None
            for _ in range(_READS):
                holder = _parse(_read(fd))
                if holder is not None:
                    break
                time.sleep(_READ_PAUSE)
            os.close(fd)
            raise LockedError(_refusal(what, file, holder)) from None
        try:
            same = os.path.samestat(os.fstat(fd), os.stat(file))
        except FileNotFoundError:
            same = False
        if not same:  # released and deleted while this was being taken
            os.close(fd)
            continue
        previous = _parse(_read(fd))
        os.ftruncate(fd, 0)
        os.pwrite(fd, (json.dumps(record) + "\n").encode(), 0)
        return OutputLock(fd, file, made, _takeover(file, previous, record["host"]))
    raise LockedError(f"{what}: could not lock {file}: it was replaced {_TRIES} times meanwhile")


def _refusal(what: str, file: pathlib.Path, holder: dict | None) -> str:
    if holder is None:
        who = "another process (its lock file records no holder)"
    else:
        who = _holder_text(holder)
        if holder.get("host") == socket.gethostname() and not _alive(holder.get("pid")):
            # The recorded process is gone, yet the lock is held: by a process it forked.
            who += ", which has ended; a process it started still holds the lock"
    return (
        f"{what} is being written by another run: {who}; lock file {file}. Wait for it to "
        "finish, or name another folder"
    )


def _takeover(file: pathlib.Path, previous: dict | None, host: str) -> str | None:
    """What `OutputLock.took_over` says about the lock file ``file`` left by ``previous``
    (a clean release deletes the file, so any holder recorded in it did not release)."""
    if previous is None:
        return None
    who = _holder_text(previous)
    if previous.get("host") == host:
        state = "no longer running" if not _alive(previous.get("pid")) else "no longer holding it"
    else:
        state = "no longer holding it"
    return f"took over the stale lock {file} left by {who}, {state}"


__all__ = ["LockedError", "OutputLock", "hold", "lock_path"]
