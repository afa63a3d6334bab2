"""Transforms between a parameter's natural value ``p`` and the unconstrained ``u`` the
optimisers move.

With lower bound ``lo`` and no upper bound:

- ``"log"`` (default): ``p = lo + exp(u)``;
- ``"softplus"``: ``p = lo + p_ref softplus(u)`` with ``p_ref = p_0 - lo`` (the starting
  offset, so that ``u`` is dimensionless).

With a finite upper bound ``hi`` (either transform): ``"loglogistic"`` where ``lo > 0``,
``log p = log lo + (log hi - log lo) sigmoid(u)``; ``"logistic"`` where ``lo <= 0``, ``p =
lo + (hi - lo) sigmoid(u)``.

Sensor parameters (a reference's time offset and channel biases, `_parameters`) may have
either sign: a bias, unbounded, is ``"linear"``, ``p = p_ref u`` with ``p_ref`` its
channel's scale; an offset, bounded, is ``"logistic"``.
"""

import math
from collections.abc import Sequence

import jax
import jax.numpy as jnp
import numpy as np

#: The transforms a user may ask for (bounded ones follow from the bounds; ``"linear"``
#: is the sensor biases').
TRANSFORMS = ("log", "softplus")


def resolved_kind(transform: str, lo: float, hi: float) -> str:
    """The transform used for a component: the asked one, unless bounded above."""
    if not math.isfinite(hi):
        return transform
    return "loglogistic" if lo > 0 else "logistic"


def to_natural(u, kinds: Sequence[str], lo, hi, ref):
    """``p(u)`` (traceable); ``lo, hi, ref`` per component (``hi`` is ignored where
    unbounded)."""
    out = []
    for j, kind in enumerate(kinds):
        if kind == "logistic":
            out.append(lo[j] + (hi[j] - lo[j]) * jax.nn.sigmoid(u[j]))
        elif kind == "loglogistic":
            log_lo, log_hi = jnp.log(lo[j]), jnp.log(hi[j])
            out.append(jnp.exp(log_lo + (log_hi - log_lo) * jax.nn.sigmoid(u[j])))
        elif kind == "softplus":
            out.append(lo[j] + ref[j] * jax.nn.softplus(u[j]))
        elif kind == "linear":
            out.append(ref[j] * u[j])
        else:
            out.append(lo[j] + jnp.exp(u[j]))
    return jnp.stack(out)


def from_natural(p: np.ndarray, kinds: Sequence[str], lo, hi, ref) -> np.ndarray:
    """``u(p)``, the inverse of `to_natural` (on the host)."""
    u = np.empty(len(p))
    for j, kind in enumerate(kinds):
        if kind == "logistic":
            f = (p[j] - lo[j]) / (hi[j] - lo[j])
            u[j] = math.log(f / (1 - f))
        elif kind == "loglogistic":
            f = math.log(p[j] / lo[j]) / math.log(hi[j] / lo[j])
            u[j] = math.log(f / (1 - f))
        elif kind == "softplus":
            y = (p[j] - lo[j]) / ref[j]
            u[j] = y + math.log(-math.expm1(-y))
        elif kind == "linear":
            u[j] = p[j] / ref[j]
        else:
            u[j] = math.log(p[j] - lo[j])
    return u
