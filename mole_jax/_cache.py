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
  megabyte.
- **Locked.** Processes share the directory (Dask workers, concurrent commands), and JAX
  writes an entry in place, unlocked, unless the cache has a size limit: then every read
  and write holds a file lock (``filelock``, a dependency of mole_jax) and the least
  recently used entries go beyond the limit. So mole_jax sets the limit to `MAX_SIZE`;
  ``JAX_COMPILATION_CACHE_MAX_SIZE`` (bytes; -1: no limit, and no lock) wins. JAX's
  eviction reads each entry's access time from a file of its own, which entries written
  without a limit lack: `configure` adds them (the entries' modification times). An
  entry a process without the limit writes meanwhile (an older mole_jax, plain JAX)
  makes JAX warn that it could not write an entry, until the next import adds its file.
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
#: The size limit of mole_jax's cache directory (JAX's entries), bytes: with a limit, JAX
#: locks the directory for each read and write (module docstring); thousands of entries.
MAX_SIZE = 4 * 2**30
#: JAX's file of an entry's last access (8 bytes: ns since the epoch, little-endian), beside
#: the entry, as `jax._src.lru_cache` names them.
_ENTRY, _ATIME = "-cache", "-atime"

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
    if "JAX_COMPILATION_CACHE_MAX_SIZE" not in os.environ and _locks(path):
        jax.config.update("jax_compilation_cache_max_size", MAX_SIZE)
    return str(path)


def _locks(path: pathlib.Path) -> bool:
    """Whether JAX can lock the cache at ``path`` (``filelock`` there, and JAX's entry
    files as this module knows them); if so, gives every entry its access-time file."""
    try:
        import filelock  # noqa: F401  (JAX imports it too, if it is installed)
        from jax._src import lru_cache
    except ImportError:
        return False
    known = (getattr(lru_cache, "_CACHE_SUFFIX", None), getattr(lru_cache, "_ATIME_SUFFIX", None))
    # With a limit JAX writes on every read too (the access time): a cache this process
    # may only read stays without one, or every hit would fail and recompile.
    if known != (_ENTRY, _ATIME) or not os.access(path, os.W_OK):
        return False
    try:
        with os.scandir(path) as entries:
            names = {e.name for e in entries}
        for name in names:
            if name.endswith(_ENTRY) and name[: -len(_ENTRY)] + _ATIME not in names:
                entry = path / name
                stamp = entry.stat().st_mtime_ns.to_bytes(8, "little")
                (path / (name[: -len(_ENTRY)] + _ATIME)).write_bytes(stamp)
    except OSError:
        return False
    return True
