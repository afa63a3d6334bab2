"""Design by gradient: constrained optimisation of a run's design keys (``docs/design.md``)."""

from ._design import DesignResult as DesignResult, design as design
from ._metrics import METRICS as METRICS
from ._study import (
    DesignError as DesignError,
    DesignStudy as DesignStudy,
    load_design as load_design,
    study_from_dict as study_from_dict,
)
