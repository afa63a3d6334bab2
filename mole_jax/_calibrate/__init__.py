"""Calibration: fit damping, PD gains and soil parameters to reference trajectories.

The fit minimises a weighted least-squares (optionally robust) misfit between the model
and one or more reference trajectories, by Levenberg-Marquardt on the forward-mode
Jacobian through the diffrax solve (or Adam / L-BFGS on its gradient), and reports how
well the data determine the parameters (``docs/calibration.md``). One concept per module:

- `_references`: reference data (`read_reference_csv`, `Reference`), their channels,
  scales, missing values, samples on plan jumps, sensor offsets and biases;
- `_parameters`: fittable keys (`FITTABLE`), list components, sensor parameters, bounds,
  frozen keys and the ties of the configuration's defaults (``cy`` follows ``cx``);
- `_options`: the fit's options as objects: the optimisers (`LevenbergMarquardt`,
  `LBFGS`, `Adam`), `Robust`, `MultiStart`, `ProfileLikelihood`;
- `_transforms`: natural parameters <-> the unconstrained ones the optimisers move;
- `_loss`: the (robust) loss of scaled residuals, for NumPy and jax.numpy alike;
- `_problem`: the loss, its compiled gradient, and the one compiled program of residuals
  and their Jacobian for a batch of points (`CalibrationProblem`, `build_problem`);
- `_lm`: batched Levenberg-Marquardt, the default optimiser;
- `_optimisers` and `_convergence`: Adam and L-BFGS, and the convergence rules;
- `_statistics`: Gauss-Newton covariance, correlations, identifiability warnings;
- `_outliers`: robust residual scales, outliers, the robust fit's ``delta``;
- `_multistart`: starting points and the distinct optima of a multi-start fit;
- `_profile`: profile likelihood intervals;
- `_posterior`: posterior samples by NUTS (`sample_posterior`, `NUTS`, `Posterior`;
  optional extra ``posterior``), a package by concern;
- `_result`: `CalibrationResult` (``fit.json``) and `plot_fit`; `_report`: ``fit.html``;
- `_study`: study files (`load_study`, `Study`);
- `_calibrate`: `calibrate`, which runs the pieces in order.
"""

from ._calibrate import calibrate as calibrate
from ._convergence import GN_DECREMENT_TOL as GN_DECREMENT_TOL
from ._loss import LOSSES as LOSSES
from ._options import (
    LBFGS as LBFGS,
    OPTIMIZERS as OPTIMIZERS,
    SCHEDULES as SCHEDULES,
    Adam as Adam,
    LevenbergMarquardt as LevenbergMarquardt,
    MultiStart as MultiStart,
    OptionError as OptionError,
    ProfileLikelihood as ProfileLikelihood,
    Robust as Robust,
)
from ._outliers import OUTLIER_THRESHOLD as OUTLIER_THRESHOLD
from ._parameters import FITTABLE as FITTABLE
from ._posterior import (
    NUTS as NUTS,
    Posterior as Posterior,
    sample_posterior as sample_posterior,
)
from ._problem import CalibrationProblem as CalibrationProblem, build_problem as build_problem
from ._profile import CHI2_95 as CHI2_95
from ._references import (
    CHANNEL_UNITS as CHANNEL_UNITS,
    CHANNELS as CHANNELS,
    Reference as Reference,
    read_reference_csv as read_reference_csv,
)
from ._report import write_report as write_report
from ._result import CalibrationResult as CalibrationResult, plot_fit as plot_fit
from ._statistics import (
    CORRELATION_WARN as CORRELATION_WARN,
    RELATIVE_ERROR_WARN as RELATIVE_ERROR_WARN,
)
from ._study import Study as Study, load_study as load_study
from ._transforms import TRANSFORMS as TRANSFORMS
