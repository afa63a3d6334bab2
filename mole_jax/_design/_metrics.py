"""The run metrics of ``summary.json`` as traced functions, exact and smooth.

A design optimises the metrics a run reports (`mole_jax._run.METRIC_DEFINITIONS`): the
exact values here are `mole_jax._run.batch_metrics` itself, traced (``xp=jax.numpy``),
and a test holds them equal to `mole_jax._run.metrics` of a run.

**Smooth surrogates.** A maximum over the saved times is not differentiable where the
maximum moves from one saved time to another, which a gradient-based optimiser meets
at every step where a constraint on it is active. The optimiser therefore sees the
log-sum-exp

    smax_tau(a) = M + tau log sum_i exp((a_i - M) / tau),  M = max_i a_i,

with a temperature ``tau`` in the metric's own unit. It is smooth, it is never below
the maximum and it exceeds it by at most ``tau log N`` (``N`` saved times; by about
``tau log k`` where ``k`` samples lie within ``tau`` of the peak). A constraint
``smax <= bound`` is therefore conservative: the exact maximum satisfies it too. The
design reports the exact metrics of its result.

The surrogate of the largest tracking error runs over its square, computed from its
components: the distance itself has no derivative where it is 0 (at the start of every
run), and ``d sqrt`` there would put NaN into every derivative.
"""

import jax.numpy as jnp

from .._custom_types import Array
from .._outputs import P_THRESHOLD
from .._run import batch_metrics

#: Metrics that are maxima over the saved times: optimised through `smooth_max`.
MAXIMA = (
    "max_Rc_over_R",
    "max_F_over_P",
    "max_FM_over_P",
    "max_error",
    "max_P",
    "max_F",
    "max_M",
)
#: Metrics that are smooth functions of the saved states.
SMOOTH = (
    "final_x",
    "final_y",
    "final_theta",
    "final_theta_deg",
    "mean_Rc_over_R",
    "rms_error",
    "work",
    "dissipation",
)
#: Metrics a design may use beyond ``summary.json``'s: ``duration``, the run's length, s
#: (the last saved time; minimising it is "as fast as possible").
EXTRA = ("duration",)
#: Metrics that need a plan (PD tracking): undefined for open-loop runs.
TRACKING_ONLY = ("max_Rc_over_R", "mean_Rc_over_R", "rms_error", "max_error")
METRICS = (*SMOOTH, *MAXIMA, *EXTRA)


def smooth_max(a: Array, tau: Array, mask: Array | None = None) -> Array:
    """``smax_tau(a)`` over the last axis (see the module docstring), ``tau`` a scalar or
    one per row; entries where ``mask`` is false take no part."""
    if mask is None:
        mask = jnp.ones(a.shape, bool)
    tau = jnp.asarray(tau)
    safe = jnp.where(mask, a, -jnp.inf)
    m = jnp.max(safe, axis=-1, keepdims=True)
    m = jnp.where(jnp.isfinite(m), m, 0.0)
    # Masked entries get weight exp(-inf) = 0, and their (finite) values no cotangent.
    z = jnp.where(mask, (jnp.where(mask, a, 0.0) - m) / tau[..., None], -jnp.inf)
    return m[..., 0] + tau * jnp.log(jnp.sum(jnp.exp(z), axis=-1))


def _samples(o: dict[str, Array], name: str) -> tuple[Array, Array]:
    """The saved values a maximum metric runs over, and where they are defined."""
    if name == "max_error":
        e2 = (o["x_ref"] - o["x"]) ** 2 + (o["y_ref"] - o["y"]) ** 2
        return e2, jnp.isfinite(e2)
    if name in ("max_F_over_P", "max_FM_over_P"):
        num = o["F"] if name == "max_F_over_P" else o["F_M"]
        p = o["P"]
        ok = jnp.abs(p) >= P_THRESHOLD
        r = num / jnp.where(ok, p, 1.0)
        return jnp.abs(r), ok
    column = {"max_Rc_over_R": "Rc_over_R", "max_P": "P", "max_F": "F", "max_M": "M"}[name]
    a = o[column]
    if name in ("max_F", "max_M"):
        a = jnp.abs(a)
    return jnp.where(jnp.isfinite(a), a, 0.0), jnp.isfinite(a)


def exact_metrics(o: dict[str, Array]) -> dict[str, Array]:
    """Every metric of `METRICS`, exact, of a block of runs' outputs (`mole_jax.outputs`,
    saved times on the last axis): `mole_jax._run.batch_metrics`, traced, and
    ``duration``."""
    return {**batch_metrics(o, xp=jnp), "duration": o["t"][..., -1]}


def metric(o: dict[str, Array], name: str, tau: Array) -> Array:
    """The smooth surrogate of metric ``name`` of a block of runs' outputs: a maximum at
    temperature ``tau`` (the metric's unit), any other metric exact (it is its own
    surrogate; `exact_metrics`)."""
    if name not in MAXIMA:
        return exact_metrics(o)[name]
    a, mask = _samples(o, name)
    if name == "max_error":
        # The surrogate runs over the squared error. Smoothing e^2 at 2 e tau smooths e at
        # about tau. The temperature is part of the surrogate and is differentiated with
        # it (a derivative without it would not be the surrogate's); kept >= tau, the
        # square root never sees 0.
        peak = jnp.max(jnp.where(mask, a, -jnp.inf), axis=-1)
        e = jnp.sqrt(jnp.maximum(peak, tau**2))
        return jnp.sqrt(smooth_max(a, 2 * e * tau, mask))
    return smooth_max(a, tau, mask)
