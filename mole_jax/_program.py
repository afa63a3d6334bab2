"""Programs compiled once per structure, traced once per cache.

JAX's persistent compilation cache (`_cache`, set up by `mole_jax.setup`) spares a new
process XLA's compilation, but not JAX's tracing and lowering, which for a solve
differentiated in forward mode is seconds of Python, far longer than the program takes to
run (``benchmarks/RESULTS.md``, "Numbers behind the source").
`Program` wraps a pure function so that:

- it is compiled once per **structure**: the tree structure, shapes and dtypes of its
  array arguments and the values of everything else (static fields of equinox modules,
  solver choices). New values of the arrays never recompile (``Program.compilations``
  counts the compiles, as ``eqx.debug.assert_max_traces`` counts traces);
- it can be compiled with XLA options (``compiler_options``, e.g.
  ``{"xla_backend_optimization_level": 1}``: for the calibration's Jacobian this halves
  XLA's compile time at no measurable cost in run time, see
  ``benchmarks/bench_calibration.py``);
- where the persistent cache is on (``jax_compilation_cache_dir``: `mole_jax.setup`, or
  the user's own JAX cache), the traced program is **exported** (``jax.export``,
  StableHLO) into ``<cache>/exported/`` under a key that covers the
  function, the structure, mole_jax's source files, the versions of jax, jaxlib,
  diffrax, equinox and lineax, and the JAX settings that change tracing (x64, dtype
  promotion, ``EQX_ON_ERROR``). A later process with the same key deserialises it instead
  of tracing, and XLA's compile of it is served by the persistent cache. A key that
  differs in anything traces afresh: a stale export is never used. Files are written
  atomically (temporary name, then rename), so concurrent processes (Dask workers) can
  share the directory. Deleting it is always safe.

**Executables.** Loading an export still costs its lowering (parsing the exported module,
wrapping it in a new one, hashing that for XLA's cache: most of what a warm sweep spends
loading its chunk program). So where XLA compiled a program afresh in this process,
`compile_cached` also keeps the compiled executable itself
(``jax.experimental.serialize_executable``) in ``<cache>/executables/``, under the
export's key plus what the executable is built for (jaxlib, the backend's platform
version, the devices, the CPU's model and feature flags, ``XLA_FLAGS``), and a later
process loads that, with neither tracing nor lowering. An executable that XLA served from
JAX's persistent cache is not kept: re-serialised, it loses functions of its code
(running the copy fails with "Function ... not found"), so a fresh compile is recognised
by JAX's own monitoring event for cache hits, counted per thread (`_HITS`). A file that
fails to load is ignored (the export path runs, as without it). These files are pickles
that run code when loaded, like JAX's cache entries: the cache folder is trusted as the
user's own.

A program that cannot be exported (one that calls back into Python) is traced in every
process, as a plain ``jax.jit`` would be.

Structures compile concurrently when called from several threads (the calibration runs
each group of references in its own thread), but **tracing is serialised** (`_TRACING`):
tracing is Python and holds the interpreter lock anyway, while XLA's compilation releases
it. Interleaved, two traces both finish late and only then compile; one after the other,
the first compiles while the second traces, which for the joint calibration study's two
structures takes about two thirds of the interleaved time (``benchmarks/RESULTS.md``,
"Numbers behind the source").
"""

import functools
import hashlib
import importlib.metadata
import os
import pathlib
import pickle
import platform
import tempfile
import threading
from collections.abc import Callable
from typing import Any

import equinox as eqx
import jax

from ._cache import eqx_on_error

_PACKAGES = ("jax", "jaxlib", "diffrax", "equinox", "lineax")
#: Held while tracing and lowering (not while XLA compiles): see the module docstring.
_TRACING = threading.Lock()
#: Per thread: how often JAX's persistent cache served a compile (``_HITS.n``), so that
#: `compile_cached` knows a fresh executable from one read back from that cache.
_HITS = threading.local()


def _count_hits(event: str, *args, **kwargs) -> None:
    if event == "/jax/compilation_cache/cache_hits":
        _HITS.n = getattr(_HITS, "n", 0) + 1


jax.monitoring.register_event_listener(_count_hits)


_ENVIRONMENT_LOCK = threading.Lock()


def _environment_key() -> str:
    """What, besides the program's own structure, decides what tracing produces (computed
    once per process: a caller while another thread computes it waits for that result).
    Reading and hashing mole_jax's sources takes a noticeable part of a sweep's start, so
    a sweep starts it in a thread while its members are validated (`prefetch_keys`)."""
    with _ENVIRONMENT_LOCK:
        return _environment_key_uncached()


def prefetch_keys() -> None:
    """Compute `_environment_key` in a daemon thread (for a compile soon to come)."""
    threading.Thread(target=_environment_key, name="mole_jax-keys", daemon=True).start()


@functools.cache
def _environment_key_uncached() -> str:
    root = pathlib.Path(__file__).resolve().parent
    digest = hashlib.sha256()
    for path in sorted(root.rglob("*.py")):
        digest.update(str(path.relative_to(root)).encode())
        digest.update(path.read_bytes())
    versions = []
    for name in _PACKAGES:
        try:
            versions.append(f"{name}={importlib.metadata.version(name)}")
        except importlib.metadata.PackageNotFoundError:
            versions.append(f"{name}=?")
    settings = (
        f"x64={jax.config.jax_enable_x64}",
        f"promotion={jax.config.jax_numpy_dtype_promotion}",
        f"eqx_on_error={eqx_on_error()}",
        f"backend={jax.default_backend()}",
        f"devices={jax.device_count()}",
    )
    return "|".join([digest.hexdigest(), *versions, *settings])


def _export_dir() -> pathlib.Path | None:
    cache = jax.config.jax_compilation_cache_dir
    return None if not cache else pathlib.Path(cache) / "exported"


def _executable_dir() -> pathlib.Path | None:
    folder = _export_dir()
    return None if folder is None else folder.parent / "executables"


@functools.cache
def _cpu_key() -> str:
    """The CPU an executable is built for: its model and feature flags (Linux), else what
    `platform` knows."""
    try:
        with open("/proc/cpuinfo") as f:
            lines = f.read().split("\n\n")[0].splitlines()
        wanted = ("model name", "flags", "Features", "CPU implementer", "CPU part")
        found = [line for line in lines if line.split(":")[0].strip() in wanted]
        if found:
            return "|".join(found)
    except OSError:
        pass
    return f"{platform.machine()}|{platform.processor()}"


def _machine_key(devices) -> str:
    """What a compiled executable depends on beyond its program: see the module
    docstring. ``XLA_FLAGS`` too: it sets XLA's defaults (an optimisation level, say),
    so an executable built under other flags is other code (JAX's own cache keys it
    likewise)."""
    client = devices[0].client
    return "|".join(
        [
            client.platform,
            client.platform_version,
            _cpu_key(),
            repr([(d.platform, d.id) for d in devices]),
            " ".join(sorted(os.environ.get("XLA_FLAGS", "").split())),
        ]
    )


def _key(description: list[str], specs) -> str:
    text = "\n".join([*description, _environment_key(), repr(specs)])
    return hashlib.sha256(text.encode()).hexdigest()[:32]


def _write_atomically(path: pathlib.Path, data: bytes) -> None:
    """``data`` into ``path`` by a temporary file renamed over it (concurrent processes
    never see half a file); nothing where the folder is read-only."""
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=path.name, suffix=".tmp")
        try:
            with os.fdopen(fd, "wb") as f:
                f.write(data)
            os.replace(tmp, path)
        finally:
            if os.path.exists(tmp):
                os.unlink(tmp)
    except OSError:
        pass  # a read-only cache: this process still runs what it compiled


class Program:
    """``fn(*args)`` compiled once per structure of ``args`` (see the module docstring).

    **Arguments:**

    - `fn`: a pure function of pytrees (arrays as data; everything else structure).
    - `name`: names the exported files (and messages).
    - `compiler_options`: XLA options for its compilation.
    """

    def __init__(self, fn: Callable, name: str, compiler_options: dict | None = None):
        self.fn = fn
        self.name = name
        self.compiler_options = dict(compiler_options or {})
        self.compilations = 0  # compiles in this process (new structures)
        self.loaded = 0  # of which an earlier process traced (an export or executable)
        self.executables = 0  # of which an earlier process compiled (an executable)
        self._compiled: dict[Any, Callable] = {}
        self._locks: dict[Any, threading.Lock] = {}  # one per structure being compiled
        self._lock = threading.Lock()  # guards the two dicts
        functools.update_wrapper(self, fn)

    def structures(self) -> list[tuple]:
        """The shapes and dtypes of the array arguments of each structure compiled in
        this process (flattened, in argument order)."""
        return [key[-1] for key in self._compiled]

    def __call__(self, *args):
        leaves, static, key = self._split(args)
        compiled = self._compiled.get(key)
        if compiled is None:
            with self._lock:
                lock = self._locks.setdefault(key, threading.Lock())
            with lock:
                compiled = self._compiled.get(key)
                if compiled is None:
                    compiled = self._compile(leaves, static)
                    with self._lock:
                        self._compiled[key] = compiled
        return compiled(*leaves)

    def _split(self, args):
        dynamic, static = eqx.partition(args, eqx.is_array)
        leaves, treedef = jax.tree.flatten(dynamic)
        static_leaves, static_def = jax.tree.flatten(static)
        avals = tuple((tuple(x.shape), str(x.dtype)) for x in leaves)
        return leaves, (treedef, static), (treedef, static_def, tuple(static_leaves), avals)

    def _compile(self, leaves, static):
        treedef, static_tree = static

        def flat(*dyn_leaves):
            # Flat arguments, the output as it is: an exported program keeps the output's
            # structure (containers of arrays), not the arguments' (equinox modules).
            return self.fn(*eqx.combine(jax.tree.unflatten(treedef, dyn_leaves), static_tree))

        specs = [jax.ShapeDtypeStruct(x.shape, x.dtype) for x in leaves]
        description = [
            f"{self.fn.__module__}.{self.fn.__qualname__}",
            str(treedef),
            repr(jax.tree.flatten(static_tree)),
        ]
        executable, source = compile_cached(
            jax.jit(flat),
            specs,
            self.name,
            description,
            jax.devices()[:1],
            self.compiler_options,
        )
        self.compilations += 1
        self.loaded += source != "traced"
        self.executables += source == "executable"
        return executable


def exported(jitted, specs, name: str, description: list[str]):
    """``jitted`` exported for the arguments ``specs`` (pytrees of
    ``jax.ShapeDtypeStruct``, shardings included), read from ``<cache>/exported/`` if an
    earlier process wrote it under the same key, else traced and written there. The key
    hashes ``description`` (what identifies the function and the structure it closes
    over), ``specs`` and `_environment_key`. Returns ``(exported, loaded)``; ``(None,
    False)`` where the cache is off or the program cannot be exported."""
    folder = _export_dir()
    if folder is None:
        return None, False
    path = folder / f"{name}-{_key(description, specs)}.jaxexport"
    if path.exists():
        try:
            return jax.export.deserialize(bytearray(path.read_bytes())), True
        except Exception:  # noqa: BLE001 (a damaged file: trace afresh, rewrite it)
            pass
    try:
        found = jax.export.export(jitted)(*specs)
        data = found.serialize()
    except Exception:  # noqa: BLE001 (not exportable, e.g. a host callback)
        return None, False
    _write_atomically(path, data)
    return found, False


def compile_cached(
    jitted, specs, name: str, description: list[str], devices, compiler_options: dict | None = None
):
    """``jitted`` compiled for ``specs`` (as `exported`) on ``devices`` (those of the
    specs' shardings, in order), by the cheapest way the cache allows: the executable an
    earlier process kept, else the export lowered and compiled (XLA's compile served by
    JAX's persistent cache where it can), else traced. Returns ``(compiled, source)``,
    ``source`` one of ``"executable"``, ``"exported"`` (an earlier process traced it) or
    ``"traced"``. See the module docstring, "Executables"."""
    devices = list(devices)
    folder = _executable_dir()
    path = None
    if folder is not None:
        key = _key(
            [*description, repr(sorted((compiler_options or {}).items())), _machine_key(devices)],
            specs,
        )
        path = folder / f"{name}-{key}.xlaexec"
        if path.exists():
            try:
                from jax.experimental import serialize_executable

                payload, in_tree, out_tree = pickle.loads(path.read_bytes())
                compiled = serialize_executable.deserialize_and_load(
                    payload,
                    in_tree,
                    out_tree,
                    backend=devices[0].client,
                    execution_devices=devices,
                )
                return compiled, "executable"
            except Exception:  # noqa: BLE001 (damaged, or not for this jaxlib: compile)
                pass
    with _TRACING:
        found, loaded = exported(jitted, specs, name, description)
        call = jitted if found is None else jax.jit(found.call)
        lowered = call.lower(*specs)
    hits = getattr(_HITS, "n", 0)
    compiled = lowered.compile(compiler_options or None)
    if path is not None and found is not None and getattr(_HITS, "n", 0) == hits:
        try:
            from jax.experimental import serialize_executable

            data = pickle.dumps(serialize_executable.serialize(compiled))
        except Exception:  # noqa: BLE001 (not serialisable on this backend: no file)
            data = None
        if data is not None:
            _write_atomically(path, data)
    return compiled, "exported" if loaded else "traced"
