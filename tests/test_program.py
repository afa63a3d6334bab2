"""`mole_jax._program.Program`: compiled once per structure (new values do not
recompile), exported beside the persistent cache so a second process skips tracing, and
never reusing an export whose key differs.

The cross-process tests run real subprocesses (the cache is set up when mole_jax is
imported) on a small function of an equinox module; whether a process traced is read
from the program's own counters, not from timings.
"""

import json
import os
import pathlib
import subprocess
import sys

import equinox as eqx
import jax.numpy as jnp
import numpy as np

from mole_jax import _program
from mole_jax._program import Program

SCRIPT = r"""
import json, sys
import equinox as eqx, jax, jax.numpy as jnp
import mole_jax  # sets up the cache
from mole_jax._program import Program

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
print(json.dumps({"out": [float(v) for v in out], "loaded": prog.loaded, "traced": len(traced)}))
"""


def _run(tmp_path: pathlib.Path, power: int) -> dict:
    env = {**os.environ, "MOLE_JAX_CACHE_DIR": str(tmp_path / "cache"), "JAX_ENABLE_X64": "1"}
    done = subprocess.run([sys.executable, "-c", SCRIPT, str(power)], env=env,
                          capture_output=True, text=True, check=True)  # fmt: skip
    return json.loads(done.stdout.strip().splitlines()[-1])


def test_second_process_loads_the_export_instead_of_tracing(tmp_path):
    first = _run(tmp_path, 2)
    assert first["loaded"] == 0 and first["traced"] == 1
    exported = list((tmp_path / "cache" / "exported").glob("test-poly-*.jaxexport"))
    assert len(exported) == 1 and not list(exported[0].parent.glob("*.tmp"))
    second = _run(tmp_path, 2)
    assert second["loaded"] == 1 and second["traced"] == 0
    assert second["out"] == first["out"] == [0.0, 3.0, 12.0]
    # Another structure (a static field's value) is another key: traced, not reused.
    third = _run(tmp_path, 3)
    assert third["loaded"] == 0 and third["traced"] == 1 and third["out"] == [0.0, 3.0, 24.0]
    # A damaged export is traced afresh (and replaced), never trusted.
    exported[0].write_bytes(b"not an export")
    fourth = _run(tmp_path, 2)
    assert fourth["loaded"] == 0 and fourth["out"] == first["out"]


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


def test_a_sweeps_chunk_program_is_exported_once_and_reused(tmp_path):
    # Two `mole-jax sweep` processes on one cache: the first exports the traced chunk
    # program, the second loads it (the file is not written again) and gets the same
    # results.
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
    stamp = path.stat().st_mtime_ns
    second = sweep("b")
    assert path.stat().st_mtime_ns == stamp
    assert second == first
