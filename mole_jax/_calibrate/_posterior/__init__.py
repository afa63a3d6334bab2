"""Posterior samples of the calibration parameters by NUTS (blackjax): `sample_posterior`,
its options `NUTS` (a study's ``[posterior]`` table) and its result `Posterior`
(``posterior.nc``, a summary for ``fit.json``, a corner plot). One concern per module:

- `_options`: `NUTS`, the sampler's constants, the optional packages;
- `_density`: the log density (traced): priors in ``u``, the likelihood, the guard;
- `_sampler`: NUTS with Stan's windowed adaptation (traced), and the loop over chunks;
- `_sample`: `sample_posterior`: noise, Laplace whitening, diagnostics, warnings;
- `_result`: `Posterior`, its summary and ``posterior.nc``; `_plot`: the corner plot.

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
averaging of the step size to ``target_accept``, a diagonal metric in ``z`` from the slow
windows) and ``draws`` NUTS draws (`NUTS`). The chains run vmapped (every chain's
gradient of a step in one batched solve), in groups, one per usable core
(`_sampler.chain_groups`: as many as divide the chains), each group's batch in a thread
of its own (a compiled program runs its loops on one thread, so one batch would use one
core; the groups share one compiled program), in chunks of `CHUNK` steps of one compiled
function (parameters and data as arrays: new values, starts, seeds, noise, target
acceptance or step counts do not recompile; a new ``max_tree_depth`` or number of chains
does). The log density's gradient is forward mode through the solve
(``diffrax.ForwardMode``, one tangent per parameter) for up to `_density.FORWARD_MAX`
parameters, reverse mode (``diffrax.RecursiveCheckpointAdjoint``) above: the same
derivative, at the cost that grows with the parameters or the fixed one. A failed run (ok
flag false, non-finite value or gradient) has log density ``-inf`` and gradient 0: NUTS
rejects it (as a divergence).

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

from ._density import log_prior_u as log_prior_u
from ._options import (
    CHUNK as CHUNK,
    DIVERGED_FRACTION as DIVERGED_FRACTION,
    ESS_PER_CHAIN_WARN as ESS_PER_CHAIN_WARN,
    NUTS as NUTS,
    RHAT_WARN as RHAT_WARN,
    U_BOX as U_BOX,
    require_packages as require_packages,
)
from ._result import Posterior as Posterior
from ._sample import sample_posterior as sample_posterior
from ._sampler import warmup_schedule as warmup_schedule
