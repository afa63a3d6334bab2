"""The persistent compilation cache: a second process loads the solve instead of compiling
it (a script that calls `mole_jax.setup`, and the ``mole-jax`` command, which calls it
itself), ``MOLE_JAX_CACHE_DIR=0`` writes nothing, a user's own JAX cache and
``EQX_ON_ERROR`` are respected, the solve has no host callback once set up (which would
make it uncacheable) even though mole_jax imported equinox before `mole_jax.setup` ran,
and importing mole_jax alone leaves the solve uncached (docs/process.md).

Each test runs real subprocesses; cache hits are read from JAX's compiler log, not from
timings. One tiny open-loop run: ~3 s of import and compile per process.
"""

import json
import os
import pathlib
import subprocess
import sys

import pytest

from mole_jax import _cache

#: Compiles or runs long: left out of the quick tier (tests/conftest.py).
pytestmark = pytest.mark.slow

# Prints what the test checks as one JSON line: the cache directory in use, the
# persistent-cache hits JAX logged, the solve's host callbacks and EQX_ON_ERROR.
SCRIPT = r"""
import json, logging, os, re, sys


hits = []


class Hits(logging.Handler):
    def emit(self, record):
        text = record.getMessage()
        if text.startswith("Persistent compilation cache hit for"):
            hits.append(text.split("'")[1])


log = logging.getLogger("jax._src.compiler")
log.setLevel(logging.DEBUG)
log.addHandler(Hits())

import jax
import numpy as np

import mole_jax as mj
from mole_jax import _cache, _simulate

assert "equinox" in sys.modules  # imported by mole_jax: setup must still take effect
if "--no-setup" not in sys.argv:
    mj.setup()
run = mj.load_run({"drive": {"thrust": 1.0, "duration": 1.0}, "solver": {"rtol": 1e-4}})
ts = np.linspace(0.0, run.duration, 5)
callbacks = None
if "--lower" in sys.argv:
    s, dtype = run.solver, ts.dtype
    lowered = _simulate._solve_jit.lower(
        run.model, ts, np.asarray(s.rtol, dtype), np.asarray(s.atol, dtype),
        solver=s.solver, adjoint=s.adjoint, max_steps=s.max_steps,
    )
    callbacks = len(re.findall(r"custom_call @\w*callback", lowered.as_text()))
if "--simulate" in sys.argv:
    assert mj.simulate(run.model, ts, run.solver).message() == "ok"
print(json.dumps({
    "dir": jax.config.jax_compilation_cache_dir,
    "hits": hits,
    "callbacks": callbacks,
    "eqx_on_error": os.environ.get("EQX_ON_ERROR"),
    "eqx_mode": _cache.eqx_on_error(),
}))
"""


def _run(tmp_path, *args, **env):
    drop = ("JAX_COMPILATION_CACHE", "JAX_PERSISTENT_CACHE", "EQX_ON_ERROR", "MOLE_JAX_CACHE")
    full = {k: v for k, v in os.environ.items() if not k.startswith(drop)}
    full.update(env)
    # XDG_CACHE_HOME inside tmp_path: a failure here never writes to the user's cache.
    full.setdefault("XDG_CACHE_HOME", str(tmp_path / "xdg"))
    proc = subprocess.run(
        [sys.executable, "-c", SCRIPT, *args],
        env=full,
        capture_output=True,
        text=True,
        timeout=300,
        check=False,
    )
    assert proc.returncode == 0, proc.stderr[-3000:]
    return json.loads(proc.stdout.strip().splitlines()[-1])


def _entries(path: pathlib.Path) -> set[str]:
    return {p.name for p in path.iterdir() if p.name.endswith("-cache")} if path.exists() else set()


def test_second_process_loads_the_solve_from_the_cache(tmp_path):
    cache = tmp_path / "cache"
    first = _run(tmp_path, "--lower", "--simulate", MOLE_JAX_CACHE_DIR=str(cache))
    assert first["dir"] == str(cache)
    assert first["eqx_on_error"] == first["eqx_mode"] == "nan"
    # The default solve calls nothing on the host: JAX would refuse to cache it.
    assert first["callbacks"] == 0
    assert "jit__solve" not in first["hits"]
    solves = {name for name in _entries(cache) if name.startswith("jit__solve-")}
    assert solves, _entries(cache)
    second = _run(tmp_path, "--simulate", MOLE_JAX_CACHE_DIR=str(cache))
    assert "jit__solve" in second["hits"]
    # Served, not compiled and written again under another key. Only the solve's entries
    # are compared: a tiny eager program that compiled under `MIN_COMPILE_TIME` in the
    # first process may take longer on a loaded machine and be written by the second.
    assert {name for name in _entries(cache) if name.startswith("jit__solve-")} == solves
    assert not (tmp_path / "xdg").exists()
    # Written under JAX's file lock (the cache has a size limit), each entry with the
    # access time its eviction reads.
    assert (cache / ".lockfile").is_file()
    assert all((cache / name.replace("-cache", "-atime")).is_file() for name in _entries(cache))


def test_import_alone_leaves_the_solve_uncached(tmp_path):
    """Without `mole_jax.setup` the process keeps JAX's and equinox's defaults: no cache
    (nothing written, even with ``MOLE_JAX_CACHE_DIR`` set) and equinox's host callbacks
    in the solve."""
    cache = tmp_path / "cache"
    alone = _run(tmp_path, "--no-setup", "--lower", "--simulate", MOLE_JAX_CACHE_DIR=str(cache))
    assert alone["dir"] is None and alone["hits"] == []
    assert alone["eqx_on_error"] is None and alone["eqx_mode"] == "raise"
    assert alone["callbacks"] > 0
    assert not cache.exists() and not (tmp_path / "xdg").exists()


# `mole-jax simulate` in a process that logs JAX's cache hits: the command sets the
# cache up itself (the script calls no setup).
CLI_SCRIPT = r"""
import json, logging, sys

hits = []


class Hits(logging.Handler):
    def emit(self, record):
        text = record.getMessage()
        if text.startswith("Persistent compilation cache hit for"):
            hits.append(text.split("'")[1])


log = logging.getLogger("jax._src.compiler")
log.setLevel(logging.DEBUG)
log.addHandler(Hits())

from mole_jax.cli import main

status = main(["simulate", sys.argv[1], "--out", sys.argv[2], "--quiet"])
print(json.dumps({"status": status, "hits": hits}))
"""


def test_the_command_serves_a_solve_from_the_cache(tmp_path):
    config = tmp_path / "quick.toml"
    config.write_text("[drive]\nthrust = 1.0\nduration = 1.0\n[solver]\nrtol = 1e-4\n")
    cache = tmp_path / "cache"
    env = {
        k: v
        for k, v in os.environ.items()
        if not k.startswith(("JAX_COMPILATION_CACHE", "EQX_ON_ERROR", "MOLE_JAX_CACHE"))
    }
    env.update(MOLE_JAX_CACHE_DIR=str(cache), XDG_CACHE_HOME=str(tmp_path / "xdg"))

    def command(out):
        proc = subprocess.run([sys.executable, "-c", CLI_SCRIPT, str(config), str(out)],
                              env=env, capture_output=True, text=True, timeout=300)  # fmt: skip
        assert proc.returncode == 0, proc.stderr[-3000:]
        return json.loads(proc.stdout.strip().splitlines()[-1])

    first = command(tmp_path / "one")
    assert first["status"] == 0 and "jit__solve" not in first["hits"]
    assert {n for n in _entries(cache) if n.startswith("jit__solve-")}
    second = command(tmp_path / "two")
    assert second["status"] == 0 and "jit__solve" in second["hits"]
    one = json.loads((tmp_path / "one" / "summary.json").read_text())["metrics"]
    two = json.loads((tmp_path / "two" / "summary.json").read_text())["metrics"]
    assert one == two


def test_jax_cache_is_locked(tmp_path):
    """``filelock`` is there (a dependency), mole_jax's cache has the size limit under
    which JAX locks it, and entries written without one get their access-time files."""
    import filelock
    import jax

    assert filelock.FileLock
    if jax.config.jax_compilation_cache_dir == str(_cache.default_cache_dir()):
        assert jax.config.jax_compilation_cache_max_size == _cache.MAX_SIZE
    (tmp_path / "abc-cache").write_bytes(b"entry")
    (tmp_path / "old-cache").write_bytes(b"entry")
    (tmp_path / "old-atime").write_bytes(b"12345678")
    assert _cache._locks(tmp_path)
    mtime = (tmp_path / "abc-cache").stat().st_mtime_ns
    assert (tmp_path / "abc-atime").read_bytes() == mtime.to_bytes(8, "little")
    assert (tmp_path / "old-atime").read_bytes() == b"12345678"


def test_opt_out_and_user_settings_are_respected(tmp_path):
    """``MOLE_JAX_CACHE_DIR=0`` writes nothing (not even the default directory); a user's
    ``EQX_ON_ERROR`` is kept (with ``raise`` the solve has equinox's host callbacks, so
    it is correct but uncacheable); a cache the user set for JAX is left as it is."""
    off = _run(tmp_path, "--lower", "--simulate", MOLE_JAX_CACHE_DIR="0", EQX_ON_ERROR="raise")
    assert off["dir"] is None and off["hits"] == []
    assert off["eqx_on_error"] == off["eqx_mode"] == "raise" and off["callbacks"] > 0
    assert not (tmp_path / "xdg").exists()
    mine = tmp_path / "mine"
    user = _run(tmp_path, JAX_COMPILATION_CACHE_DIR=str(mine), MOLE_JAX_CACHE_DIR="0")
    assert user["dir"] == str(mine)
    assert not (tmp_path / "xdg").exists()


@pytest.mark.parametrize(
    "env, expected",
    [
        ({}, "HOME/.cache/mole_jax/jax"),
        ({"XDG_CACHE_HOME": "/xdg"}, "/xdg/mole_jax/jax"),
        ({"MOLE_JAX_CACHE_DIR": "/somewhere"}, "/somewhere"),
        ({"MOLE_JAX_CACHE_DIR": ""}, "HOME/.cache/mole_jax/jax"),
        ({"MOLE_JAX_CACHE_DIR": "0"}, None),
        ({"MOLE_JAX_CACHE_DIR": "off", "XDG_CACHE_HOME": "/xdg"}, None),
    ],
)
def test_default_cache_dir(monkeypatch, tmp_path, env, expected):
    monkeypatch.setenv("HOME", str(tmp_path))
    for key in ("MOLE_JAX_CACHE_DIR", "XDG_CACHE_HOME"):
        monkeypatch.delenv(key, raising=False)
    for key, value in env.items():
        monkeypatch.setenv(key, value)
    got = _cache.default_cache_dir()
    want = None if expected is None else pathlib.Path(expected.replace("HOME", str(tmp_path)))
    assert got == want
