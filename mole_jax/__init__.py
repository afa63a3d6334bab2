"""mole_jax: a differentiable JAX simulator of a mole-type burrowing robot.

The model is the 3-DOF rigid rod of "Predictive Model of a Mole-Type Burrowing Robot for
Lunar Subsurface Exploration", as fixed by docs/model.md. Units are SI throughout.

Importing mole_jax changes one thing in the process: it enables float64 (the Table 2
tracking system is stiff and its saved quantities span ten orders of magnitude; JAX's x64
flag must be on before the first model array is made, and a model can be built right
after the import); set ``MOLE_JAX_ENABLE_X64=0`` before importing to keep JAX's float32
default. Everything else the ``mole-jax`` command sets up for its speed (the persistent
compilation cache, ``EQX_ON_ERROR=nan`` so that the solves can be cached, one XLA CPU
device per core for sweeps) is the explicit call `setup`; see docs/process.md.
"""

import os as _os

import jax as _jax

# Before any model array exists (the only process-wide setting made on import; the rest
# is `setup`, docs/process.md).
if _os.environ.get("MOLE_JAX_ENABLE_X64", "1") != "0":
    _jax.config.update("jax_enable_x64", True)

from ._adjoint import InterpolatedAdjoint  # noqa: E402
from ._cache import setup  # noqa: E402
from ._calibrate import (  # noqa: E402
    LBFGS,
    NUTS,
    Adam,
    CalibrationProblem,
    CalibrationResult,
    LevenbergMarquardt,
    MultiStart,
    Posterior,
    ProfileLikelihood,
    Reference,
    Robust,
    Study,
    build_problem,
    calibrate,
    load_study,
    plot_fit,
    read_reference_csv,
    sample_posterior,
)
from ._config import (  # noqa: E402
    KEYS,
    SOLVERS,
    ConfigError,
    Key,
    Members,
    RunConfig,
    default_config_toml,
    gravity_value,
    load_members,
    load_run,
    read_toml,
)
from ._control import (  # noqa: E402
    TABLE2_KD,
    TABLE2_KP,
    AbstractDriver,
    OpenLoop,
    PDTracking,
)
from ._design import (  # noqa: E402
    DesignError,
    DesignResult,
    DesignStudy,
    design,
    load_design,
)
from ._dynamics import N_STATE, STATE_NAMES, Damping, Model  # noqa: E402
from ._outputs import (  # noqa: E402
    EXTRA_COLUMNS,
    P_THRESHOLD,
    TRAJECTORY_COLUMNS,
    UNITS,
    Scales,
    borehole_ratio,
    outputs,
    scales,
)
from ._plan import DLS_LENGTH, Plan, PreparedPlan, dls_from_radius, radius_from_dls  # noqa: E402
from ._progress import (  # noqa: E402
    AbstractProgressMeter,
    QuietProgressMeter,
    TextProgressMeter,
)
from ._regolith import (  # noqa: E402
    GRAVITY,
    AbstractProfile,
    AbstractProjection,
    ConstantProfile,
    LayeredProfile,
    LinearProfile,
    PaperProjection,
    Regolith,
    TabulatedProfile,
    TensorProjection,
)
from ._robot import Robot  # noqa: E402
from ._rosenbrock import (  # noqa: E402
    AbstractLinearSolve,
    AbstractRosenbrock,
    DenseLU,
    Rodas4P,
    Rodas4P2,
    RodasInterpolation,
    Ros3,
    SecondOrderBlocks,
)
from ._sensitivity import SensitivityAdjoint  # noqa: E402
from ._simulate import (  # noqa: E402
    DEFAULT_MAX_STEPS,
    SimulationError,
    Solution,
    SolverConfig,
    save_times,
    simulate,
    solve,
)
from ._sweep import (  # noqa: E402
    Sweep,
    SweepError,
    SweepSpec,
    load_sweep,
    prepare as prepare_sweep,
    sweep,
)
from ._sweep._plots import plot_sweep  # noqa: E402
from ._version import __version__ as __version__  # noqa: E402

__all__ = [
    "AbstractProgressMeter",
    "default_config_toml",
    "Key",
    "KEYS",
    "load_members",
    "Members",
    "QuietProgressMeter",
    "TextProgressMeter",
    "AbstractDriver",
    "AbstractProfile",
    "AbstractProjection",
    "borehole_ratio",
    "Adam",
    "build_problem",
    "calibrate",
    "CalibrationProblem",
    "CalibrationResult",
    "ConfigError",
    "ConstantProfile",
    "Damping",
    "design",
    "DesignError",
    "DesignResult",
    "DesignStudy",
    "DEFAULT_MAX_STEPS",
    "dls_from_radius",
    "DLS_LENGTH",
    "EXTRA_COLUMNS",
    "GRAVITY",
    "gravity_value",
    "InterpolatedAdjoint",
    "SensitivityAdjoint",
    "LayeredProfile",
    "LBFGS",
    "LevenbergMarquardt",
    "LinearProfile",
    "load_design",
    "load_run",
    "load_study",
    "load_sweep",
    "Model",
    "MultiStart",
    "N_STATE",
    "NUTS",
    "OpenLoop",
    "outputs",
    "P_THRESHOLD",
    "PaperProjection",
    "PDTracking",
    "Plan",
    "Posterior",
    "ProfileLikelihood",
    "plot_fit",
    "plot_sweep",
    "prepare_sweep",
    "radius_from_dls",
    "read_reference_csv",
    "read_toml",
    "Reference",
    "Regolith",
    "Robust",
    "Robot",
    "RunConfig",
    "save_times",
    "sample_posterior",
    "Scales",
    "scales",
    "setup",
    "simulate",
    "SimulationError",
    "Solution",
    "solve",
    "SolverConfig",
    "SOLVERS",
    "AbstractLinearSolve",
    "AbstractRosenbrock",
    "DenseLU",
    "PreparedPlan",
    "Rodas4P",
    "Rodas4P2",
    "RodasInterpolation",
    "Ros3",
    "SecondOrderBlocks",
    "STATE_NAMES",
    "Study",
    "Sweep",
    "sweep",
    "SweepError",
    "SweepSpec",
    "TABLE2_KD",
    "TABLE2_KP",
    "TabulatedProfile",
    "TensorProjection",
    "TRAJECTORY_COLUMNS",
    "UNITS",
]
