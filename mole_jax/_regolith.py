"""Regolith: stiffness profiles, projections onto the body axes, friction (Section 2.3)."""

import abc
from typing import ClassVar, Literal

import equinox as eqx
import jax
import jax.numpy as jnp

from ._custom_types import Array, ArrayLike
from ._misc import as_float, is_concrete

#: Named gravities, m/s^2 (docs/model.md section 3). The paper's "1/6 g" is ``9.80665 / 6``.
GRAVITY: dict[str, float] = {"earth": 9.80665, "moon": 1.62, "mars": 3.71}

Memory = Literal["incremental", "total"]


# --------------------------------------------------------------------------------------
# Stiffness profiles k1(x), k2(x)
# --------------------------------------------------------------------------------------


class AbstractProfile(eqx.Module):
    """A depth profile of the axial and lateral soil stiffness ``k1(x), k2(x)``, N/m.

    ``x`` is the depth of the rotation centre ``S`` (m, positive downwards).
    """

    @abc.abstractmethod
    def stiffness(self, x: Array) -> tuple[Array, Array]:
        """``(k1(x), k2(x))`` in N/m."""

    @abc.abstractmethod
    def reference_stiffness(self, length: Array) -> tuple[Array, Array]:
        """The ``(k1, k2)`` used for the scales of Section 2.4 (``t1``, ``Pbar``, ...)."""


class ConstantProfile(AbstractProfile):
    """Uniform soil: ``k1``, ``k2`` at all depths (Fig. 4 "Constant"). N/m."""

    k1: Array = eqx.field(converter=as_float, default=10.0)
    k2: Array = eqx.field(converter=as_float, default=5.0)

    def __check_init__(self):
        _check_nonnegative("TabulatedProfile.k1", self.k1)
        _check_nonnegative("TabulatedProfile.k2", self.k2)

    def stiffness(self, x):
        ones = jnp.ones_like(x)
        return self.k1 * ones, self.k2 * ones

    def reference_stiffness(self, length):
        """The constant values themselves."""
        return self.k1, self.k2


class LayeredProfile(AbstractProfile):
    """Horizontal layers of constant stiffness (Eq. 12; the paper's case is Eq. 25).

    Layer ``i`` holds for ``d_{i-1} <= x < d_i``: above the first interface the first
    layer's value, below the last the last's. With ``transition_width = 0`` (default) the
    profile is exactly Eq. 12's step; with ``w > 0`` each step is blended by a logistic
    ``sigma((x - d_i)/w)``, so that gradients with respect to interface depths exist.

    **Arguments:**

    - `interfaces`: ``d_1 < d_2 < ...``, m, shape ``(n - 1,)``.
    - `k1`, `k2`: the ``n`` layer values, N/m.
    - `transition_width`: ``w``, m (default 0: sharp).
    """

    interfaces: Array = eqx.field(converter=as_float)
    k1: Array = eqx.field(converter=as_float)
    k2: Array = eqx.field(converter=as_float)
    transition_width: Array = eqx.field(converter=as_float, default=0.0)

    def __check_init__(self):
        d = self.interfaces
        if d.ndim != 1 or self.k1.ndim != 1 or self.k2.ndim != 1:
            raise ValueError("LayeredProfile: interfaces, k1 and k2 must be 1-D arrays")
        if self.k1.shape[0] != d.shape[0] + 1 or self.k2.shape[0] != d.shape[0] + 1:
            raise ValueError(
                f"LayeredProfile: k1 and k2 need one value per layer: {d.shape[0] + 1} for "
                f"{d.shape[0]} interfaces, got {self.k1.shape[0]} and {self.k2.shape[0]}"
            )
        if is_concrete(d) and d.shape[0] > 1 and not bool(jnp.all(jnp.diff(d) > 0)):
            raise ValueError(f"LayeredProfile.interfaces must be strictly increasing, got {d}")
        _check_nonnegative("LayeredProfile.k1", self.k1)
        _check_nonnegative("LayeredProfile.k2", self.k2)
        _check_nonnegative("LayeredProfile.transition_width", self.transition_width)

    def _profile(self, values: Array, x: Array) -> Array:
        w = self.transition_width
        smooth = w > 0
        w_safe = jnp.where(smooth, w, 1.0)
        u = (x[..., None] - self.interfaces) / w_safe
        sharp = (x[..., None] >= self.interfaces).astype(u.dtype)
        step = jnp.where(smooth, jax.nn.sigmoid(u), sharp)
        return values[0] + jnp.sum(step * jnp.diff(values), axis=-1)

    def stiffness(self, x):
        return self._profile(self.k1, x), self._profile(self.k2, x)

    def reference_stiffness(self, length):
        """The top layer's values (the soil the run starts in)."""
        return self.k1[0], self.k2[0]


class LinearProfile(AbstractProfile):
    """Stiffness growing linearly with depth, ``k = delta x`` (Eq. 13), 0 above the surface.

    **Arguments:**

    - `slope_axial`: ``delta_a``, N/m^2.
    - `slope_lateral`: ``delta_l``, N/m^2.
    """

    slope_axial: Array = eqx.field(converter=as_float, default=1.0)
    slope_lateral: Array = eqx.field(converter=as_float, default=0.5)

    def __check_init__(self):
        _check_nonnegative("soil.slope_axial", self.slope_axial)
        _check_nonnegative("soil.slope_lateral", self.slope_lateral)

    def stiffness(self, x):
        depth = jnp.maximum(x, 0.0)
        return self.slope_axial * depth, self.slope_lateral * depth

    def reference_stiffness(self, length):
        """The stiffness one body length deep, ``delta L_B`` (the surface value is 0)."""
        return self.slope_axial * length, self.slope_lateral * length


class TabulatedProfile(AbstractProfile):
    """A measured profile, interpolated linearly in depth, held constant beyond its ends.

    **Arguments:**

    - `depth`: increasing depths, m.
    - `k1`, `k2`: stiffness at those depths, N/m.
    """

    depth: Array = eqx.field(converter=as_float)
    k1: Array = eqx.field(converter=as_float)
    k2: Array = eqx.field(converter=as_float)

    def __check_init__(self):
        if not (self.depth.ndim == self.k1.ndim == self.k2.ndim == 1):
            raise ValueError("TabulatedProfile: depth, k1 and k2 must be 1-D arrays")
        if not (self.depth.shape == self.k1.shape == self.k2.shape):
            raise ValueError(
                "TabulatedProfile: depth, k1 and k2 must have the same length, got "
                f"{self.depth.shape[0]}, {self.k1.shape[0]}, {self.k2.shape[0]}"
            )
        if self.depth.shape[0] < 2:
            raise ValueError("TabulatedProfile.depth needs at least 2 points")
        if is_concrete(self.depth) and not bool(jnp.all(jnp.diff(self.depth) > 0)):
            raise ValueError(
                f"TabulatedProfile.depth must be strictly increasing, got {self.depth}"
            )
        _check_nonnegative("TabulatedProfile.k1", self.k1)
        _check_nonnegative("TabulatedProfile.k2", self.k2)

    def stiffness(self, x):
        return jnp.interp(x, self.depth, self.k1), jnp.interp(x, self.depth, self.k2)

    def reference_stiffness(self, length):
        """The tabulated values one body length deep."""
        return self.stiffness(jnp.asarray(length))


# --------------------------------------------------------------------------------------
# Projections onto the body axes (Eqs. 14, 15)
# --------------------------------------------------------------------------------------


class AbstractProjection(eqx.Module):
    """How the global stiffnesses ``k1, k2`` act along the body axes at inclination theta."""

    name: ClassVar[str]

    @abc.abstractmethod
    def __call__(self, k1: Array, k2: Array, theta: Array) -> tuple[Array, Array]:
        """``(k1e, k2e)``, N/m."""


class PaperProjection(AbstractProjection):
    """Eqs. 14-15 as published: ``k1e = k1 cos - k2 sin``, ``k2e = k2 cos + k1 sin``.

    Note that this form is odd in ``theta``: steering to -y sees different stiffness from
    steering to +y, and ``k1e < 0`` beyond ``theta = atan(k1/k2)``. It is the default
    because it is the paper's; `TensorProjection` is the physically consistent option.
    """

    name: ClassVar[str] = "paper"

    def __call__(self, k1, k2, theta):
        c, s = jnp.cos(theta), jnp.sin(theta)
        return k1 * c - k2 * s, k2 * c + k1 * s


class TensorProjection(AbstractProjection):
    """The rotated stiffness tensor's diagonal: ``k1e = k1 cos^2 + k2 sin^2``,
    ``k2e = k1 sin^2 + k2 cos^2`` (extension). Even in ``theta`` and never negative."""

    name: ClassVar[str] = "tensor"

    def __call__(self, k1, k2, theta):
        c2, s2 = jnp.cos(theta) ** 2, jnp.sin(theta) ** 2
        return k1 * c2 + k2 * s2, k1 * s2 + k2 * c2


PROJECTIONS: dict[str, type[AbstractProjection]] = {
    "paper": PaperProjection,
    "tensor": TensorProjection,
}


# --------------------------------------------------------------------------------------
# The regolith as a whole
# --------------------------------------------------------------------------------------


class Regolith(eqx.Module):
    """The formation the robot moves through (Sections 2.3, 3, 4.4; docs/model.md sections 3-4).

    **Arguments:**

    - `profile`: the stiffness profile (`ConstantProfile`, `LayeredProfile`,
      `LinearProfile`, `TabulatedProfile`).
    - `projection`: `PaperProjection()` (default, Eqs. 14-15) or `TensorProjection()`.
    - `memory`: ``"incremental"`` (default) or ``"total"`` (docs/model.md section 4); static.
    - `friction`: skin-friction coefficient ``mu`` (default 0.1, Eq. 9).
    - `density`: bulk density ``rho``, kg/m^3 (default 1500).
    - `gravity`: ``g``, m/s^2 (default the Moon's, 1.62).
    """

    profile: AbstractProfile = eqx.field(default_factory=ConstantProfile)
    projection: AbstractProjection = eqx.field(default_factory=PaperProjection)
    memory: Memory = eqx.field(static=True, default="incremental")
    friction: Array = eqx.field(converter=as_float, default=0.1)
    density: Array = eqx.field(converter=as_float, default=1500.0)
    gravity: Array = eqx.field(converter=as_float, default=GRAVITY["moon"])

    def __check_init__(self):
        if self.memory not in ("incremental", "total"):
            raise ValueError(
                f"Regolith.memory must be 'incremental' or 'total', got {self.memory!r}"
            )
        _check_nonnegative("Regolith.friction", self.friction)
        _check_nonnegative("Regolith.density", self.density)
        _check_nonnegative("Regolith.gravity", self.gravity)

    def friction_stiffness(self, radius: Array, length: Array) -> Array:
        """``k_f = mu rho g pi R L_B``, N/m: Eq. 9's friction ``f = k_f s_x``."""
        return self.friction * self.density * self.gravity * jnp.pi * radius * length

    def effective(self, x: Array, theta: Array) -> tuple[Array, Array]:
        """``(k1e, k2e)`` at depth ``x`` and inclination ``theta`` (Eqs. 14-15), N/m."""
        k1, k2 = self.profile.stiffness(x)
        return self.projection(k1, k2, theta)


def _check_nonnegative(key: str, value: ArrayLike) -> None:
    if is_concrete(value) and not bool(jnp.all(jnp.asarray(value) >= 0)):
        raise ValueError(f"{key} must be >= 0, got {value}")
