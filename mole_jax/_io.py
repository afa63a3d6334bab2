"""Atomic output: a failed run leaves no partial results."""

import contextlib
import datetime
import os
import pathlib
import shutil
import tempfile


def default_out_dir(command: str) -> pathlib.Path:
    """A new folder under ``./mole-out/``: ``mole-out/<command>-<timestamp>``."""
    stamp = datetime.datetime.now().strftime("%Y%m%d-%H%M%S")
    base = pathlib.Path("mole-out") / f"{command}-{stamp}"
    out, i = base, 1
    while out.exists():
        out = base.with_name(f"{base.name}-{i}")
        i += 1
    return out


@contextlib.contextmanager
def atomic_dir(out: str | os.PathLike):
    """Yield a staging folder; on success its files move into ``out``, on error none do.

    If ``out`` does not exist the staging folder is renamed to it in one step; otherwise
    each file replaces its namesake with ``os.replace`` (atomic per file).
    """
    out = pathlib.Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    stage = pathlib.Path(tempfile.mkdtemp(prefix=f".{out.name}.", dir=out.parent))
    try:
        yield stage
    except BaseException:
        shutil.rmtree(stage, ignore_errors=True)
        raise
    try:
        if not out.exists():
            os.rename(stage, out)
            return
        for item in stage.iterdir():
            target = out / item.name
            if item.is_dir():
                if target.exists():
                    shutil.rmtree(target)
                os.rename(item, target)
            else:
                os.replace(item, target)
    finally:
        shutil.rmtree(stage, ignore_errors=True)
