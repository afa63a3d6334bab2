"""Programs compiled once per structure, traced once per machine.

JAX's persistent compilation cache (`_cache`) spares a new process XLA's compilation,
but not JAX's tracing and lowering, which for a solve differentiated in forward mode is
5-15 s of Python on the 2-core reference machine (the calibration's Jacobian of two
references: about 10 s to trace against 0.1 s to run). `Program` wraps a pure function so
that:

- it is compiled once per **structure**: the tree structure, shapes and dtypes of its
  array arguments and the values of everything else (static fields of equinox modules,
  solver choices). New values of the arrays never recompile (``Program.compilations``
  counts the compiles, as ``eqx.debug.assert_max_traces`` counts traces);
- it can be compiled with XLA options (``compiler_options``, e.g.
  ``{"xla_backend_optimization_level": 1}``: for the calibration's Jacobian this halves
  XLA's compile time at no measurable cost in run time, see
  ``benchmarks/bench_calibration.py``);
- where the persistent cache is on, the traced program is **exported**
  (``jax.export``, StableHLO) into ``<cache>/exported/`` under a key that covers the
  function, the structure, mole_jax's source files, the versions of jax, jaxlib,
  diffrax, equinox and lineax, and the JAX settings that change tracing (x64, dtype
  promotion, ``EQX_ON_ERROR``). A later process with the same key deserialises it instead
  of tracing, and XLA's compile of it is served by the persistent cache. A key that
  differs in anything traces afresh: a stale export is never used. Files are written
  atomically (temporary name, then rename), so concurrent processes (Dask workers) can
  share the directory. Deleting it is always safe.

A program that cannot be exported (one that calls back into Python) is traced in every
process, as a plain ``jax.jit`` would be.

Structures compile concurrently when called from several threads (the calibration runs
each group of references in its own thread), but **tracing is serialised** (`_TRACING`):
tracing is Python and holds the interpreter lock anyway, while XLA's compilation releases
it. Interleaved, two traces both finish late and only then compile; one after the other,
the first compiles while the second traces. Measured on the 2-core machine, cold, for the
joint calibration study's two structures (traces 7.5 s and 4.2 s, compiles 11.5 s and
5.3 s): 30 s interleaved under one lock, about 20 s serialised tracing with concurrent
compiles.
"""

import functools
import hashlib
import importlib.metadata
import os
import pathlib
import tempfile
import threading
from collections.abc import Callable
from typing import Any

import equinox as eqx
import jax

_PACKAGES = ("jax", "jaxlib", "diffrax", "equinox", "lineax")
#: Held while tracing and lowering (not while XLA compiles): see the module docstring.
_TRACING = threading.Lock()


@functools.cache
def _environment_key() -> str:
    """What, besides the program's own structure, decides what tracing produces."""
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
        f"eqx_on_error={os.environ.get('EQX_ON_ERROR', '')}",
        f"backend={jax.default_backend()}",
        f"devices={jax.device_count()}",
    )
    return "|".join([digest.hexdigest(), *versions, *settings])


def _export_dir() -> pathlib.Path | None:
    cache = jax.config.jax_compilation_cache_dir
    return None if not cache else pathlib.Path(cache) / "exported"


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
        self.loaded = 0  # of which were exported by an earlier process (no tracing)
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
        with _TRACING:
            exported = self._exported(flat, specs, treedef, static_tree)
            call = flat if exported is None else exported.call
            lowered = jax.jit(call).lower(*specs)
        executable = lowered.compile(self.compiler_options or None)
        self.compilations += 1
        return executable

    def _exported(self, flat, specs, treedef, static_tree):
        """The exported program (`exported`), keyed by this function and structure."""
        description = [
            f"{self.fn.__module__}.{self.fn.__qualname__}",
            str(treedef),
            repr(jax.tree.flatten(static_tree)),
            repr(sorted(self.compiler_options.items())),
        ]
        found, loaded = exported(jax.jit(flat), specs, self.name, description)
        self.loaded += loaded
        return found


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
    text = "\n".join([*description, _environment_key(), repr(specs)])
    key = hashlib.sha256(text.encode()).hexdigest()[:32]
    path = folder / f"{name}-{key}.jaxexport"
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
    try:
        folder.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(dir=folder, prefix=path.name, suffix=".tmp")
        with os.fdopen(fd, "wb") as f:
            f.write(data)
        os.replace(tmp, path)
    except OSError:
        pass  # a read-only cache: this process still runs what it traced
    return found, False
