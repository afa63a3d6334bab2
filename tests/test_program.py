"""`mole_jax._program.Program`: compiled once per structure (new values do not
recompile), exported beside the persistent cache and kept as a compiled executable so a
second process skips tracing and lowering, and never reusing a file whose key differs.

The cross-process tests run real subprocesses (each sets the cache up with
`mole_jax.setup`, as the command line does) on a small function of an equinox module;
whether a process traced is read from the program's own counters, not from timings.
"""

import json
import os
import pathlib
import subprocess
import sys

import equinox as eqx
import jax.numpy as jnp
import numpy as np
import pytest

from mole_jax import _program
from mole_jax._program import Program

#: Compiles or runs long: left out of the quick tier (tests/conftest.py).
pytestmark = pytest.mark.slow

SCRIPT = r"""
import json, sys
import equinox as eqx, jax, jax.numpy as jnp
import mole_jax
from mole_jax._program import Program

mole_jax.setup()  # the cache (importing mole_jax does not set it up)

class Poly(eqx.Module):
    coeffs: jax.Array
    power: int = eqx.field(static=True)

def f(x, poly):
    return jnp.sum(poly.coeffs * x[:, None] ** poly.power, axis=1)

prog = Program(f, "test-poly")
power = int(sys.argv[1])
traced = []
def g(x, poly):
    traced.append(1)
    return f(x, poly)
prog.fn = g
out = prog(jnp.arange(3.0), Poly(jnp.array([1.0, 2.0]), power))
print(json.dumps({"out": [float(v) for v in out], "loaded": prog.loaded, "traced": len(traced),
                  "executables": prog.executables}))
"""


def _run(tmp_path: pathlib.Path, power: int) -> dict:
    # Every compile into JAX's cache, however short: so that a later process's compile of
    # an export is served from it, as a real solve's is.
    env = {**os.environ, "MOLE_JAX_CACHE_DIR": str(tmp_path / "cache"), "JAX_ENABLE_X64": "1",
           "JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS": "0"}  # fmt: skip
    done = subprocess.run([sys.executable, "-c", SCRIPT, str(power)], env=env,
                          capture_output=True, text=True, check=True)  # fmt: skip
    return json.loads(done.stdout.strip().splitlines()[-1])


def test_second_process_loads_the_executable_instead_of_tracing(tmp_path):
    first = _run(tmp_path, 2)
    assert first["loaded"] == 0 and first["traced"] == 1 and first["executables"] == 0
    exported = list((tmp_path / "cache" / "exported").glob("test-poly-*.jaxexport"))
    assert len(exported) == 1 and not list(exported[0].parent.glob("*.tmp"))
    kept = list((tmp_path / "cache" / "executables").glob("test-poly-*.xlaexec"))
    assert len(kept) == 1 and not list(kept[0].parent.glob("*.tmp"))
    second = _run(tmp_path, 2)
    assert second["loaded"] == 1 and second["executables"] == 1 and second["traced"] == 0
    assert second["out"] == first["out"] == [0.0, 3.0, 12.0]
    # Another structure (a static field's value) is another key: traced, not reused.
    third = _run(tmp_path, 3)
    assert third["loaded"] == 0 and third["traced"] == 1 and third["out"] == [0.0, 3.0, 24.0]
    # A damaged executable is not trusted: the export is lowered and compiled instead.
    # That compile is served by JAX's cache, and an executable read back from JAX's cache
    # is not kept (re-serialised, it may lack functions of its code), so the damaged
    # file stays until a fresh compile replaces it.
    kept[0].write_bytes(b"not an executable")
    fourth = _run(tmp_path, 2)
    assert fourth["loaded"] == 1 and fourth["executables"] == 0 and fourth["traced"] == 0
    assert fourth["out"] == first["out"]
    assert kept[0].read_bytes() == b"not an executable"
    # A damaged export too: traced afresh (and replaced), never trusted.
    exported[0].write_bytes(b"not an export")
    fifth = _run(tmp_path, 2)
    assert fifth["loaded"] == 0 and fifth["traced"] == 1 and fifth["out"] == first["out"]


def test_a_compile_from_jaxs_cache_is_told_from_a_fresh_one(tmp_path):
    """`_program._HITS` counts, in the compiling thread, the compiles JAX's persistent
    cache served: none for a fresh compile, one for the same program compiled again in
    a second process (the case where `compile_cached` must not keep the executable)."""
    code = (
        "import jax, jax.numpy as jnp, mole_jax; from mole_jax import _program\n"
        "mole_jax.setup()\n"
        "f = jax.jit(lambda x: jnp.sin(x) * 3.0 + x)\n"
        "lowered = f.lower(jax.ShapeDtypeStruct((7,), jnp.float32))\n"
        "before = getattr(_program._HITS, 'n', 0)\n"
        "lowered.compile()\n"
        "print(getattr(_program._HITS, 'n', 0) - before)\n"
    )
    env = {**os.environ, "MOLE_JAX_CACHE_DIR": str(tmp_path / "cache"),
           "JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS": "0"}  # fmt: skip

    def hits():
        done = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True,
                              text=True, check=True)  # fmt: skip
        return int(done.stdout.strip().splitlines()[-1])

    assert hits() == 0
    assert hits() == 1


class _Scale(eqx.Module):
    a: jnp.ndarray
    n: int = eqx.field(static=True)


def test_new_values_do_not_recompile_new_structures_do():
    prog = Program(lambda x, m: x * m.a + m.n, "test-scale")
    before = prog.compilations
    for a in (1.0, 2.0, 3.0):
        out = prog(jnp.ones(4), _Scale(jnp.asarray(a), 1))
        np.testing.assert_allclose(out, a + 1.0)
    assert prog.compilations - before == 1
    prog(jnp.ones(5), _Scale(jnp.asarray(1.0), 1))  # new shape
    prog(jnp.ones(4), _Scale(jnp.asarray(1.0), 2))  # new static value
    assert prog.compilations - before == 3
    assert sorted(s[0][0] for s in prog.structures()) == [(4,), (4,), (5,)]


def test_structures_compiled_from_threads_trace_one_at_a_time(tmp_path, monkeypatch):
    """Two structures first called from two threads: each compiles once and gives its
    own result, and their tracing never overlaps (`_program._TRACING`), so that one
    structure's XLA compile runs while the next is traced."""
    import threading
    import time

    # An empty export folder: an export left in the user's cache by an earlier run
    # would be loaded instead of traced, and there would be no tracing to observe.
    monkeypatch.setattr(_program, "_export_dir", lambda: tmp_path / "exported")

    spans = []

    def slow(x, m):
        start = time.perf_counter()
        time.sleep(0.2)  # in tracing only: a Python side effect
        spans.append((start, time.perf_counter()))
        return x * m.a + m.n

    prog = Program(slow, "test-threads")
    out = {}

    def call(n):
        out[n] = prog(jnp.ones(3), _Scale(jnp.asarray(2.0), n))

    threads = [threading.Thread(target=call, args=(n,)) for n in (1, 2)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    np.testing.assert_allclose(out[1], 3.0)
    np.testing.assert_allclose(out[2], 4.0)
    assert prog.compilations == 2 and prog.loaded == 0
    assert len(spans) == 2
    (a0, a1), (b0, b1) = sorted(spans)
    assert a1 <= b0  # traced once each, one after the other


SWEEP = """
[drive]
thrust = 2.0
duration = 1.0

[sweep]
mode = "grid"
num_save = 5
"drive.thrust" = [1.0, 2.0, 3.0]
"""


def test_a_sweeps_chunk_program_is_kept_once_and_reused(tmp_path):
    # Two `mole-jax sweep` processes on one cache: the first exports the traced chunk
    # program and keeps its compiled executable, the second loads that (neither file is
    # written again) and gets the same results.
    (tmp_path / "sweep.toml").write_text(SWEEP)
    env = {**os.environ, "MOLE_JAX_CACHE_DIR": str(tmp_path / "cache")}

    def sweep(out):
        code = "import sys; from mole_jax.cli import main; sys.exit(main())"
        cmd = [sys.executable, "-c", code, "sweep", str(tmp_path / "sweep.toml"), "--out",
               str(tmp_path / out), "--quiet"]  # fmt: skip
        subprocess.run(cmd, env=env, check=True, capture_output=True, text=True)
        return (tmp_path / out / "summary.csv").read_text()

    first = sweep("a")
    (path,) = (tmp_path / "cache" / "exported").glob("sweep-chunk-*.jaxexport")
    (kept,) = (tmp_path / "cache" / "executables").glob("sweep-chunk-*.xlaexec")
    stamps = path.stat().st_mtime_ns, kept.stat().st_mtime_ns
    second = sweep("b")
    assert (path.stat().st_mtime_ns, kept.stat().st_mtime_ns) == stamps
    assert second == first
    # The second process ran the first one's compiled executable (no tracing, no
    # lowering); the first traced.
    programs = []
    for out in ("a", "b"):
        attrs = json.loads((tmp_path / out / "sweep.zarr" / "zarr.json").read_text())
        programs.append(json.loads(attrs["attributes"]["timing"])["program"])
    assert programs == ["traced", "executable"]


def test_an_executable_is_kept_per_cpu_and_devices(tmp_path, monkeypatch, request):
    """An executable is compiled for one CPU and set of devices: a cache shared by
    machines (a cluster's file system) must not hand one machine another's. Here the CPU
    is told apart by `_program._cpu_key`: another CPU finds the export, but not the
    executable, and keeps its own."""
    import functools
    import uuid

    import jax

    monkeypatch.setattr(_program, "_export_dir", lambda: tmp_path / "exported")
    # Every compile here must be fresh: an executable served by JAX's cache is not kept.
    # JAX writes an entry only for a compile slower than its threshold, which a loaded
    # machine can reach for this small program; so nothing is written here, and a
    # constant of its own keeps out what an earlier run may have left in that cache.
    option = "jax_persistent_cache_min_compile_time_secs"
    request.addfinalizer(functools.partial(jax.config.update, option, getattr(jax.config, option)))
    jax.config.update(option, 1e9)
    c = 1.0 + uuid.uuid4().int % 10**9 / 1e10
    f = jax.jit(lambda x: jnp.cos(x) * c - x)
    specs = [jax.ShapeDtypeStruct((5,), jnp.float64)]
    x = jnp.linspace(0.0, 1.0, 5)

    def compiled():
        out, source = _program.compile_cached(f, specs, "test-cpu", ["cos"], jax.devices()[:1])
        np.testing.assert_allclose(out(x), np.cos(x) * c - x, rtol=1e-12)
        return source

    assert compiled() == "traced"
    assert compiled() == "executable"
    monkeypatch.setattr(_program, "_cpu_key", lambda: "another CPU")
    assert compiled() == "exported"
    assert compiled() == "executable"
    assert len(list((tmp_path / "executables").glob("test-cpu-*.xlaexec"))) == 2
    devices = jax.devices()
    if len(devices) > 1:  # another device is another executable too
        assert _program._machine_key(devices[:1]) != _program._machine_key(devices[1:2])


def test_an_executable_is_kept_per_xla_flags(monkeypatch):
    # XLA_FLAGS sets XLA's defaults (here its optimisation level): an executable built
    # under other flags is other code, which a process with these must not load.
    import jax

    devices = jax.devices()[:1]
    before = _program._machine_key(devices)
    flags = os.environ.get("XLA_FLAGS", "")
    monkeypatch.setenv("XLA_FLAGS", f"{flags} --xla_backend_optimization_level=0")
    assert _program._machine_key(devices) != before
    # The flags' order is not part of it.
    monkeypatch.setenv("XLA_FLAGS", f"--xla_backend_optimization_level=0 {flags}")
    reordered = _program._machine_key(devices)
    monkeypatch.setenv("XLA_FLAGS", f"{flags} --xla_backend_optimization_level=0")
    assert _program._machine_key(devices) == reordered
