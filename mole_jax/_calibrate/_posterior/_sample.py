"""`sample_posterior`: the noise level and the Laplace approximation at the start (host),
the chains (`_sampler`), and the draws' diagnostics (ArviZ) and warnings."""

import math
import time
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from ..._errors import ConfigError
from ..._progress import AbstractProgressMeter, QuietProgressMeter, progress_meter
from ..._simulate import SimulationError
from .._options import check_option
from .._problem import CalibrationProblem
from .._references import CHANNEL_UNITS, NUM_CHANNELS
from ._density import Target, log_prior_u
from ._options import (
    CHUNK,
    DIVERGED_FRACTION,
    ESS_PER_CHAIN_WARN,
    NUTS,
    RHAT_WARN,
    U_BOX,
    load_arviz,
    load_blackjax,
)
from ._result import Posterior
from ._sampler import Chains, run_chains


def sample_posterior(
    problem: CalibrationProblem,
    p_start,
    sampler: NUTS = NUTS(),  # noqa: B008 (immutable)
    *,
    prior_only: bool = False,
    progress: bool | AbstractProgressMeter | None = None,
) -> Posterior:
    """Draw from the posterior of `problem`'s free parameters by NUTS (the package
    docstring: likelihood, noise, priors, weights, sampler).

    **Arguments:**

    - `problem`: a `CalibrationProblem` (`build_problem`).
    - `p_start`: natural parameters (the fit's optimum) at which the noise is estimated,
      the Laplace approximation whitens the sampler, and the chains start (jittered).
    - `sampler`: the `NUTS` options (chains, warmup, draws, seed, noise, target
      acceptance rate, tree depth).
    - `prior_only`: sample the prior alone (no runs; every parameter needs finite bounds).
    - `progress`: None or True (text on stderr), False (quiet), or a meter.

    Raises `ConfigError` on bad options or without blackjax/arviz, `SimulationError` if
    the run fails at `p_start`.
    """
    t_start = time.perf_counter()
    check_option("sampler", sampler, [NUTS], optional=False)
    load_blackjax()
    load_arviz()
    meter = (
        progress
        if isinstance(progress, AbstractProgressMeter)
        else (QuietProgressMeter() if progress is False else progress_meter())
    )
    p_start, u_start = _start(problem, p_start, prior_only)
    like = _likelihood(problem, p_start, sampler.noise, prior_only, meter)
    kinds = problem.objective.kinds
    sqrt_cov = _laplace_sqrt_cov(
        problem, u_start, like.jac, like.kappa_rows, like.weight_rows, kinds
    )
    weights = {r.name: (0.0 if prior_only else float(r.weight)) for r in problem.refs}
    target = Target(
        objective=problem.objective,
        kappa=tuple(jnp.asarray(k) for k in like.kappa),
        weight=jnp.asarray([weights[r.name] for r in problem.refs]),
        center=jnp.asarray(u_start),
        sqrt_cov=jnp.asarray(sqrt_cov),
        prior_only=prior_only,
    )
    n = len(problem.names)
    chains = run_chains(
        target, sampler, n, meter, f"{n} parameter(s), {len(problem.refs)} reference(s)"
    )
    u, p, stats = _draws(problem, chains, sampler, u_start, sqrt_cov)
    _check_chains(stats["diverging"], p)
    post = _posterior(
        problem,
        sampler,
        chains,
        u,
        p,
        stats,
        like,
        weights,
        p_start,
        u_start,
        prior_only,
        time.perf_counter() - t_start,
    )
    worst = max((v for v in post.rhat.values() if math.isfinite(v)), default=math.nan)
    wall = post.wall_time_s
    meter.message(
        f"posterior: {sampler.chains} x {sampler.draws} draws in {wall['total']:.1f} s "
        f"(compile {wall['compile']:.1f} s); max R-hat {worst:.3f}, min bulk ESS "
        f"{min(post.ess_bulk.values()):.0f}, {post.divergences} divergences"
    )
    return post


def _start(problem: CalibrationProblem, p_start, prior_only: bool):
    """``p_start`` checked (its shape, strictly inside the bounds; finite bounds for
    `prior_only`), and its ``u``."""
    names, free = problem.names, problem.free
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
    return p_start, u_start


class _Likelihood(NamedTuple):
    """The noise model at the start: per reference ``sigma`` (per channel) in channel units and
    which channels were estimated, ``kappa = s_rc / sigma_rc`` (0 where unused), the
    Jacobian ``d res / d q`` at the start, and ``kappa`` and ``w_r`` per flat residual
    (None without data: `prior_only`)."""

    sigmas: list
    estimated: list
    kappa: list
    jac: np.ndarray | None
    kappa_rows: np.ndarray | None
    weight_rows: np.ndarray | None


def _likelihood(problem, p_start, noise, prior_only: bool, meter) -> _Likelihood:
    if prior_only:
        refs = problem.refs
        return _Likelihood(
            [np.ones(NUM_CHANNELS) for _ in refs],
            [{} for _ in refs],
            [np.zeros(NUM_CHANNELS) for _ in refs],
            None,
            None,
            None,
        )
    with meter.phase("the noise level and the Laplace approximation at the start"):
        jac, res, _, ok = problem.jacobian(p_start)
    if not ok or not np.all(np.isfinite(jac)):
        raise SimulationError(
            "the run fails at p_start (or its Jacobian is not finite): "
            f"{dict(zip(problem.names, map(float, p_start), strict=True))}"
        )
    sigmas, estimated = _noise(problem, res, noise)
    kappa = [r.scale / s * _used(r) for r, s in zip(problem.refs, sigmas, strict=True)]
    kappa_rows = np.concatenate(
        [np.tile(k, r.ts.size) for k, r in zip(kappa, problem.refs, strict=True)]
    )
    kappa_rows = kappa_rows * np.concatenate([r.mask.ravel() for r in problem.refs])
    weight_rows = np.concatenate(
        [np.full(r.ts.size * NUM_CHANNELS, r.weight) for r in problem.refs]
    )
    return _Likelihood(sigmas, estimated, kappa, jac, kappa_rows, weight_rows)


def _draws(problem, chains: Chains, sampler: NUTS, u_start, sqrt_cov):
    """The kept draws in ``u`` and ``p`` ``(chains, draws, params)``, and the per-draw
    sampler statistics."""
    n_warm, total = sampler.warmup, sampler.warmup + sampler.draws
    # (chains, steps, ...) -> (chains, draws, ...), the draws only.
    rec = {
        k: np.concatenate([np.asarray(r[k]) for r in chains.records], axis=1)[:, n_warm:total]
        for k in chains.records[0]
    }
    u = u_start + rec.pop("z") @ sqrt_cov.T
    n = u.shape[-1]
    to_natural = jax.vmap(problem.objective.to_natural)
    p = np.asarray(to_natural(jnp.asarray(u.reshape(-1, n)))).reshape(u.shape)
    stats = {
        k: rec[k]
        for k in (
            "lp",
            "diverging",
            "acceptance_rate",
            "energy",
            "n_steps",
            "tree_depth",
            "step_size",
        )
    }
    stats["diverging"] = stats["diverging"].astype(bool)
    return u, p, stats


def _diagnostics(names, p) -> tuple[dict, dict, dict]:
    """Rank-normalised split R-hat, bulk and tail ESS by name (ArviZ, natural draws)."""
    import xarray as xr

    az = load_arviz()
    ds = xr.Dataset({nm: (("chain", "draw"), p[..., j]) for j, nm in enumerate(names)})
    found = (az.rhat(ds), az.ess(ds, method="bulk"), az.ess(ds, method="tail"))
    rhat, ess_b, ess_t = ({nm: float(d[nm]) for nm in names} for d in found)
    return rhat, ess_b, ess_t


def _wall(times: list[float], sampler: NUTS, total: float) -> dict:
    """Seconds compiling, warming up and sampling (from the chunks' steady time), and
    in all."""
    first = times[0]
    steady = float(np.median(times[1:])) if len(times) > 1 else 0.0
    per_step = steady / CHUNK
    return {
        "compile": max(first - steady, 0.0),
        "warmup": per_step * sampler.warmup,
        "sampling": per_step * sampler.draws,
        "total": total,
    }


def _posterior(
    problem,
    sampler: NUTS,
    chains: Chains,
    u,
    p,
    stats,
    like: _Likelihood,
    weights,
    p_start,
    u_start,
    prior_only,
    elapsed,
) -> Posterior:
    """The `Posterior`: draws, diagnostics, noise, priors, settings, warnings."""
    names, free, obj = problem.names, problem.free, problem.objective
    rhat, ess_b, ess_t = _diagnostics(names, p)
    divergences = int(stats["diverging"].sum())
    hits = int(np.sum(stats["tree_depth"] >= sampler.max_tree_depth))
    noise_out = {
        r.name: {
            c: {
                "sigma": float(s[list(CHANNEL_UNITS).index(c)]),
                "units": CHANNEL_UNITS[c],
                "estimated": est[c],
            }
            for c in r.channels
        }
        for r, s, est in zip(problem.refs, like.sigmas, like.estimated, strict=True)
        if not prior_only
    }
    reach = np.abs(u - u_start).max(axis=(0, 1))
    warnings = _warnings(
        names, rhat, ess_b, ess_t, divergences, hits, sampler, reach, int((~chains.good).sum())
    )
    options = {
        f: getattr(sampler, f)
        for f in ("chains", "warmup", "draws", "seed", "target_accept", "max_tree_depth")
    }
    settings = {
        **options,
        "prior_only": prior_only,
        "chunk": CHUNK,
        "u_box": U_BOX,
        "transforms": dict(zip(names, obj.kinds, strict=True)),
        "bounds": {c.name: [c.lo, c.hi if math.isfinite(c.hi) else None] for c in free},
    }
    units = [c.unit for c in free]
    return Posterior(
        names=names,
        units=units,
        samples=p,
        unconstrained=u,
        sample_stats=stats,
        rhat=rhat,
        ess_bulk=ess_b,
        ess_tail=ess_t,
        divergences=divergences,
        acceptance_rate=float(stats["acceptance_rate"].mean()),
        step_size=[float(s) for s in np.asarray(chains.carry.step_size)],
        tree_depth_hits=hits,
        noise=noise_out,
        weights=weights,
        priors={c.name: _describe_prior(c, un) for c, un in zip(free, units, strict=True)},
        p_start=p_start,
        settings=settings,
        wall_time_s=_wall(chains.times, sampler, elapsed),
        warnings=warnings,
    )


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
    """Per reference: ``sigma`` (per channel) in channel units (1 where unused), and which
    channels were estimated. ``res`` is the flat scaled residual at ``p_start``."""
    given = dict(given or {})
    names = [r.name for r in problem.refs]
    for ref, table in given.items():
        if ref not in names:
            raise ConfigError(
                f"NUTS.noise.{ref} (posterior.noise.{ref}): no such reference; "
                "references: "
                f"{', '.join(names)}"
            )
        r = problem.refs[names.index(ref)]
        for c in table:
            if c not in r.channels:
                raise ConfigError(
                    f"NUTS.noise.{ref}.{c} (posterior.noise.{ref}.{c}): not a fitted channel "
                    f"of {ref}; its "
                    f"channels: {', '.join(r.channels)}"
                )
    n_used = sum(float(r.mask.sum()) for r in problem.refs)
    dof = max(1.0 - len(problem.free) / n_used, 1e-3)
    sigmas, estimated, start = [], [], 0
    for r in problem.refs:
        block = res[start : start + r.ts.size * NUM_CHANNELS].reshape(r.ts.size, NUM_CHANNELS)
        start += r.ts.size * NUM_CHANNELS
        sigma, est = np.ones(NUM_CHANNELS), {}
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
                    "no noise level to estimate; give NUTS.noise (posterior.noise)"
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


def _warnings(
    names, rhat, ess_b, ess_t, divergences, hits, sampler: NUTS, reach, bad_starts
) -> list[str]:
    chains, draws, depth = sampler.chains, sampler.draws, sampler.max_tree_depth
    out = []
    for j, nm in enumerate(names):
        if chains > 1 and not rhat[nm] <= RHAT_WARN:
            out.append(
                f"{nm}: R-hat {rhat[nm]:.3f} > {RHAT_WARN}: the chains disagree "
                "(run longer, or the posterior is multimodal)"
            )
        low = min(ess_b[nm], ess_t[nm])
        if not low >= ESS_PER_CHAIN_WARN * chains:
            out.append(
                f"{nm}: effective sample size {low:.0f} (bulk {ess_b[nm]:.0f}, tail "
                f"{ess_t[nm]:.0f}) < {ESS_PER_CHAIN_WARN * chains} ({ESS_PER_CHAIN_WARN} "
                f"per chain, {chains} chains): quantiles are rough; run more "
                "draws"
            )
        if reach[j] > U_BOX - 1.0:
            out.append(
                f"{nm}: draws reach the sampler's box |u - u_start| = {U_BOX:g}: the "
                "data and prior do not confine it (an improper prior?)"
            )
    if divergences:
        out.append(
            f"{divergences} divergent transitions of {chains * draws}: the sampler "
            "may miss part of the posterior (failed runs count as divergences)"
        )
    if hits:
        out.append(f"{hits} draws hit the maximum tree depth {depth}: raise max_tree_depth")
    if bad_starts:
        out.append(f"{bad_starts} chain start(s) failed and began at p_start instead")
    return out
