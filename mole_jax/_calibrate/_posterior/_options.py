"""The sampler's options (`NUTS`), its constants, and the optional packages it needs."""

import math

import equinox as eqx

from ..._errors import ConfigError
from .._checks import check_integer, is_number
from .._options import OptionError, _check
from .._references import CHANNEL_UNITS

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


class NUTS(eqx.Module):
    """NUTS with Stan's windowed warmup (`sample_posterior`; the study's ``[posterior]``
    table, the same names).

    - `chains`, `warmup`, `draws`: chains, warmup steps and kept draws per chain.
    - `seed`: of the chains' starts and the sampler.
    - `noise`: ``{reference name: {channel: sigma}}`` in channel units (SI); what it
      omits (None: everything) is estimated from the residuals at the start and held
      fixed.
    - `target_accept`: the step-size adaptation's target acceptance rate, in (0, 1).
    - `max_tree_depth`: NUTS's tree depth cap, 1..15 (at most ``2^depth - 1`` gradient
      evaluations per draw); a new depth compiles the sampler anew, the other fields do
      not (`chains` changes the batch's shape).
    """

    chains: int = 4
    warmup: int = 200
    draws: int = 400
    seed: int = 0
    noise: dict | None = None
    target_accept: float = 0.8
    max_tree_depth: int = 8

    def __check_init__(self):
        _check("NUTS", "chains", check_integer, self.chains, minimum=1)
        _check("NUTS", "warmup", check_integer, self.warmup, minimum=0)
        _check("NUTS", "draws", check_integer, self.draws, minimum=1)
        _check("NUTS", "seed", check_integer, self.seed, minimum=0)
        depth = self.max_tree_depth
        if isinstance(depth, bool) or not isinstance(depth, int) or not 1 <= depth <= 15:
            raise OptionError(
                "NUTS", "max_tree_depth", f"must be an integer in 1..15, got {depth!r}"
            )
        target = self.target_accept
        if not is_number(target) or not 0 < target < 1:
            raise OptionError(
                "NUTS", "target_accept", f"must be a number in (0, 1), got {target!r}"
            )
        _check_noise(self.noise)


def _check_noise(noise) -> None:
    if noise is None:
        return
    if not isinstance(noise, dict):
        raise OptionError(
            "NUTS", "noise", f"must be a table {{reference name: {{channel: sigma}}, got {noise!r}"
        )
    for ref, table in noise.items():
        if not isinstance(table, dict):
            raise OptionError(
                "NUTS",
                "noise",
                f"must be a table {{channel: sigma}} "
                f"(channels: {', '.join(CHANNEL_UNITS)}), got {table!r}",
                sub=f".{ref}",
            )
        for c, s in table.items():
            if c not in CHANNEL_UNITS:
                raise OptionError(
                    "NUTS",
                    "noise",
                    f"is not a channel; channels: {', '.join(CHANNEL_UNITS)}",
                    sub=f".{ref}.{c}",
                )
            if not is_number(s) or not (s > 0 and math.isfinite(s)):
                raise OptionError(
                    "NUTS",
                    "noise",
                    f"must be a positive number ({CHANNEL_UNITS[c]}), got {s!r}",
                    sub=f".{ref}.{c}",
                )


def require_packages() -> None:
    """`ConfigError` (naming the extra to install) unless blackjax and arviz import."""
    load_blackjax()
    load_arviz()


def load_blackjax():
    try:
        import blackjax.mcmc.nuts
    except ImportError:
        raise ConfigError(f"posterior sampling needs blackjax and arviz: {_INSTALL}") from None
    return blackjax


def load_arviz():
    try:
        import arviz
    except ImportError:
        raise ConfigError(f"posterior sampling needs blackjax and arviz: {_INSTALL}") from None
    return arviz
