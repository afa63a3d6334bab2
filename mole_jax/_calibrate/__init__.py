"""Calibration: fit damping, PD gains and soil parameters to reference trajectories.

The fit minimises a weighted least-squares (optionally robust) misfit between the model
and one or more reference trajectories, by gradient descent through the diffrax solve,
and reports how well the data determine the parameters. One concept per module:

- `_references`: reference data (`read_reference_csv`, `Reference`), their channels,
  scales and save times;
- `_parameters`: fittable keys (`FITTABLE`), list components, bounds, frozen keys and
  the ties of the configuration's defaults (``cy`` follows ``cx``);
- `_transforms`: natural parameters <-> the unconstrained ones the optimisers move;
- `_problem`: the loss and its compiled gradient and Jacobian (`CalibrationProblem`,
  `build_problem`);
- `_optimisers` and `_convergence`: Adam and L-BFGS, and the one convergence rule;
- `_statistics`: Gauss-Newton covariance, correlations, identifiability warnings;
- `_result`: `CalibrationResult` (``fit.json``) and `plot_fit`;
- `_study`: study files (`load_study`, `Study`);
- `_calibrate`: `calibrate`, which runs the pieces in order.
"""

from ._calibrate import calibrate as calibrate
from ._convergence import GN_DECREMENT_TOL as GN_DECREMENT_TOL
from ._optimisers import OPTIMIZERS as OPTIMIZERS, SCHEDULES as SCHEDULES
from ._parameters import FITTABLE as FITTABLE
from ._problem import (
    LOSSES as LOSSES,
    CalibrationProblem as CalibrationProblem,
    build_problem as build_problem,
)
from ._references import (
    CHANNEL_UNITS as CHANNEL_UNITS,
    CHANNELS as CHANNELS,
    Reference as Reference,
    read_reference_csv as read_reference_csv,
)
from ._result import CalibrationResult as CalibrationResult, plot_fit as plot_fit
from ._statistics import (
    CORRELATION_WARN as CORRELATION_WARN,
    RELATIVE_ERROR_WARN as RELATIVE_ERROR_WARN,
)
from ._study import Study as Study, load_study as load_study
from ._transforms import TRANSFORMS as TRANSFORMS
