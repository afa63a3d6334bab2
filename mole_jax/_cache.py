"""Compile once per machine: JAX's persistent compilation cache and callback-free solves.

Compiling a solve takes seconds (a sweep's chunk up to ~10 s), against ~1 ms to run it.
JAX can keep compiled executables on disk, keyed by the program and the JAX/XLA version,
so that a second process (a second ``mole-jax simulate``, ``sweep`` or ``calibrate`` of
the same structure, or a Dask worker) loads the executable instead of compiling it.
`configure` turns this on when mole_jax is imported:

- **Where.** ``$MOLE_JAX_CACHE_DIR`` if set, else ``$XDG_CACHE_HOME/mole_jax/jax``, else
  ``~/.cache/mole_jax/jax``. ``MOLE_JAX_CACHE_DIR=0`` (or ``off``, ``false``, ``no``)
  turns mole_jax's cache off. A cache the user configured for JAX
  (``JAX_COMPILATION_CACHE_DIR``, or ``jax.config.update("jax_compilation_cache_dir",
  ...)`` before importing mole_jax) is left as it is, thresholds included.
- **What.** Programs that took at least `MIN_COMPILE_TIME` s to compile (the solves, a
  sweep's chunk, the calibration's loss and Jacobian; not the many tiny programs of
  eager array code, whose entries would cost more to write and read than to compile);
  an explicit ``JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS`` wins. An entry is about a
  megabyte and the directory is not pruned: set ``JAX_COMPILATION_CACHE_MAX_SIZE``
  (bytes; needs the ``filelock`` package) for JAX's least-recently-used eviction.
- **Safety.** The key covers the program, the compile options, the backend and the
  jax/jaxlib versions: a stale entry is never used for a changed program. Deleting the
  directory is always safe.
- **mole_jax's own files.** `mole_jax._program` keeps, in ``exported/`` and
  ``executables/`` of the same directory, the traced form and the compiled executable of
  mole_jax's big programs (a sweep's chunk, the calibration's Jacobian), so that a
  second process skips tracing and lowering too (see that module).

**Host callbacks.** JAX does not cache an executable that calls back into Python, and
equinox's runtime checks (``eqx.error_if``, used by diffrax and lineax for their input
and non-finite checks) are such callbacks under equinox's default ``EQX_ON_ERROR=raise``.
So `configure` sets ``EQX_ON_ERROR=nan`` for the process, **only if the variable is not
already set** (set ``EQX_ON_ERROR=raise`` to keep equinox's exceptions, at the price of
recompiling the solve in every process). It is process-wide: equinox reads it once, when
it is first imported, and it applies to every equinox program of the process, not only
mole_jax's. With it a failed library check returns NaN instead of raising, which the
solve reports as a non-finite state (`mole_jax.Solution.finite`, and `mole_jax.simulate`
raises `mole_jax.SimulationError` "non-finite state"), so no failure passes silently;
mole_jax's own checks of traced inputs are status codes of the solve, not callbacks
(`mole_jax.Solution.result`). If equinox was imported before mole_jax, the variable
comes too late and equinox keeps raising (correct, just not cached).
"""

import os
import pathlib

import jax

#: Programs that compile faster than this (s) are not written to the cache. On the 2-core
#: reference machine the Table 2 solve compiles in ~3 s, an open-loop solve in ~1 s, a
#: sweep's chunk in several seconds and the batched model builders in 0.1-0.2 s; eager
#: array operations in ~0.01 s (reading an entry back costs about as much).
MIN_COMPILE_TIME = 0.1

_OFF = ("0", "off", "false", "no")


def default_cache_dir() -> pathlib.Path | None:
    """The directory mole_jax's cache uses, or None where ``MOLE_JAX_CACHE_DIR`` turns
    it off."""
    chosen = os.environ.get("MOLE_JAX_CACHE_DIR")
    if chosen is not None and chosen.strip() != "":
        if chosen.strip().lower() in _OFF:
            return None
        return pathlib.Path(chosen).expanduser()
    base = os.environ.get("XDG_CACHE_HOME") or os.path.join("~", ".cache")
    return pathlib.Path(base).expanduser() / "mole_jax" / "jax"


def configure() -> str | None:
    """Set up the persistent compilation cache and equinox's error mode (see the module
    docstring); called once, on importing mole_jax, before equinox is imported.

    Returns the cache directory in use (the user's own JAX one included), or None."""
    # Set even where equinox is already imported (too late for this process, see above):
    # child processes (Dask workers, ``multiprocessing``) inherit it.
    os.environ.setdefault("EQX_ON_ERROR", "nan")
    configured = jax.config.jax_compilation_cache_dir
    if configured:
        return configured
    path = default_cache_dir()
    if path is None:
        return None
    try:
        path.mkdir(parents=True, exist_ok=True)
    except OSError:
        # A read-only home (some clusters): run without the cache rather than fail.
        return None
    jax.config.update("jax_compilation_cache_dir", str(path))
    if "JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS" not in os.environ:
        jax.config.update("jax_persistent_cache_min_compile_time_secs", MIN_COMPILE_TIME)
    return str(path)
