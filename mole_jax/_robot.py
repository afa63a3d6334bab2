"""The robot: a rigid rod (paper Section 2.1, Table 1)."""

import equinox as eqx
import jax.numpy as jnp

from ._custom_types import Array
from ._misc import as_float, is_concrete


class Robot(eqx.Module):
    """A rigid cylindrical rod of uniform mass (Table 1).

    All fields are SI and differentiable. The rotation centre ``S`` sits at distance
    ``a`` from the front (deeper) end and ``b`` from the rear end, with ``a + b = L_B``
    and ``a / b = a_over_b``.

    **Arguments:**

    - `mass`: ``m``, kg (default 1).
    - `length`: ``L_B``, m (default 1).
    - `diameter`: ``2R``, m (default 0.08).
    - `lateral_arm`: ``l_F``, arm of the lateral thrust about ``S``, m (default 0.8).
    - `a_over_b`: rotation-centre ratio ``a/b`` (default 0.25).
    """

    mass: Array = eqx.field(converter=as_float, default=1.0)
    length: Array = eqx.field(converter=as_float, default=1.0)
    diameter: Array = eqx.field(converter=as_float, default=0.08)
    lateral_arm: Array = eqx.field(converter=as_float, default=0.8)
    a_over_b: Array = eqx.field(converter=as_float, default=0.25)

    def __check_init__(self):
        # Concrete values are checked here; traced ones (under vmap/grad) are checked by
        # the config loader, which is the boundary where users give them.
        for name in ("mass", "length", "diameter", "lateral_arm", "a_over_b"):
            value = getattr(self, name)
            if is_concrete(value) and not bool(jnp.all(value > 0)):
                raise ValueError(f"Robot.{name} must be > 0, got {value}")

    @property
    def radius(self) -> Array:
        """``R``, m."""
        return self.diameter / 2

    @property
    def b(self) -> Array:
        """Distance from ``S`` to the rear (top) end, ``b = L_B / (1 + a/b)``, m."""
        return self.length / (1 + self.a_over_b)

    @property
    def a(self) -> Array:
        """Distance from ``S`` to the front (bottom) end, ``a = L_B - b``, m."""
        return self.length - self.b

    @property
    def lever_integral(self) -> Array:
        """``(a^3 + b^3) / (3 L_B)``, m^2: ``J_0 / m`` (Eq. 6) and ``G_re / k2e`` (Eq. 18)."""
        return (self.a**3 + self.b**3) / (3 * self.length)

    @property
    def inertia(self) -> Array:
        """``J_0 = m (a^3 + b^3) / (3 L_B)``, kg m^2 (Eq. 6)."""
        return self.mass * self.lever_integral
