"""Small numerical helpers shared by the modules."""

import jax
import jax.numpy as jnp

from ._custom_types import Array, ArrayLike


def as_float(x: ArrayLike) -> Array:
    """Converter for float fields: a JAX array of the default float dtype.

    Fields stored as arrays (not Python floats) are traced by ``eqx.filter_jit``, so a
    new value reuses the compiled computation instead of recompiling.
    """
    return jnp.asarray(x, dtype=jnp.result_type(float))


def safe_sinc(phi: Array) -> Array:
    """``sin(phi)/phi``, with a Taylor branch near 0 whose input is made safe first."""
    small = jnp.abs(phi) < 1e-4
    phi_safe = jnp.where(small, 1.0, phi)
    return jnp.where(small, 1.0 - phi**2 / 6.0, jnp.sin(phi_safe) / phi_safe)


def safe_cosc(phi: Array) -> Array:
    """``(1 - cos(phi))/phi``, with a Taylor branch near 0 whose input is made safe first."""
    small = jnp.abs(phi) < 1e-4
    phi_safe = jnp.where(small, 1.0, phi)
    return jnp.where(small, phi / 2.0 - phi**3 / 24.0, (1.0 - jnp.cos(phi_safe)) / phi_safe)


def rotate_to_body(theta: Array, vx: Array, vy: Array) -> tuple[Array, Array]:
    """Body-axis components ``T(theta)^T v`` of a global vector (docs/model.md section 1, Eq. 3)."""
    c, s = jnp.cos(theta), jnp.sin(theta)
    return c * vx + s * vy, -s * vx + c * vy


def rotate_to_global(theta: Array, bx: Array, by: Array) -> tuple[Array, Array]:
    """Global components ``T(theta) b`` of a body-axis vector (Eq. 3)."""
    c, s = jnp.cos(theta), jnp.sin(theta)
    return c * bx - s * by, s * bx + c * by


def is_concrete(x) -> bool:
    """Whether ``x`` holds a value (not a tracer), so it can be checked in Python."""
    return not isinstance(x, jax.core.Tracer)
