"""Posterior samples of the calibration parameters by NUTS (blackjax): `sample_posterior`,
its result `Posterior` (``posterior.nc``, a summary for ``fit.json``, a corner plot) and
the options of a study's ``[posterior]`` table (`POSTERIOR_OPTIONS`).

**Likelihood.** Gaussian, independent, per (reference ``r``, channel ``c``) with standard
deviation ``sigma_rc`` in channel units::

    log L(p) = sum_r  w_r  sum_{c, i used}  -1/2 ((model_c(t_i; p) - data_c(t_i)) / sigma_rc)^2

Unused (masked) entries contribute nothing. The reference weight ``w_r`` is a power on
that reference's likelihood (``w_r = 1``, the default, is the plain posterior; 2 counts
the reference twice, 0.5 half). Unlike the fit's loss, the likelihood is not divided by
``N_r``: with a noise model each value counts once, and a densely sampled reference does
carry more information. It is Gaussian whatever the fit's ``loss`` (robust losses are a
fitting device, not a noise model). ``sigma_rc`` is given (``noise``, per reference and
channel) or estimated once from the residuals at ``p_start`` (the fit's optimum) as the
RMS with the degrees-of-freedom correction of `_statistics` (``sigma_rc^2 = sum_i res^2 /
(n_rc (1 - n_p/N))`` over the ``N`` used values of all references), and then **held
fixed**: the samples do not carry the uncertainty of the noise level itself (with ``n_rc``
values per channel its relative error is about ``1/sqrt(2 n_rc)``).

**Priors** from the bounds ``[lo, hi]`` of each parameter (`_parameters`): log-uniform on
``[lo, hi]`` where both are finite and ``lo > 0``; uniform where ``lo = 0`` and ``hi`` is
finite; where ``hi`` is infinite, an improper prior flat in ``log(p - lo)`` (flat in ``p``
for a signed sensor bias, the ``"linear"`` transform). The sampler
moves the unconstrained ``u`` of `_transforms`; the density in ``u`` includes the
log-Jacobian of ``p(u)``: for the bounded (logistic and log-logistic) transforms the prior
in ``u`` is exactly the standard logistic density, ``log sigma(u) + log sigma(-u)``; for
``"log"`` (``u = log(p - lo)``) it is flat; for ``"softplus"`` it is ``log sigma(u) -
log softplus(u)``. Every chain is confined to ``|u - u_start| <= U_BOX`` (a box of
``e^30`` around the start in ``p - lo``: the improper priors are truncated there, the
bounded ones lose ~1e-13 of their mass); outside it the log density is ``-inf``.

**Sampler.** ``u = u_start + L z`` with ``L L^T`` the Laplace (Gauss-Newton) covariance
of ``u`` at ``p_start`` (from the fit's forward-mode Jacobian, `_problem.jacobian`;
variances capped at 1 in ``u``), so NUTS works on a near-standard-normal ``z`` from its
first step. Each chain starts at ``z ~ N(0, I)`` (a draw of that approximation; a start
whose run fails falls back to ``p_start``), then runs Stan's windowed warmup (dual
averaging of the step size to `target_accept`, a diagonal metric in ``z`` from the slow
windows) and `draws` NUTS draws. The chains run vmapped, as one batch (every chain's
gradient of a step in one batched solve), in chunks of `CHUNK` steps of one compiled
function (parameters and data as arrays: new values, starts, seeds, noise or step counts
do not recompile). The solve's reverse-mode gradient is the loss's
(``diffrax.RecursiveCheckpointAdjoint``). A failed run (ok flag false, non-finite value
or gradient) has log density ``-inf`` and gradient 0: NUTS rejects it (as a divergence).

Diagnostics (ArviZ): rank-normalised split R-hat, bulk and tail ESS per parameter,
divergences, mean acceptance rate, the step sizes, how often the tree depth hit its cap.

**A diverged chain fails the posterior.** A chain more than `DIVERGED_FRACTION` (half)
of whose draws are divergent transitions has hardly moved from its start (the noise
level is far below the residuals, the step size far from what the posterior allows, or
the proposals fail to solve), and draws that are not finite are no samples:
`sample_posterior` then raises `SimulationError` naming the chains (the command reports
the posterior as a failed analysis and keeps the fit). Fewer divergent transitions are
a warning.
"""

import dataclasses
import datetime
import json
import math
import os
import pathlib
import time
from collections.abc import Callable, Sequence
from typing import Any

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from .._errors import ConfigError, check_known
from .._progress import AbstractProgressMeter, QuietProgressMeter, progress_meter
from .._simulate import SimulationError
from ._checks import check_integer, is_number
from ._problem import CalibrationProblem, Objective
from ._references import CHANNEL_UNITS

#: Options of a study's ``[posterior]`` table (and `sample_posterior`'s keywords), with
#: their defaults: chains, warmup steps per chain, draws per chain, the random seed,
#: noise standard deviations ``{reference: {channel: sigma}}`` (None or missing entries:
#: estimated), the step-size adaptation's target acceptance rate, NUTS's maximum tree
#: depth (at most ``2^depth - 1`` gradient evaluations per draw).
POSTERIOR_OPTIONS: dict[str, Any] = {
    "chains": 4,
    "warmup": 200,
    "draws": 400,
    "seed": 0,
    "noise": None,
    "target_accept": 0.8,
    "max_tree_depth": 8,
}

#: Steps of every chain per call of the compiled sampler (progress is reported between).
CHUNK = 25
#: Half-width of the box in ``u`` around the start outside which the density is ``-inf``.
U_BOX = 30.0
#: A chain more than this fraction of whose draws are divergent transitions has diverged.
DIVERGED_FRACTION = 0.5
#: Diagnostic thresholds of the warnings: R-hat above, bulk or tail ESS per chain below.
RHAT_WARN = 1.01
ESS_PER_CHAIN_WARN = 100

_INSTALL = "pip install 'mole_jax[posterior]'"


# --------------------------------------------------------------------------------------
# Options
# --------------------------------------------------------------------------------------


def check_posterior_options(options: dict | None) -> dict:
    """Validate a ``[posterior]`` table (or `sample_posterior`'s keywords): `ConfigError`
    naming the key and what is allowed. Returns the options with defaults filled in."""
    options = dict(options or {})
    check_known(options, POSTERIOR_OPTIONS, "posterior.")
    out = {**POSTERIOR_OPTIONS, **options}
    check_integer("posterior.chains", out["chains"], minimum=1)
    check_integer("posterior.warmup", out["warmup"], minimum=0)
    check_integer("posterior.draws", out["draws"], minimum=1)
    check_integer("posterior.seed", out["seed"], minimum=0)
    depth = out["max_tree_depth"]
    if isinstance(depth, bool) or not isinstance(depth, int) or not 1 <= depth <= 15:
        raise ConfigError(f"posterior.max_tree_depth must be an integer in 1..15, got {depth!r}")
    target = out["target_accept"]
    if not is_number(target) or not 0 < target < 1:
        raise ConfigError(f"posterior.target_accept must be a number in (0, 1), got {target!r}")
    noise = out["noise"]
    if noise is not None:
        if not isinstance(noise, dict):
            raise ConfigError(
                "posterior.noise must be a table {reference name: {channel: sigma}}, "
                f"got {noise!r}"
            )
        for ref, table in noise.items():
            if not isinstance(table, dict):
                raise ConfigError(
                    f"posterior.noise.{ref} must be a table {{channel: sigma}} "
                    f"(channels: {', '.join(CHANNEL_UNITS)}), got {table!r}"
                )
            check_known(table, CHANNEL_UNITS, f"posterior.noise.{ref}.")
            for c, s in table.items():
                if not is_number(s) or not (s > 0 and math.isfinite(s)):
                    raise ConfigError(
                        f"posterior.noise.{ref}.{c} must be a positive number "
                        f"({CHANNEL_UNITS[c]}), got {s!r}"
                    )
    return out


def require_packages() -> None:
    """`ConfigError` (naming the extra to install) unless blackjax and arviz import."""
    _blackjax()
    _arviz()


def _blackjax():
    try:
        import blackjax.mcmc.nuts
    except ImportError:
        raise ConfigError(f"posterior sampling needs blackjax and arviz: {_INSTALL}") from None
    return blackjax


def _arviz():
    try:
        import arviz
    except ImportError:
        raise ConfigError(f"posterior sampling needs blackjax and arviz: {_INSTALL}") from None
    return arviz


# --------------------------------------------------------------------------------------
# The log density (traced)
# --------------------------------------------------------------------------------------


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


class _Target(eqx.Module):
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
        ll = sum(-0.5 * self.weight[i] * jnp.sum((r * k) ** 2)
                 for i, (r, k) in enumerate(zip(res, self.kappa, strict=True)))  # fmt: skip
        return lp + ll, inside & ok


def _guarded(target: _Target) -> Callable:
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


# --------------------------------------------------------------------------------------
# The sampler (traced): NUTS with Stan's windowed adaptation
# --------------------------------------------------------------------------------------


class _Adapt(eqx.Module):
    """One chain's adaptation: dual averaging of log step size (Hoffman & Gelman 2014,
    Alg. 5: ``gamma = 0.05, t0 = 10, kappa = 0.75``) and Welford's variance of ``z``."""

    mu: jax.Array
    h_bar: jax.Array
    t: jax.Array
    log_eps: jax.Array
    log_eps_bar: jax.Array
    count: jax.Array
    mean: jax.Array
    m2: jax.Array


def _adapt_init(step_size, n: int, dtype) -> _Adapt:
    zero = jnp.zeros((), dtype)
    log_eps = jnp.log(step_size)
    return _Adapt(mu=jnp.log(10.0) + log_eps, h_bar=zero, t=zero, log_eps=log_eps,
                  log_eps_bar=zero, count=zero, mean=jnp.zeros(n, dtype),
                  m2=jnp.zeros(n, dtype))  # fmt: skip


def _adapt_step(a: _Adapt, z, accept, target_accept, slow, window_end):
    """One warmup step: dual averaging; in a slow window, Welford; at its end, the new
    diagonal metric (Stan's regularised variance) and a restarted dual averaging."""
    t = a.t + 1.0
    h_bar = (1.0 - 1.0 / (t + 10.0)) * a.h_bar + (target_accept - accept) / (t + 10.0)
    log_eps = a.mu - jnp.sqrt(t) / 0.05 * h_bar
    eta = t**-0.75
    log_eps_bar = eta * log_eps + (1.0 - eta) * a.log_eps_bar
    count = a.count + slow
    delta = (z - a.mean) * slow
    mean = a.mean + delta / jnp.maximum(count, 1.0)
    m2 = a.m2 + delta * (z - mean)
    var = m2 / jnp.maximum(count - 1.0, 1.0)
    metric = (count / (count + 5.0)) * var + 1e-3 * (5.0 / (count + 5.0))
    a = _Adapt(mu=a.mu, h_bar=h_bar, t=t, log_eps=log_eps, log_eps_bar=log_eps_bar,
               count=count, mean=mean, m2=m2)  # fmt: skip
    # At a slow window's end: the metric changes, so the step size search restarts
    # around the current one (as Stan), and the variance accumulators empty.
    restarted = _adapt_init(jnp.exp(log_eps), z.size, z.dtype)
    a = jax.tree.map(lambda r, k: jnp.where(window_end, r, k), restarted, a)
    return a, metric


class _Carry(eqx.Module):
    state: Any  # blackjax HMCState, batched over chains
    adapt: _Adapt
    step_size: jax.Array  # (chains,)
    metric: jax.Array  # (chains, n): diagonal inverse mass matrix in z
    key: jax.Array  # (chains,) keys


# The chains run as one vmapped batch: each NUTS step's log-density gradients of every
# chain are one batched solve (a batch's gradients are finite: docs/gradients.md).


@eqx.filter_jit
def _init(z0, step_size, keys, target: _Target):
    """Every chain's first NUTS state; a start whose density is not finite is moved to
    ``z = 0`` (``p_start``). The last row of ``z0`` is that fallback."""
    nuts = _blackjax().mcmc.nuts
    logdensity = _guarded(target)
    states = jax.vmap(lambda z: nuts.init(z, logdensity))(z0)
    good = jnp.isfinite(states.logdensity[:-1])
    state = jax.tree.map(lambda s: jnp.where(_expand(good, s[:-1]), s[:-1], s[-1]), states)
    n_chains, n = z0.shape[0] - 1, z0.shape[1]
    adapt = jax.vmap(lambda _: _adapt_init(step_size, n, z0.dtype))(jnp.arange(n_chains))
    metric = jnp.ones((n_chains, n), z0.dtype)
    carry = _Carry(state, adapt, jnp.full(n_chains, step_size), metric, keys)
    return carry, good


def _expand(flag, like):
    return flag.reshape(flag.shape + (1,) * (like.ndim - flag.ndim))


@eqx.filter_jit
def _chunk(carry: _Carry, schedule, target: _Target, target_accept, max_depth: int):
    """`CHUNK` steps of every chain. ``schedule`` per step: (warmup, slow, window_end,
    last warmup step) as 0/1 floats. Returns the new carry and the per-step records,
    ``(chains, steps, ...)``."""
    nuts = _blackjax().mcmc.nuts
    kernel = nuts.build_kernel()
    logdensity = _guarded(target)

    def step(c, flags):
        state, adapt, step_size, metric, key = c
        warm, slow, window_end, last = flags[0], flags[1], flags[2], flags[3]
        key, sub = jax.random.split(key)
        new, info = kernel(sub, state, logdensity, step_size, metric,
                           max_num_doublings=max_depth)  # fmt: skip
        accept = jnp.where(jnp.isfinite(info.acceptance_rate), info.acceptance_rate, 0.0)
        adapted, new_metric = _adapt_step(adapt, new.position, accept, target_accept, slow,
                                          window_end)  # fmt: skip
        keep = warm > 0
        adapt = jax.tree.map(lambda x, y: jnp.where(keep, x, y), adapted, adapt)
        metric = jnp.where(keep & (window_end > 0), new_metric, metric)
        # During warmup the current dual-averaging step; from its last step on, the
        # averaged one (the step size of the draws).
        next_step = jnp.where(last > 0, jnp.exp(adapt.log_eps_bar), jnp.exp(adapt.log_eps))
        record = {
            "z": new.position,
            "lp": new.logdensity,
            "diverging": info.is_divergent,
            "acceptance_rate": accept,
            "energy": info.energy,
            "n_steps": info.num_integration_steps,
            "tree_depth": info.num_trajectory_expansions,
            "step_size": step_size,
        }
        step_size = jnp.where(keep, next_step, step_size)
        return (new, adapt, step_size, metric, key), record

    def chain(args):
        return jax.lax.scan(step, args, schedule)

    out, records = jax.vmap(chain)(
        (carry.state, carry.adapt, carry.step_size, carry.metric, carry.key)
    )
    return _Carry(*out), records


def warmup_schedule(warmup: int) -> np.ndarray:
    """Stan's warmup windows as ``(warmup, 4)`` flags per step: (warmup, slow, slow
    window ends, last warmup step). A fast window of 75 steps, slow windows of 25, 50,
    100... (the last stretched to fill), a final fast window of 50; scaled to 15 %, 75 %,
    10 % when the warmup is shorter than 150 steps; under 20 steps all fast."""
    flags = np.zeros((warmup, 4))
    if warmup == 0:
        return flags
    flags[:, 0] = 1.0
    flags[-1, 3] = 1.0
    if warmup < 20:
        return flags
    init, term, window = 75, 50, 25
    if init + term + window > warmup:
        init, term = int(0.15 * warmup), int(0.1 * warmup)
        window = warmup - init - term
    end_slow = warmup - term
    start = init
    while start < end_slow:
        stop = start + window
        if stop + 2 * window > end_slow:
            stop = end_slow
        flags[start:stop, 1] = 1.0
        flags[stop - 1, 2] = 1.0
        start, window = stop, 2 * window
    return flags


# --------------------------------------------------------------------------------------
# Host side
# --------------------------------------------------------------------------------------


def _describe_prior(c, unit: str) -> str:
    u = f" {unit}" if unit and unit != "1" else ""
    if math.isfinite(c.hi):
        kind = "log-uniform" if c.lo > 0 else "uniform"
        return f"{kind} on [{c.lo:g}, {c.hi:g}]{u}"
    if getattr(c, "signed", False):
        return f"improper, flat in p{u} (a sensor bias; truncated at |u - u_start| <= {U_BOX:g})"
    return (
        f"improper, flat in log(p - {c.lo:g}) on ({c.lo:g}, inf){u} (truncated at "
        f"|u - u_start| <= {U_BOX:g} in the sampler's u)"
    )


def _noise(problem: CalibrationProblem, res: np.ndarray, given: dict | None):
    """Per reference: ``sigma`` (6,) in channel units (1 where unused), and which
    channels were estimated. ``res`` is the flat scaled residual at ``p_start``."""
    given = dict(given or {})
    names = [r.name for r in problem.refs]
    for ref, table in given.items():
        if ref not in names:
            raise ConfigError(f"posterior.noise.{ref}: no such reference; references: "
                              f"{', '.join(names)}")  # fmt: skip
        r = problem.refs[names.index(ref)]
        for c in table:
            if c not in r.channels:
                raise ConfigError(
                    f"posterior.noise.{ref}.{c}: not a fitted channel of {ref}; its "
                    f"channels: {', '.join(r.channels)}"
                )
    n_used = sum(float(r.mask.sum()) for r in problem.refs)
    dof = max(1.0 - len(problem.free) / n_used, 1e-3)
    sigmas, estimated, start = [], [], 0
    for r in problem.refs:
        block = res[start : start + r.ts.size * 6].reshape(r.ts.size, 6)
        start += r.ts.size * 6
        sigma, est = np.ones(6), {}
        for j, c in enumerate(CHANNEL_UNITS):
            if c not in r.channels:
                continue
            if c in given.get(r.name, {}):
                sigma[j], est[c] = float(given[r.name][c]), False
                continue
            used = r.mask[:, j] > 0
            var = np.sum(block[used, j] ** 2) / (used.sum() * dof)  # in channel scales
            sigma[j], est[c] = float(r.scale[j] * math.sqrt(var)), True
            if not sigma[j] > 0:
                raise SimulationError(
                    f"reference {r.name}, channel {c}: the residuals at p_start are zero: "
                    "no noise level to estimate; give posterior.noise"
                )
        sigmas.append(sigma)
        estimated.append(est)
    return sigmas, estimated


def _laplace_sqrt_cov(problem, u_start, jac, kappa_rows, weight_rows, kinds):
    """``L`` with ``L L^T`` the Laplace covariance of ``u``: the likelihood's
    Gauss-Newton Hessian plus the prior's, variances capped at 1. ``jac`` is
    `CalibrationProblem.jacobian`'s ``d res / d q``, ``q = log p`` (``p`` for a signed
    sensor parameter)."""
    u = jnp.asarray(u_start)
    n = u.size
    p, dp = jax.jvp(problem.objective.to_natural, (u,), (jnp.ones(n),))
    p, dp = np.asarray(p), np.asarray(dp)
    signed = np.array([getattr(c, "signed", False) for c in problem.free])
    dq = np.where(signed, dp, dp / np.where(signed, 1.0, p))  # the transforms are elementwise
    h = np.zeros((n, n))
    if jac is not None:
        jw = jac * (kappa_rows * np.sqrt(weight_rows))[:, None]
        h = (jw.T @ jw) * np.outer(dq, dq)
    h = h - np.asarray(jax.hessian(lambda v: log_prior_u(v, kinds))(u))
    lam, vec = np.linalg.eigh(0.5 * (h + h.T))
    return vec / np.sqrt(np.maximum(lam, 1.0))


@dataclasses.dataclass
class Posterior:
    """Posterior draws of the free parameters (`sample_posterior`). Natural units (SI).

    - `names`, `units`: per free component; `samples`: ``(chains, draws, params)``;
      `unconstrained`: the same draws in the sampler's ``u`` (`_transforms`).
    - `sample_stats`: per draw ``(chains, draws)``: ``lp`` (log density in ``z``, up
      to a constant), ``diverging``, ``acceptance_rate``, ``energy``, ``n_steps``
      (gradient evaluations), ``tree_depth``, ``step_size``.
    - `rhat`, `ess_bulk`, `ess_tail`: by name; `divergences`, `acceptance_rate` (mean),
      `step_size` (per chain), `tree_depth_hits` (draws at `max_tree_depth`).
    - `noise`: per reference, per channel, ``sigma`` in channel units and whether it was
      estimated; `weights`: ``w_r``; `priors`: a description per parameter.
    - `p_start`, `settings`, `wall_time_s` (``{"compile", "warmup", "sampling",
      "total"}``, s), `warnings`.
    """

    names: list[str]
    units: list[str]
    samples: np.ndarray
    unconstrained: np.ndarray
    sample_stats: dict[str, np.ndarray]
    rhat: dict[str, float]
    ess_bulk: dict[str, float]
    ess_tail: dict[str, float]
    divergences: int
    acceptance_rate: float
    step_size: list[float]
    tree_depth_hits: int
    noise: dict
    weights: dict
    priors: dict[str, str]
    p_start: np.ndarray
    settings: dict
    wall_time_s: dict
    warnings: list[str]

    @property
    def mean(self) -> np.ndarray:
        return self.samples.reshape(-1, len(self.names)).mean(axis=0)

    @property
    def sd(self) -> np.ndarray:
        return self.samples.reshape(-1, len(self.names)).std(axis=0, ddof=1)

    def summary(self) -> dict:
        """For ``fit.json``: per parameter mean, sd, 5/50/95 % quantiles, R-hat, bulk and
        tail ESS, units; the sampler's diagnostics, noise scales and priors."""
        flat = self.samples.reshape(-1, len(self.names))
        q = np.quantile(flat, [0.05, 0.5, 0.95], axis=0)
        params = {
            n: {"mean": float(flat[:, j].mean()), "sd": float(flat[:, j].std(ddof=1)),
                "q05": float(q[0, j]), "q50": float(q[1, j]), "q95": float(q[2, j]),
                "rhat": _finite_or_none(self.rhat[n]),
                "ess_bulk": _finite_or_none(self.ess_bulk[n]),
                "ess_tail": _finite_or_none(self.ess_tail[n]), "units": self.units[j]}
            for j, n in enumerate(self.names)
        }  # fmt: skip
        return {
            "parameters": params,
            "divergences": self.divergences,
            "acceptance_rate": self.acceptance_rate,
            "step_size": self.step_size,
            "tree_depth_hits": self.tree_depth_hits,
            "noise": self.noise,
            "weights": self.weights,
            "priors": self.priors,
            "settings": self.settings,
            "wall_time_s": self.wall_time_s,
            "warnings": self.warnings,
        }

    def to_datatree(self):
        """An `xarray.DataTree` in ArviZ's layout: groups ``posterior`` (natural units;
        one variable per parameter, ``units`` attribute), ``unconstrained_posterior``
        and ``sample_stats``; the description (priors, noise, weights, settings,
        diagnostics) in the attributes of the root and of ``posterior``."""
        import xarray as xr

        chains, draws, _ = self.samples.shape
        coords = {"chain": np.arange(chains), "draw": np.arange(draws)}
        dims = ("chain", "draw")
        post = xr.Dataset(
            {n: (dims, self.samples[..., j], {"units": self.units[j], "prior": self.priors[n]})
             for j, n in enumerate(self.names)}, coords=coords,
        )  # fmt: skip
        unc = xr.Dataset(
            {n: (dims, self.unconstrained[..., j]) for j, n in enumerate(self.names)},
            coords=coords,
            attrs={"description": "the sampler's unconstrained u (mole_jax _transforms)"},
        )
        stats = xr.Dataset({k: (dims, v) for k, v in self.sample_stats.items()}, coords=coords)
        stats["lp"].attrs["description"] = "log posterior density in the whitened z, + const"
        stats["n_steps"].attrs["description"] = "leapfrog steps (gradient evaluations)"
        attrs = {
            "created_at": datetime.datetime.now(datetime.UTC).isoformat(),
            "inference_library": "blackjax",
            "inference_library_version": _version("blackjax"),
            "creator": "mole_jax",
            "creator_version": _version("mole_jax"),
            "sampler": "NUTS, Stan windowed warmup (diagonal metric in the Laplace-whitened z)",
            "likelihood": (
                "Gaussian per (reference, channel), sigma in channel units, held fixed; "
                "log L = sum_r w_r sum -1/2 ((model - data)/sigma)^2 over the used values"
            ),
            "units": "SI (m, kg, s, N, rad); each variable's units attribute",
            "priors": json.dumps(self.priors),
            "noise": json.dumps(self.noise),
            "weights": json.dumps(self.weights),
            "settings": json.dumps(self.settings),
            "p_start": json.dumps(dict(zip(self.names, map(float, self.p_start), strict=True))),
            "diagnostics": json.dumps({k: v for k, v in self.summary().items()
                                       if k in ("parameters", "divergences", "acceptance_rate",
                                                "step_size", "tree_depth_hits")}),
            "wall_time_s": json.dumps(self.wall_time_s),
            "warnings": json.dumps(self.warnings),
        }  # fmt: skip
        post.attrs.update(attrs)
        return xr.DataTree.from_dict(
            {"/": xr.Dataset(attrs=attrs), "posterior": post, "unconstrained_posterior": unc,
             "sample_stats": stats}
        )  # fmt: skip

    def write(self, path: str | pathlib.Path) -> pathlib.Path:
        """Write `to_datatree` as netCDF-4 (``posterior.nc``), atomically: a temporary
        file beside ``path``, then a rename. Read it with ``arviz.from_netcdf(path)`` or
        ``xarray.open_datatree(path)``."""
        path = pathlib.Path(path)
        tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
        try:
            self.to_datatree().to_netcdf(tmp, engine="h5netcdf")
            os.replace(tmp, path)
        finally:
            tmp.unlink(missing_ok=True)
        return path

    def corner_plot(self, path: str | pathlib.Path, *, covariance=None, center=None,
                    max_points: int = 2000) -> pathlib.Path:  # fmt: skip
        """A corner plot: marginal histograms on the diagonal, the draws' scatter with
        1 and 2 sigma contours of the Gauss-Newton approximation below (if `covariance`,
        natural units, ``(params, params)``, is given; centred on `center`, default
        `p_start`), the posterior correlation above. Units in the labels."""
        from .._plot import pyplot

        plt = pyplot()
        n = len(self.names)
        flat = self.samples.reshape(-1, n)
        rng = np.random.default_rng(0)
        pick = rng.choice(flat.shape[0], min(max_points, flat.shape[0]), replace=False)
        centre = np.asarray(self.p_start if center is None else center, dtype=float)
        cov = None if covariance is None else np.asarray(covariance, dtype=float)
        size = max(2.2 * n, 4.0)
        fig, ax = plt.subplots(n, n, figsize=(size, size), squeeze=False, layout="constrained")
        labels = [f"{nm} [{u}]" if u and u != "1" else nm
                  for nm, u in zip(self.names, self.units, strict=True)]  # fmt: skip
        corr = np.corrcoef(flat.T) if n > 1 else np.ones((1, 1))
        bins = int(np.clip(np.sqrt(flat.shape[0]), 10, 40))
        for i in range(n):
            for j in range(n):
                a = ax[i, j]
                if j > i:
                    a.axis("off")
                    a.text(0.5, 0.5, f"r = {corr[i, j]:+.2f}", ha="center", va="center",
                           transform=a.transAxes, fontsize=9, color="0.3")  # fmt: skip
                    continue
                if i == j:
                    a.hist(flat[:, j], bins=bins, density=True, color="C0", alpha=0.6,
                           label="posterior")  # fmt: skip
                    if cov is not None and cov[j, j] > 0:
                        sd = math.sqrt(cov[j, j])
                        x = np.linspace(*a.get_xlim(), 200)
                        g = np.exp(-0.5 * ((x - centre[j]) / sd) ** 2) / (
                            sd * math.sqrt(2 * math.pi)
                        )
                        a.plot(x, g, "C1", lw=1.3, label="Gauss-Newton")
                    a.set_yticks([])
                else:
                    a.plot(flat[pick, j], flat[pick, i], ".", ms=2, color="C0", alpha=0.3)
                    if cov is not None:
                        _ellipses(a, centre[[j, i]], cov[np.ix_([j, i], [j, i])])
                a.ticklabel_format(style="sci", scilimits=(-3, 4), useMathText=True,
                                   useOffset=False)  # fmt: skip
                a.tick_params(labelsize=7, labelbottom=i == n - 1,
                              labelleft=j == 0 and i > 0)  # fmt: skip
                if i == n - 1:
                    a.set_xlabel(labels[j], fontsize=8)
                if j == 0 and i > 0:
                    a.set_ylabel(labels[i], fontsize=8)
        if cov is not None:
            ax[0, 0].legend(fontsize=7, loc="upper left")
        chains, draws, _ = self.samples.shape
        fig.suptitle(
            f"posterior: {chains} chains x {draws} draws (NUTS), {self.divergences} divergences"
            + ("\norange: Gauss-Newton, 1 and 2 sigma" if cov is not None else ""),
            fontsize=9,
        )
        path = pathlib.Path(path)
        fig.savefig(path, dpi=110)
        plt.close(fig)
        return path


def _ellipses(a, mean, cov2) -> None:
    """1 and 2 sigma contours (39 % and 86 % in two dimensions) of a normal."""
    lam, vec = np.linalg.eigh(cov2)
    t = np.linspace(0.0, 2 * math.pi, 120)
    circle = np.stack([np.cos(t), np.sin(t)])
    for k, style in ((1.0, "-"), (2.0, "--")):
        pts = mean[:, None] + vec @ (k * np.sqrt(np.maximum(lam, 0.0))[:, None] * circle)
        a.plot(pts[0], pts[1], style, color="C1", lw=1.1)


def _finite_or_none(v):
    v = float(v)
    return v if math.isfinite(v) else None


def _version(package: str) -> str:
    from importlib.metadata import PackageNotFoundError, version

    try:
        return version(package)
    except PackageNotFoundError:
        return "unknown"


def sample_posterior(
    problem: CalibrationProblem,
    p_start,
    *,
    chains: int = POSTERIOR_OPTIONS["chains"],
    warmup: int = POSTERIOR_OPTIONS["warmup"],
    draws: int = POSTERIOR_OPTIONS["draws"],
    seed: int = POSTERIOR_OPTIONS["seed"],
    noise: dict | None = POSTERIOR_OPTIONS["noise"],
    target_accept: float = POSTERIOR_OPTIONS["target_accept"],
    max_tree_depth: int = POSTERIOR_OPTIONS["max_tree_depth"],
    prior_only: bool = False,
    progress: bool | AbstractProgressMeter | None = None,
) -> Posterior:
    """Draw from the posterior of `problem`'s free parameters by NUTS (module docstring:
    likelihood, noise, priors, weights, sampler).

    **Arguments:**

    - `problem`: a `CalibrationProblem` (`build_problem`).
    - `p_start`: natural parameters (the fit's optimum) at which the noise is estimated,
      the Laplace approximation whitens the sampler, and the chains start (jittered).
    - `chains`, `warmup`, `draws`: chains, warmup steps and kept draws per chain.
    - `seed`: of the starts and the sampler.
    - `noise`: ``{reference name: {channel: sigma}}`` in channel units; what it omits is
      estimated from the residuals at `p_start` (held fixed).
    - `target_accept`, `max_tree_depth`: NUTS's adaptation target and tree depth cap.
    - `prior_only`: sample the prior alone (no runs; every parameter needs finite bounds).
    - `progress`: None or True (text on stderr), False (quiet), or a meter.

    Raises `ConfigError` on bad options or without blackjax/arviz, `SimulationError` if
    the run fails at `p_start`.
    """
    t_start = time.perf_counter()
    opts = check_posterior_options({"chains": chains, "warmup": warmup, "draws": draws,
                                    "seed": seed, "noise": noise, "target_accept": target_accept,
                                    "max_tree_depth": max_tree_depth})  # fmt: skip
    _blackjax()
    az = _arviz()
    meter = progress if isinstance(progress, AbstractProgressMeter) else (
        QuietProgressMeter() if progress is False else progress_meter())  # fmt: skip
    obj, free, names = problem.objective, problem.free, problem.names
    p_start = np.asarray(p_start, dtype=float)
    if p_start.shape != (len(names),):
        raise ConfigError(f"p_start must have {len(names)} values ({', '.join(names)})")
    try:
        u_start = problem.to_transformed(p_start)
    except (ValueError, ZeroDivisionError):  # math.log(0) at a bound
        u_start = np.full(len(names), np.nan)
    if not np.all(np.isfinite(u_start)):
        raise ConfigError(
            "p_start must lie strictly inside the bounds: "
            f"{dict(zip(names, map(float, p_start), strict=True))}"
        )
    if prior_only and not all(math.isfinite(c.hi) for c in free):
        unbounded = [c.name for c in free if not math.isfinite(c.hi)]
        raise ConfigError(
            f"prior_only needs finite bounds for every parameter (an improper prior cannot "
            f"be sampled); unbounded: {', '.join(unbounded)}"
        )
    units = [c.unit for c in free]
    priors = {c.name: _describe_prior(c, u) for c, u in zip(free, units, strict=True)}
    weights = {r.name: (0.0 if prior_only else float(r.weight)) for r in problem.refs}

    if prior_only:
        sigmas, estimated, jac = (
            [np.ones(6) for _ in problem.refs],
            [{} for _ in problem.refs],
            None,
        )
        kappa = [np.zeros(6) for _ in problem.refs]
        kappa_rows = weight_rows = None
    else:
        with meter.phase("the noise level and the Laplace approximation at the start"):
            jac, res, _, ok = problem.jacobian(p_start)
        if not ok or not np.all(np.isfinite(jac)):
            raise SimulationError(
                "the run fails at p_start (or its Jacobian is not finite): "
                f"{dict(zip(names, map(float, p_start), strict=True))}"
            )
        sigmas, estimated = _noise(problem, res, opts["noise"])
        kappa = [r.scale / s * _used(r) for r, s in zip(problem.refs, sigmas, strict=True)]
        kappa_rows = np.concatenate([np.tile(k, r.ts.size) for k, r in
                                     zip(kappa, problem.refs, strict=True)])  # fmt: skip
        mask_rows = np.concatenate([r.mask.ravel() for r in problem.refs])
        kappa_rows = kappa_rows * mask_rows
        weight_rows = np.concatenate([np.full(r.ts.size * 6, r.weight) for r in problem.refs])
    sqrt_cov = _laplace_sqrt_cov(problem, u_start, jac, kappa_rows, weight_rows, obj.kinds)

    target = _Target(objective=obj, kappa=tuple(jnp.asarray(k) for k in kappa),
                     weight=jnp.asarray([weights[r.name] for r in problem.refs]),
                     center=jnp.asarray(u_start), sqrt_cov=jnp.asarray(sqrt_cov),
                     prior_only=prior_only)  # fmt: skip
    n = len(names)
    n_chains = opts["chains"]
    rng = np.random.default_rng(opts["seed"])
    z0 = np.concatenate([rng.standard_normal((n_chains, n)), np.zeros((1, n))])
    keys = jax.random.split(jax.random.key(opts["seed"]), n_chains)
    n_warm, n_draws = opts["warmup"], opts["draws"]
    flags = np.concatenate([warmup_schedule(n_warm), np.zeros((n_draws, 4))])
    n_chunks = -(-flags.shape[0] // CHUNK)
    flags = np.concatenate([flags, np.zeros((n_chunks * CHUNK - flags.shape[0], 4))])
    accept = jnp.asarray(float(opts["target_accept"]))
    depth = opts["max_tree_depth"]

    records, times = [], []
    # blackjax is not written for strict dtype promotion.
    with jax.numpy_dtype_promotion("standard"):
        t0 = time.perf_counter()
        with meter.phase(f"compiling the posterior's log density and NUTS ({n_chains} chains, "
                         f"{n} parameter(s), {len(problem.refs)} reference(s))"):  # fmt: skip
            carry, good = _init(jnp.asarray(z0), jnp.asarray(0.5), keys, target)
            carry, record = _chunk(carry, jnp.asarray(flags[:CHUNK]), target, accept, depth)
            jax.block_until_ready(record)
        times.append(time.perf_counter() - t0)
        records.append(record)
        total = n_warm + n_draws
        meter.init(f"NUTS: {n_warm} warmup + {n_draws} draws per chain", total=total,
                   unit="steps")  # fmt: skip
        for k in range(1, n_chunks):
            t0 = time.perf_counter()
            carry, record = _chunk(carry, jnp.asarray(flags[k * CHUNK : (k + 1) * CHUNK]),
                                   target, accept, depth)  # fmt: skip
            jax.block_until_ready(record)
            times.append(time.perf_counter() - t0)
            records.append(record)
            div = int(np.sum(np.asarray(record["diverging"])[-max(0, (k + 1) * CHUNK - n_warm) :]))
            meter.step(min((k + 1) * CHUNK, total),
                       f"step size {float(np.median(np.asarray(carry.step_size))):.3g}, "
                       f"divergences in this chunk {div}")  # fmt: skip
        meter.close()
    # (chains, steps, ...) -> (chains, draws, ...), the draws only.
    rec = {k: np.concatenate([np.asarray(r[k]) for r in records], axis=1)[:, n_warm:total]
           for k in records[0]}  # fmt: skip
    u = u_start + rec.pop("z") @ sqrt_cov.T
    p = np.asarray(jax.vmap(obj.to_natural)(jnp.asarray(u.reshape(-1, n)))).reshape(u.shape)
    stats = {k: rec[k] for k in ("lp", "diverging", "acceptance_rate", "energy", "n_steps",
                                 "tree_depth", "step_size")}  # fmt: skip
    stats["diverging"] = stats["diverging"].astype(bool)
    _check_chains(stats["diverging"], p)

    # Diagnostics: ArviZ on the natural draws.
    import xarray as xr

    ds = xr.Dataset({nm: (("chain", "draw"), p[..., j]) for j, nm in enumerate(names)})
    rhat, ess_b, ess_t = (az.rhat(ds), az.ess(ds, method="bulk"), az.ess(ds, method="tail"))
    rhat = {nm: float(rhat[nm]) for nm in names}
    ess_b = {nm: float(ess_b[nm]) for nm in names}
    ess_t = {nm: float(ess_t[nm]) for nm in names}
    divergences = int(stats["diverging"].sum())
    hits = int(np.sum(stats["tree_depth"] >= depth))
    first = times[0]
    steady = float(np.median(times[1:])) if len(times) > 1 else 0.0
    per_step = steady / CHUNK
    wall = {
        "compile": max(first - steady, 0.0),
        "warmup": per_step * n_warm,
        "sampling": per_step * n_draws,
        "total": time.perf_counter() - t_start,
    }
    noise_out = {r.name: {c: {"sigma": float(s[list(CHANNEL_UNITS).index(c)]),
                              "units": CHANNEL_UNITS[c], "estimated": est[c]}
                          for c in r.channels}
                 for r, s, est in zip(problem.refs, sigmas, estimated, strict=True)
                 if not prior_only}  # fmt: skip
    reach = np.abs(u - u_start).max(axis=(0, 1))
    warnings = _warnings(names, rhat, ess_b, ess_t, divergences, hits, n_chains, n_draws,
                         depth, reach, int((~good).sum()))  # fmt: skip
    settings = {
        **{k: v for k, v in opts.items() if k != "noise"},
        "prior_only": prior_only,
        "chunk": CHUNK,
        "u_box": U_BOX,
        "transforms": dict(zip(names, obj.kinds, strict=True)),
        "bounds": {c.name: [c.lo, c.hi if math.isfinite(c.hi) else None] for c in free},
    }
    post = Posterior(
        names=names, units=units, samples=p, unconstrained=u, sample_stats=stats, rhat=rhat,
        ess_bulk=ess_b, ess_tail=ess_t, divergences=divergences,
        acceptance_rate=float(stats["acceptance_rate"].mean()),
        step_size=[float(s) for s in np.asarray(carry.step_size)], tree_depth_hits=hits,
        noise=noise_out, weights=weights, priors=priors, p_start=p_start, settings=settings,
        wall_time_s=wall, warnings=warnings,
    )  # fmt: skip
    worst = max((v for v in rhat.values() if math.isfinite(v)), default=math.nan)
    meter.message(
        f"posterior: {n_chains} x {n_draws} draws in {wall['total']:.1f} s "
        f"(compile {wall['compile']:.1f} s); max R-hat {worst:.3f}, min bulk ESS "
        f"{min(ess_b.values()):.0f}, {divergences} divergences"
    )
    return post


def _check_chains(diverging: np.ndarray, p: np.ndarray) -> None:
    """Raise `SimulationError` if a chain diverged (`DIVERGED_FRACTION`), or a draw is
    not finite (module docstring)."""
    fraction = diverging.mean(axis=1)
    stuck = np.flatnonzero(fraction > DIVERGED_FRACTION)
    bad = np.flatnonzero(~np.all(np.isfinite(p), axis=(1, 2)))
    if stuck.size:
        shown = ", ".join(f"{c} ({fraction[c]:.0%})" for c in stuck)
        raise SimulationError(
            f"chain(s) {shown} of {diverging.shape[0]} diverged: more than "
            f"{DIVERGED_FRACTION:.0%} of their {diverging.shape[1]} draws are divergent "
            "transitions, so they hardly moved (is the noise level far below the residuals? "
            "raise target_accept or warmup; or do the proposals fail to solve?)"
        )
    if bad.size:
        raise SimulationError(
            f"chain(s) {', '.join(map(str, bad))} of {p.shape[0]} have non-finite draws"
        )


def _used(r) -> np.ndarray:
    """1 for a reference's fitted channels, 0 elsewhere, over `CHANNELS`."""
    return (r.mask.sum(axis=0) > 0).astype(float)


def _warnings(names, rhat, ess_b, ess_t, divergences, hits, chains, draws, depth, reach,
              bad_starts) -> list[str]:  # fmt: skip
    out = []
    for j, nm in enumerate(names):
        if chains > 1 and not rhat[nm] <= RHAT_WARN:
            out.append(f"{nm}: R-hat {rhat[nm]:.3f} > {RHAT_WARN}: the chains disagree "
                       "(run longer, or the posterior is multimodal)")  # fmt: skip
        low = min(ess_b[nm], ess_t[nm])
        if not low >= ESS_PER_CHAIN_WARN * chains:
            out.append(f"{nm}: effective sample size {low:.0f} (bulk {ess_b[nm]:.0f}, tail "
                       f"{ess_t[nm]:.0f}) < {ESS_PER_CHAIN_WARN * chains} ({ESS_PER_CHAIN_WARN} "
                       f"per chain, {chains} chains): quantiles are rough; run more "
                       "draws")  # fmt: skip
        if reach[j] > U_BOX - 1.0:
            out.append(f"{nm}: draws reach the sampler's box |u - u_start| = {U_BOX:g}: the "
                       "data and prior do not confine it (an improper prior?)")  # fmt: skip
    if divergences:
        out.append(f"{divergences} divergent transitions of {chains * draws}: the sampler "
                   "may miss part of the posterior (failed runs count as divergences)")  # fmt: skip
    if hits:
        out.append(f"{hits} draws hit the maximum tree depth {depth}: raise max_tree_depth")
    if bad_starts:
        out.append(f"{bad_starts} chain start(s) failed and began at p_start instead")
    return out
