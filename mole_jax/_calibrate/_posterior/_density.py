"""The posterior's log density (traced): the prior in the sampler's ``u`` (`log_prior_u`),
the Gaussian likelihood of the whitened ``z`` (`Target`), and its guard against failed
runs (`guarded`). The package docstring states the model."""

from collections.abc import Callable, Sequence

import diffrax
import equinox as eqx
import jax
import jax.numpy as jnp

from .._problem import Objective
from ._options import U_BOX


def log_prior_u(u, kinds: Sequence[str]):
    """Log prior density in the unconstrained ``u`` (prior on ``p`` times ``|dp/du|``),
    summed over components; normalised for the bounded transforms."""
    total = jnp.zeros((), u.dtype)
    for j, kind in enumerate(kinds):
        if kind in ("logistic", "loglogistic"):
            # Uniform in p (logistic) or log p (loglogistic) on [lo, hi]: the standard
            # logistic density in u.
            total = total + jax.nn.log_sigmoid(u[j]) + jax.nn.log_sigmoid(-u[j])
        elif kind == "softplus":
            # Flat in log(p - lo) = log ref + log softplus(u); below u = -30 softplus(u)
            # is exp(u) to 1e-13 (and log of an underflowed 0 would be -inf).
            v = jnp.maximum(u[j], -30.0)
            total = total + jax.nn.log_sigmoid(u[j]) - jnp.log(jax.nn.softplus(v)) - (u[j] - v)
        # "log": u = log(p - lo), flat; "linear" (a sensor bias): p = p_ref u, flat.
    return total


class Target(eqx.Module):
    """The log density of ``z`` (``u = center + sqrt_cov z``): the data of the sampler."""

    objective: Objective
    kappa: tuple  # per reference (6,): s_rc / sigma_rc (0 where unused)
    weight: jax.Array  # (refs,): w_r, the likelihood's power
    center: jax.Array  # u_start
    sqrt_cov: jax.Array  # L
    prior_only: bool = eqx.field(static=True)

    def __call__(self, z, adjoint: diffrax.AbstractAdjoint | None = None):
        """``(log density, ok)``: log likelihood + log prior in ``u`` (the constant
        ``log |L|`` dropped), and whether the point is usable. ``adjoint``: how the
        solves are differentiated (default: the objective's, reverse mode)."""
        u = self.center + self.sqrt_cov @ z
        inside = jnp.all(jnp.abs(u - self.center) <= U_BOX)
        # Outside the box the value is discarded: evaluate a safe point instead.
        u = jnp.where(inside, u, self.center)
        kinds = self.objective.kinds
        lp = log_prior_u(u, kinds)
        if self.prior_only:
            return lp, inside
        res, _, ok = self.objective.residuals(self.objective.to_natural(u), adjoint)
        ll = sum(
            -0.5 * self.weight[i] * jnp.sum((r * k) ** 2)
            for i, (r, k) in enumerate(zip(res, self.kappa, strict=True))
        )
        return lp + ll, inside & ok


#: Up to this many parameters the log density's gradient is taken in forward mode (one
#: tangent per parameter, pushed through one solve with `diffrax.ForwardMode`), above it
#: in reverse mode: forward mode's cost grows with the parameters (about a quarter of a
#: run each), reverse mode's is a fixed multiple of a run (about six), so forward mode
#: is the cheaper one to about 20 (benchmarks/RESULTS.md, "The posterior's gradient").
FORWARD_MAX = 16


def value_and_grad(target: Target, z, mode: str = "auto"):
    """``((log density, ok), gradient)`` of ``target`` at ``z``, in forward mode
    (``"forward"``; ``"auto"`` where ``z`` has at most `FORWARD_MAX` components) or
    reverse mode (``"reverse"``): the same derivative, to rounding."""
    if mode == "reverse" or (mode == "auto" and z.shape[0] > FORWARD_MAX):
        return jax.value_and_grad(target, has_aux=True)(z)

    def push(tangent):
        return jax.jvp(lambda v: target(v, diffrax.ForwardMode()), (z,), (tangent,), has_aux=True)

    basis = jnp.eye(z.shape[0], dtype=z.dtype)
    value, grad, ok = jax.vmap(push, out_axes=(None, 0, None))(basis)
    return (value, ok), grad


def guarded(target: Target, mode: str = "auto") -> Callable:
    """``z -> log density`` with ``-inf`` and a zero gradient where the point is not
    usable (a failed or non-finite run: its gradient may hold NaN from the solve); its
    gradient by `value_and_grad` in ``mode``."""

    def good_value(value, grad, ok):
        good = ok & jnp.isfinite(value) & jnp.all(jnp.isfinite(grad))
        return jnp.where(good, value, -jnp.inf), jnp.where(good, grad, jnp.zeros_like(grad))

    @jax.custom_vjp
    def logdensity(z):
        value, ok = target(z)
        return jnp.where(ok & jnp.isfinite(value), value, -jnp.inf)

    def fwd(z):
        (value, ok), grad = value_and_grad(target, z, mode)
        value, grad = good_value(value, grad, ok)
        return value, grad

    def bwd(grad, cotangent):
        return (cotangent * grad,)

    logdensity.defvjp(fwd, bwd)
    return logdensity
