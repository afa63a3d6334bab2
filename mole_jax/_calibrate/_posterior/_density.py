"""The posterior's log density (traced): the prior in the sampler's ``u`` (`log_prior_u`),
the Gaussian likelihood of the whitened ``z`` (`Target`), and its guard against failed
runs (`guarded`). The package docstring states the model."""

from collections.abc import Callable, Sequence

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

    def __call__(self, z):
        """``(log density, ok)``: log likelihood + log prior in ``u`` (the constant
        ``log |L|`` dropped), and whether the point is usable."""
        u = self.center + self.sqrt_cov @ z
        inside = jnp.all(jnp.abs(u - self.center) <= U_BOX)
        # Outside the box the value is discarded: evaluate a safe point instead.
        u = jnp.where(inside, u, self.center)
        kinds = self.objective.kinds
        lp = log_prior_u(u, kinds)
        if self.prior_only:
            return lp, inside
        res, _, ok = self.objective.residuals(self.objective.to_natural(u))
        ll = sum(
            -0.5 * self.weight[i] * jnp.sum((r * k) ** 2)
            for i, (r, k) in enumerate(zip(res, self.kappa, strict=True))
        )
        return lp + ll, inside & ok


def guarded(target: Target) -> Callable:
    """``z -> log density`` with ``-inf`` and a zero gradient where the point is not
    usable (a failed or non-finite run: its gradient may hold NaN from the solve)."""

    def good_value(value, grad, ok):
        good = ok & jnp.isfinite(value) & jnp.all(jnp.isfinite(grad))
        return jnp.where(good, value, -jnp.inf), jnp.where(good, grad, jnp.zeros_like(grad))

    @jax.custom_vjp
    def logdensity(z):
        value, ok = target(z)
        return jnp.where(ok & jnp.isfinite(value), value, -jnp.inf)

    def fwd(z):
        (value, ok), grad = jax.value_and_grad(target, has_aux=True)(z)
        value, grad = good_value(value, grad, ok)
        return value, grad

    def bwd(grad, cotangent):
        return (cotangent * grad,)

    logdensity.defvjp(fwd, bwd)
    return logdensity
