"""Setting up a process for mole_jax: the compilation cache, equinox's error mode and the
CPU devices (`setup`), which the ``mole-jax`` command does and a library user may ask for.

Importing mole_jax changes nothing here (only float64, see ``mole_jax/__init__.py``): a
program that imports it into a larger JAX program keeps its own cache, error mode and
devices. `setup` is the explicit call; ``docs/process.md`` lists what it changes.

**The cache.** Compiling a solve takes orders of magnitude longer than running it
(``benchmarks/RESULTS.md``, "Numbers behind the source"). JAX can keep compiled
executables on disk, keyed by the program and the JAX/XLA version, so that a second
process (a second ``mole-jax simulate``, ``sweep`` or ``calibrate`` of the same structure,
or a Dask worker) loads the executable instead of compiling it. `configure` turns this on:

- **Where.** ``$MOLE_JAX_CACHE_DIR`` if set, else ``$XDG_CACHE_HOME/mole_jax/jax``, else
  ``~/.cache/mole_jax/jax``. ``MOLE_JAX_CACHE_DIR=0`` (or ``off``, ``false``, ``no``)
  turns mole_jax's cache off. A cache the user configured for JAX
  (``JAX_COMPILATION_CACHE_DIR``, or ``jax.config.update("jax_compilation_cache_dir",
  ...)`` before `setup`) is left as it is, thresholds included.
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
  entry a process without the limit writes meanwhile (plain JAX, or a process that set no limit)
  makes JAX warn that it could not write an entry, until the next `setup` adds its file.
- **Safety.** The key covers the program, the compile options, the backend and the
  jax/jaxlib versions: a stale entry is never used for a changed program. Deleting the
  directory is always safe.
- **mole_jax's own files.** `mole_jax._program` keeps, in ``exported/`` and
  ``executables/`` of the same directory, the traced form and the compiled executable of
  mole_jax's big programs (a sweep's chunk, the calibration's Jacobian), so that a
  second process skips tracing and lowering too (see that module). It uses whatever
  directory ``jax_compilation_cache_dir`` names, so a user's own JAX cache serves too.

**Host callbacks.** JAX does not cache an executable that calls back into Python, and
equinox's runtime checks (``eqx.error_if``, used by diffrax and lineax for their input
and non-finite checks) are such callbacks under equinox's default ``EQX_ON_ERROR=raise``.
So `set_eqx_on_error` makes them return NaN (``nan``) unless ``EQX_ON_ERROR`` is set
(``EQX_ON_ERROR=raise`` keeps equinox's exceptions, at the price of recompiling the solve
in every process). It applies to every equinox program of the process, not only
mole_jax's, from the next trace on. Equinox reads the variable once, when it is first
imported, and keeps the mode in ``equinox._errors.EQX_ON_ERROR``, which its checks read
when they are traced; mole_jax has imported equinox by the time `setup` runs, so
`set_eqx_on_error` sets that attribute (and the variable, for child processes). With
``nan`` a failed library check returns NaN instead of raising, which the solve reports
as a non-finite state (`mole_jax.Solution.finite`, and `mole_jax.simulate` raises
`mole_jax.SimulationError` "non-finite state"), so no failure passes silently; mole_jax's
own checks of traced inputs are status codes of the solve, not callbacks
(`mole_jax.Solution.result`).
"""

import os
import pathlib
import sys

import jax

#: Programs that compile faster than this (s) are not written to the cache: it lies between
#: the batched model builders (kept) and eager array operations, whose entries would cost
#: about as much to read back as to compile (``benchmarks/RESULTS.md``, "Numbers behind the
#: source").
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


def configure(cache: str | os.PathLike = "auto") -> str | None:
    """Set up the persistent compilation cache (see the module docstring).

    ``cache``: ``"auto"`` (a cache the user configured for JAX, else `default_cache_dir`)
    or a directory. Returns the cache directory in use (the user's own JAX one
    included), or None where it is off or its directory cannot be made."""
    if isinstance(cache, str) and cache == "auto":
        configured = jax.config.jax_compilation_cache_dir
        if configured:
            return configured
        path = default_cache_dir()
        if path is None:
            return None
    else:
        path = pathlib.Path(cache).expanduser()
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


#: The modes `set_eqx_on_error` takes (equinox's ``breakpoint`` only through the
#: environment variable before equinox is imported: it patches equinox at import).
EQX_MODES = ("raise", "nan", "off")
_EQX_VALID = (*EQX_MODES, "breakpoint")
_EQX_MODULES = ("equinox._config", "equinox._errors")


def eqx_on_error() -> str:
    """Equinox's error mode in force in this process: what its checks traced from now on
    do (``raise``, ``nan``, ``off`` or ``breakpoint``)."""
    mode = getattr(sys.modules.get("equinox._errors"), "EQX_ON_ERROR", None)
    return mode if isinstance(mode, str) else os.environ.get("EQX_ON_ERROR", "raise")


def _eqx_mode(mode: str) -> str:
    """``mode`` of `set_eqx_on_error` resolved (``"auto"``) and checked."""
    if mode == "auto":
        chosen = os.environ.get("EQX_ON_ERROR", "").strip() or "nan"
        if chosen not in _EQX_VALID:
            raise ValueError(
                f"EQX_ON_ERROR={chosen!r} is not one of {', '.join(_EQX_VALID)} (equinox's modes)"
            )
        return chosen
    if mode not in EQX_MODES:
        raise ValueError(
            f"setup: eqx_on_error={mode!r} is not one of 'auto', {', '.join(map(repr, EQX_MODES))}"
        )
    return mode


def set_eqx_on_error(mode: str = "auto") -> str:
    """Set equinox's error mode for this process and its children (see the module
    docstring, "Host callbacks"); returns the mode in force.

    ``mode``: ``"auto"`` (``$EQX_ON_ERROR`` if set, else ``nan``) or one of `EQX_MODES`.
    Programs traced before the call keep the mode they were traced with."""
    mode = _eqx_mode(mode)
    os.environ["EQX_ON_ERROR"] = mode
    for name in _EQX_MODULES:
        module = sys.modules.get(name)
        if module is not None and isinstance(getattr(module, "EQX_ON_ERROR", None), str):
            module.EQX_ON_ERROR = mode
    return eqx_on_error()


def setup(
    *,
    cache: str | os.PathLike | None = "auto",
    eqx_on_error: str | None = "auto",
    cpu_devices: int | str | None = "auto",
) -> dict:
    """Set up this process as the ``mole-jax`` command does: the persistent compilation
    cache, equinox's error mode and one XLA CPU device per core. Importing mole_jax does
    none of this (docs/process.md); call it once, first thing, before any JAX
    computation (the device count cannot change once JAX has started, and programs
    traced earlier keep their error mode). Calling it again is harmless.

    **Arguments** (None leaves that part of the process as it is):

    - `cache`: ``"auto"``: a cache you configured for JAX if any, else
      ``$MOLE_JAX_CACHE_DIR`` (``0`` turns it off), else ``$XDG_CACHE_HOME/mole_jax/jax``
      or ``~/.cache/mole_jax/jax``; or a directory.
    - `eqx_on_error`: ``"auto"``: ``$EQX_ON_ERROR`` if set, else ``"nan"`` (equinox's
      checks give NaN, which a solve reports as a failed run, instead of calling back
      into Python, so that the solve can be cached); or ``"raise"``, ``"nan"``, ``"off"``.
    - `cpu_devices`: ``"auto"``: ``$MOLE_JAX_CPU_DEVICES`` if set, else a device count
      you gave JAX (``XLA_FLAGS``, ``JAX_NUM_CPU_DEVICES``), else one per usable core;
      or a number of devices (1: JAX's single device).

    **Returns:** what is in force: ``{"cache_dir": str | None, "eqx_on_error": str,
    "cpu_devices": int | None}`` (``cpu_devices``: the count asked of JAX, None where
    JAX's own choice stands).
    """
    from ._devices import configure_cpu_devices

    if cpu_devices is not None and cpu_devices != "auto":
        if isinstance(cpu_devices, bool) or not isinstance(cpu_devices, int) or cpu_devices < 1:
            raise ValueError(
                f"setup: cpu_devices={cpu_devices!r} is not 'auto', None or a positive integer"
            )
    if cache is not None and (
        not isinstance(cache, (str, os.PathLike)) or str(cache).strip() == ""
    ):
        raise ValueError(f"setup: cache={cache!r} is not 'auto', None or a directory")
    if eqx_on_error is not None:
        _eqx_mode(eqx_on_error)  # checked before anything is changed
    devices = None
    if cpu_devices is not None:
        devices = configure_cpu_devices(None if cpu_devices == "auto" else cpu_devices)
    mode = _current_or_set(eqx_on_error)
    cache_dir = configure(cache) if cache is not None else jax.config.jax_compilation_cache_dir
    return {"cache_dir": cache_dir or None, "eqx_on_error": mode, "cpu_devices": devices}


def _current_or_set(mode: str | None) -> str:
    """`set_eqx_on_error` (``mode`` None: the mode in force, unchanged); a function of its
    own because `setup`'s argument shadows `eqx_on_error`."""
    return eqx_on_error() if mode is None else set_eqx_on_error(mode)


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
