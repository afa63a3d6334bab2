"""mole_jax: a differentiable JAX simulator of a mole-type burrowing robot.

The model is the 3-DOF rigid rod of "Predictive Model of a Mole-Type Burrowing Robot for
Lunar Subsurface Exploration", as fixed by MODEL.md. Units are SI throughout.

float64 is enabled on import (the Table 2 tracking system is stiff and its saved
quantities span ten orders of magnitude); set ``MOLE_JAX_ENABLE_X64=0`` before importing
to keep JAX's float32 default.
"""

import os as _os

import jax as _jax

if _os.environ.get("MOLE_JAX_ENABLE_X64", "1") != "0":
    _jax.config.update("jax_enable_x64", True)

from ._config import (  # noqa: E402
    SOLVERS,
    ConfigError,
    RunConfig,
    gravity_value,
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
from ._plan import DLS_LENGTH, Plan, dls_from_radius, radius_from_dls  # noqa: E402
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
from ._simulate import (  # noqa: E402
    DEFAULT_MAX_STEPS,
    SimulationError,
    Solution,
    SolverConfig,
    save_times,
    simulate,
    solve,
)

# Higher-level modules (sweeps, calibration) register their public names below.

__version__ = "0.1.0"
