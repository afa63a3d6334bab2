"""One XLA CPU device per usable core, by default.

XLA's CPU backend shows one device however many cores the machine has, and a computation
placed on one device runs its while-loops on one thread: a sweep would use one core. JAX
splits the CPU into ``N`` devices when told before its backend starts
(``jax_num_cpu_devices``, or ``XLA_FLAGS=--xla_force_host_platform_device_count=N``), and
`mole_jax.sweep` shards each chunk over ``jax.devices()``. So `mole_jax.setup` (which the
``mole-jax`` command calls; importing mole_jax does not) asks for one CPU device per core
this process may run on (``os.sched_getaffinity``), unless:

- ``MOLE_JAX_CPU_DEVICES=N`` is set: ``N`` devices (``1`` keeps JAX's single device);
- the user already chose (``XLA_FLAGS`` names the device count, or ``JAX_NUM_CPU_DEVICES``
  / ``jax.config.update("jax_num_cpu_devices", ...)`` was set);
- JAX's backend is already running (the device count can no longer change; nothing is done).

Single runs (`mole_jax.simulate`) are unaffected: they run on the default device.
"""

import os
import warnings

#: Environment variable: number of XLA CPU devices (overrides the core count).
ENV_VAR = "MOLE_JAX_CPU_DEVICES"
_XLA_FLAG = "--xla_force_host_platform_device_count"


def usable_cores() -> int:
    """The number of cores this process may run on (its CPU affinity), at least 1."""
    try:
        return max(len(os.sched_getaffinity(0)), 1)
    except AttributeError:  # not on Linux
        return os.cpu_count() or 1


def _requested() -> int | None:
    """``MOLE_JAX_CPU_DEVICES`` as a positive integer, or None if unset or invalid."""
    raw = os.environ.get(ENV_VAR, "").strip()
    if not raw:
        return None
    try:
        n = int(raw)
    except ValueError:
        n = 0
    if n < 1:
        warnings.warn(
            f"{ENV_VAR}={raw!r} is not a positive integer; using one device per core",
            stacklevel=3,
        )
        return None
    return n


def configure_cpu_devices(n: int | None = None) -> int | None:
    """Ask JAX for ``n`` CPU devices, by default one per usable core (see the module
    docstring; ``n`` wins over the environment).

    Call before JAX's backend starts (`mole_jax.setup` does). An explicit ``n`` that comes
    too late is a warning.
    **Returns:** the device count asked for, or None if it left JAX's choice alone.
    """
    import jax

    explicit = n is not None
    requested = n if explicit else _requested()
    if not explicit and requested is None:
        user_chose = _XLA_FLAG in os.environ.get("XLA_FLAGS", "")
        user_chose = user_chose or getattr(jax.config, "jax_num_cpu_devices", -1) >= 0
        if user_chose:
            return None
    n = requested if requested is not None else usable_cores()
    try:
        jax.config.update("jax_num_cpu_devices", n)
    except RuntimeError:  # the backend is already running: too late to change
        if explicit and len(jax.devices("cpu")) != n:
            warnings.warn(
                f"setup: cpu_devices={n} comes too late: JAX has started with "
                f"{len(jax.devices('cpu'))} CPU device(s); call mole_jax.setup() before "
                "any JAX computation",
                stacklevel=3,
            )
        return None
    except (AttributeError, KeyError):  # a JAX without the option: its XLA flag
        flags = os.environ.get("XLA_FLAGS", "")
        if _XLA_FLAG in flags:
            return None
        os.environ["XLA_FLAGS"] = f"{flags} {_XLA_FLAG}={n}".strip()
    return n
