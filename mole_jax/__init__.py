"""mole_jax: a differentiable JAX simulator of a mole-type burrowing robot.

The model is the 3-DOF rigid rod of "Predictive Model of a Mole-Type Burrowing Robot for
Lunar Subsurface Exploration", as fixed by docs/model.md. Units are SI throughout.

float64 is enabled on import (the Table 2 tracking system is stiff and its saved
quantities span ten orders of magnitude); set ``MOLE_JAX_ENABLE_X64=0`` before importing
to keep JAX's float32 default.

Compiled programs are kept in JAX's persistent compilation cache, in
``~/.cache/mole_jax/jax`` (``$XDG_CACHE_HOME`` is honoured), so that a second process
skips compiling; ``MOLE_JAX_CACHE_DIR=/path`` moves it and ``MOLE_JAX_CACHE_DIR=0`` turns
it off. For the solves to be cacheable, ``EQX_ON_ERROR=nan`` is set for the process
unless already set (equinox's checks then give NaN, reported as a failed run, instead of
calling back into Python); see `mole_jax._cache`.
"""

import importlib.metadata as _metadata
import os as _os

import jax as _jax

from ._devices import configure_cpu_devices as _configure_cpu_devices

# One XLA CPU device per usable core (sweeps shard over them): before JAX's backend starts.
_configure_cpu_devices()

if _os.environ.get("MOLE_JAX_ENABLE_X64", "1") != "0":
    _jax.config.update("jax_enable_x64", True)

# Before any submodule imports equinox: the persistent compilation cache and
# ``EQX_ON_ERROR=nan`` (see `mole_jax._cache`).
from ._cache import configure as _configure_cache  # noqa: E402

_configure_cache()

from ._adjoint import InterpolatedAdjoint  # noqa: E402
from ._calibrate import (  # noqa: E402
    CalibrationProblem,
    CalibrationResult,
    Reference,
    Study,
    build_problem,
    calibrate,
    load_study,
    plot_fit,
    read_reference_csv,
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
from ._plot import plot_sweep  # noqa: E402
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

try:
    __version__ = _metadata.version("mole_jax")
except _metadata.PackageNotFoundError:  # a source tree that was never installed
    __version__ = "0+unknown"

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
    "LayeredProfile",
    "LinearProfile",
    "load_design",
    "load_run",
    "load_study",
    "load_sweep",
    "Model",
    "N_STATE",
    "OpenLoop",
    "outputs",
    "P_THRESHOLD",
    "PaperProjection",
    "PDTracking",
    "Plan",
    "plot_fit",
    "plot_sweep",
    "prepare_sweep",
    "radius_from_dls",
    "read_reference_csv",
    "read_toml",
    "Reference",
    "Regolith",
    "Robot",
    "RunConfig",
    "save_times",
    "Scales",
    "scales",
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
