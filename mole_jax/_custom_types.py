"""Type aliases used across mole_jax (jaxtyping)."""

from typing import TypeAlias

from jaxtyping import Array, ArrayLike, Bool, Float, Int

#: A scalar float, as a JAX array or anything that converts to one.
Scalar: TypeAlias = Float[Array, ""]
ScalarLike: TypeAlias = Float[ArrayLike, ""] | float | int
#: The integrated state, a flat vector (its components: ``mole_jax.STATE_NAMES``).
StateVector: TypeAlias = Float[Array, " n_state"]
Vector3: TypeAlias = Float[Array, "3"]
Times: TypeAlias = Float[Array, " n_times"]
BoolScalar: TypeAlias = Bool[Array, ""]
IntScalar: TypeAlias = Int[Array, ""]

__all__ = [
    "Array",
    "ArrayLike",
    "BoolScalar",
    "IntScalar",
    "Scalar",
    "ScalarLike",
    "StateVector",
    "Times",
    "Vector3",
]
