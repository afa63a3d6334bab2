"""`FIGURES`: every figure spec by name, in the paper's order."""

from ._open_loop import OPEN_LOOP_FIGURES
from ._spec import FigureSpec
from ._tracking import TRACKING_FIGURES

#: Figure name (``"8"``, ``"14-15"``, ...) -> its `FigureSpec`.
FIGURES: dict[str, FigureSpec] = {**OPEN_LOOP_FIGURES, **TRACKING_FIGURES}
