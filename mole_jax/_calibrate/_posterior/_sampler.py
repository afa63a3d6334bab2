"""The sampler (traced): NUTS with Stan's windowed adaptation, the chains in vmapped
batches (`chunk`), and the host loop over its chunks (`run_chains`), the batches of a
chunk in threads at once (`chain_groups`)."""

import time
from concurrent.futures import ThreadPoolExecutor
from typing import Any, NamedTuple

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from ..._devices import usable_cores
from ..._progress import AbstractProgressMeter
from ._density import Target, guarded
from ._options import CHUNK, NUTS, load_blackjax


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
    return _Adapt(
        mu=jnp.log(10.0) + log_eps,
        h_bar=zero,
        t=zero,
        log_eps=log_eps,
        log_eps_bar=zero,
        count=zero,
        mean=jnp.zeros(n, dtype),
        m2=jnp.zeros(n, dtype),
    )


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
    a = _Adapt(
        mu=a.mu,
        h_bar=h_bar,
        t=t,
        log_eps=log_eps,
        log_eps_bar=log_eps_bar,
        count=count,
        mean=mean,
        m2=m2,
    )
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

#: XLA's options for the sampler's programs: at optimisation level 1 a chunk of NUTS
#: steps ran about 20 % faster and compiled as fast (benchmarks/RESULTS.md, "The
#: posterior's gradient").
XLA_OPTIONS = {"xla_backend_optimization_level": 1}


@eqx.filter_jit(compiler_options=XLA_OPTIONS)
def init_chains(z0, step_size, keys, target: Target):
    """Every chain's first NUTS state; a start whose density is not finite is moved to
    ``z = 0`` (``p_start``). The last row of ``z0`` is that fallback."""
    nuts = load_blackjax().mcmc.nuts
    logdensity = guarded(target)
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


@eqx.filter_jit(compiler_options=XLA_OPTIONS)
@eqx.debug.assert_max_traces(max_traces=None)
def chunk(carry: _Carry, schedule, target: Target, target_accept, max_depth: int):
    """`CHUNK` steps of every chain of ``carry``. ``schedule`` per step: (warmup, slow,
    window_end, last warmup step) as 0/1 floats. Returns the new carry and the per-step
    records, ``(chains, steps, ...)``."""
    steps = _steps(target, target_accept, max_depth)
    fields = (carry.state, carry.adapt, carry.step_size, carry.metric, carry.key)
    out, records = jax.vmap(lambda args: jax.lax.scan(steps, args, schedule))(fields)
    return _Carry(*out), records


def _steps(target: Target, target_accept, max_depth: int):
    """One chain's NUTS step with the adaptation, as a `jax.lax.scan` body."""
    kernel = load_blackjax().mcmc.nuts.build_kernel()
    logdensity = guarded(target)

    def step(c, flags):
        state, adapt, step_size, metric, key = c
        warm, slow, window_end, last = flags[0], flags[1], flags[2], flags[3]
        key, sub = jax.random.split(key)
        new, info = kernel(sub, state, logdensity, step_size, metric, max_num_doublings=max_depth)
        accept = jnp.where(jnp.isfinite(info.acceptance_rate), info.acceptance_rate, 0.0)
        adapted, new_metric = _adapt_step(
            adapt, new.position, accept, target_accept, slow, window_end
        )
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

    return step


def chain_groups(n_chains: int) -> int:
    """Into how many groups the chains are split, each group a batch run by its own
    thread: as many as there are usable cores, or fewer so that they divide the chains
    evenly. A compiled program runs its loops on one thread, so one batch of every chain
    would use one core; the groups' batches run at once, outside Python's lock, through
    one compiled program (a group's size is its structure)."""
    cores = usable_cores()
    return max(k for k in range(1, min(cores, n_chains) + 1) if n_chains % k == 0)


def _run_groups(carries: list, schedule, target, accept, depth) -> tuple[list, dict]:
    """`chunk` of each group's carry, the groups in threads at once; returns the new
    carries and the records of every chain, the groups in order along the first axis."""
    if len(carries) == 1:
        carry, record = chunk(carries[0], schedule, target, accept, depth)
        return [carry], jax.block_until_ready(record)

    def run(c):
        # JAX's dtype-promotion setting is per thread, and part of the compiled
        # program's key: the group's thread takes the caller's (blackjax's "standard").
        with jax.numpy_dtype_promotion("standard"):
            return jax.block_until_ready(chunk(c, schedule, target, accept, depth))

    with ThreadPoolExecutor(len(carries), thread_name_prefix="mole_jax-chains") as pool:
        done = list(pool.map(run, carries))
    records = jax.tree.map(lambda *xs: np.concatenate([np.asarray(x) for x in xs]),
                           *[r for _, r in done])  # fmt: skip
    return [c for c, _ in done], records


def _split(carry: _Carry, groups: int) -> list:
    """``carry``'s chains as ``groups`` carries of equal size, in order."""
    size = carry.step_size.shape[0] // groups
    return [jax.tree.map(lambda x, k=k: x[k * size : (k + 1) * size], carry) for k in range(groups)]


def _join(carries: list) -> _Carry:
    return carries[0] if len(carries) == 1 else jax.tree.map(
        lambda *xs: jnp.concatenate(xs), *carries
    )  # fmt: skip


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


class Chains(NamedTuple):
    """What `run_chains` returns: the final carry, which starts were usable, the
    per-step records ``(chains, steps, ...)`` of every chunk, and each chunk's wall time
    (s; the first includes compiling)."""

    carry: _Carry
    good: jax.Array
    records: list[dict]
    times: list[float]


def run_chains(
    target: Target, sampler: NUTS, n: int, meter: AbstractProgressMeter, what: str
) -> Chains:
    """`sampler`'s chains from ``z ~ N(0, I)`` (``z = 0``, the start, where that fails):
    the warmup (`warmup_schedule`) and the draws, in chunks of `CHUNK` steps of one
    compiled function; ``what`` describes the problem on the compiling line."""
    n_chains = sampler.chains
    rng = np.random.default_rng(sampler.seed)
    z0 = np.concatenate([rng.standard_normal((n_chains, n)), np.zeros((1, n))])
    keys = jax.random.split(jax.random.key(sampler.seed), n_chains)
    n_warm, n_draws = sampler.warmup, sampler.draws
    total = n_warm + n_draws
    flags = np.concatenate([warmup_schedule(n_warm), np.zeros((n_draws, 4))])
    n_chunks = -(-total // CHUNK)
    flags = np.concatenate([flags, np.zeros((n_chunks * CHUNK - total, 4))])
    accept = jnp.asarray(float(sampler.target_accept))
    depth = sampler.max_tree_depth
    records, times = [], []
    # blackjax is not written for strict dtype promotion.
    with jax.numpy_dtype_promotion("standard"):
        t0 = time.perf_counter()
        with meter.phase(
            f"compiling the posterior's log density and NUTS ({n_chains} chains, {what})"
        ):
            # The step size of the positions' dtype: a weak-typed one gave the first
            # carry other types than the chunks return, and the second chunk compiled anew.
            step = jnp.asarray(0.5, z0.dtype)
            carry, good = init_chains(jnp.asarray(z0), step, keys, target)
            # One compile for every group (ahead of time, so that the groups' threads
            # find it rather than each compiling it at once).
            carries = _split(carry, chain_groups(n_chains))
            first = jnp.asarray(flags[:CHUNK])
            chunk.lower(carries[0], first, target, accept, depth).compile()
            carries, record = _run_groups(carries, first, target, accept, depth)
        times.append(time.perf_counter() - t0)
        records.append(record)
        meter.init(f"NUTS: {n_warm} warmup + {n_draws} draws per chain", total=total, unit="steps")
        for k in range(1, n_chunks):
            t0 = time.perf_counter()
            schedule = jnp.asarray(flags[k * CHUNK : (k + 1) * CHUNK])
            carries, record = _run_groups(carries, schedule, target, accept, depth)
            times.append(time.perf_counter() - t0)
            records.append(record)
            div = int(np.sum(np.asarray(record["diverging"])[-max(0, (k + 1) * CHUNK - n_warm) :]))
            meter.step(
                min((k + 1) * CHUNK, total),
                f"step size {float(np.median(np.asarray(_join(carries).step_size))):.3g}, "
                f"divergences in this chunk {div}",
            )
        meter.close()
    return Chains(_join(carries), good, records, times)
