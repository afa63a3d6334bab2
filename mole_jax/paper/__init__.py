"""The paper's Figures 8-12, 14-15 and 16-22 as data, and the runner that regenerates them.

Each figure is a `FigureSpec`: its sweeps (run by `mole_jax.sweep`), a plot that only
draws from the finished datasets, and checks that turn the datasets into `Finding`s (the
paper's claim, what the model gives, a verdict). `write_figures` runs the specs, under
one or every `Reading` of the paper's ambiguities (soil memory, actuation, projection;
docs/model.md sections 3-5), and writes the PNGs, ``figures.md`` and ``figures.json``.
"""

from ._readings import DEFAULT_READING, READINGS, Reading, parse_readings
from ._registry import FIGURES
from ._report import render_json, render_markdown, render_matrix
from ._runner import run_figure, write_figures
from ._spec import Check, FigureResult, FigureSpec, FigureSweep, Finding

__all__ = [
    "DEFAULT_READING",
    "FIGURES",
    "READINGS",
    "Check",
    "FigureResult",
    "FigureSpec",
    "FigureSweep",
    "Finding",
    "Reading",
    "parse_readings",
    "render_json",
    "render_markdown",
    "render_matrix",
    "run_figure",
    "write_figures",
]
