"""When a fit has converged: one rule (`Convergence`) for both optimisers, and the
Gauss-Newton check at the end (`confirm`).

After each accepted step ``k``: converged when the relative loss change ``|L_k - L_{k-1}|
/ L_k < ftol`` (default 1e-8) for ``patience`` (5) consecutive steps, or ``max |dL/du| <
gtol L`` (default 1e-6: a 1 % change of any parameter changes the loss by less than
``gtol`` percent, at first order). Where L-BFGS stalls (a line search with no decrease, a
predicted decrease ``g.d/2 < ftol L``, or a step gaining less than 1e-6 of the loss, its
noise floor: adaptive steps make it rough at about 1e-6 relative), it goes on in
coordinates whitened by the Gauss-Newton Hessian there (`_optimisers`); a second stall at
a freshly whitened point ends the fit. Otherwise the step budget ends the fit.

Whatever the optimiser says, the fit counts as converged only if a Gauss-Newton step at
the end would lower the loss by less than `GN_DECREMENT_TOL` (0.1 %): this catches
plateaus where the gradient vanishes without a minimum (for example a parameter the data
cannot see wandering off).
"""

import dataclasses

import numpy as np

#: A fit is converged only if a Gauss-Newton step would lower the loss by less than this
#: fraction (checked at the end, whatever the optimiser's own criterion said).
GN_DECREMENT_TOL = 1e-3
#: Relative roughness of the loss (adaptive solver steps): decreases predicted below
#: this fraction of the loss cannot be resolved by a line search.
NOISE_FLOOR = 1e-6


@dataclasses.dataclass(frozen=True)
class Convergence:
    """The convergence rule: ``ftol`` and ``patience`` on the relative loss change,
    ``gtol`` on the gradient relative to the loss."""

    ftol: float = 1e-8
    gtol: float = 1e-6
    patience: int = 5

    def small_gradient(self, value: float, grad: np.ndarray) -> bool:
        """``max |dL/du| < gtol L``."""
        return bool(np.max(np.abs(grad)) < self.gtol * value)

    def small_decrease(self, decrease: float, value: float) -> bool:
        """A predicted decrease below ``ftol L``."""
        return decrease < self.ftol * value

    def after_step(self, quiet: int, old: float, new: float, grad: np.ndarray):
        """Accepting a step from loss ``old`` to ``new`` with gradient ``grad``, after
        ``quiet`` steps in a row with a small change: the new count, and the reason the
        fit has converged (None: not yet)."""
        rel = abs(new - old) / max(abs(new), 1e-300)
        quiet = quiet + 1 if rel < self.ftol else 0
        if quiet >= self.patience:
            return quiet, f"relative loss change < ftol for {self.patience} steps"
        if self.small_gradient(new, grad):
            return quiet, "gradient below gtol"
        return quiet, None


def confirm(converged: bool, reason: str, decrement: float) -> tuple[bool, list[str]]:
    """The optimiser's verdict checked against the Gauss-Newton ``decrement`` (the
    relative loss decrease a full Gauss-Newton step would bring), with a warning if
    it is overturned."""
    if not (converged and decrement > GN_DECREMENT_TOL):
        return converged, []
    return False, [
        f"the optimizer stopped ({reason}) but a Gauss-Newton step would still lower the "
        f"loss by about {decrement:.1%}: a plateau or poor conditioning, not a "
        "minimum; try other starting values, bounds, or freezing undetermined parameters"
    ]
