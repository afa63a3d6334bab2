"""``__version__``: the installed distribution's version, in a module of its own so that
modules recording it (summaries, datasets, reports) need not import the package root."""

import importlib.metadata as _metadata

try:
    __version__ = _metadata.version("mole_jax")
except _metadata.PackageNotFoundError:  # a source tree that was never installed
    __version__ = "0+unknown"
