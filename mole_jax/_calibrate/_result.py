"""What a fit reports: `CalibrationResult` (its ``fit.json`` form, `to_json`) and its plots
(`plot_fit`)."""

import dataclasses
import math
import pathlib
import re

import numpy as np

from .._plot import pyplot
from ._references import CHANNEL_UNITS


@dataclasses.dataclass
class CalibrationResult:
    """What `calibrate` found. Values in SI; the loss is defined in `_problem`, the
    statistics in `_statistics`.

    - `parameters`, `std_error`, `relative_std_error`: by requested key (lists for list
      keys; frozen components keep their value and have ``None`` errors).
    - `names`, `values`, `errors`: per free component (``"control.kp[1]"``).
    - `correlation`: matrix over `names`.
    - `loss_initial`, `loss_final`, `loss_history` (one value per step, the first is the
      start), `converged`, `stop_reason`, `gauss_newton_decrement`, `steps`,
      `evaluations`, `warnings`.
    - `rms_before`, `rms_after`: per reference, per channel, in channel units.
    - `identifiability`: the covariance's eigen-directions in log parameters
      (relative standard error and normalised direction), least determined first.
    - `settings`: the options of the fit; `wall_time_s`; `references`: per reference its
      times, data and the model before and after (for `plot_fit`).
    """

    parameters: dict
    std_error: dict
    relative_std_error: dict
    names: list[str]
    values: np.ndarray
    errors: list
    correlation: np.ndarray
    loss_initial: float
    loss_final: float
    loss_history: list[float]
    converged: bool
    stop_reason: str
    gauss_newton_decrement: float
    steps: int
    evaluations: int
    warnings: list[str]
    rms_before: dict
    rms_after: dict
    identifiability: list[dict]
    settings: dict
    wall_time_s: float
    references: list = dataclasses.field(repr=False, default_factory=list)

    def to_json(self) -> dict:
        """The ``fit.json`` content (JSON-ready: non-finite correlations are None)."""
        corr = [[_finite_or_none(v) for v in row] for row in self.correlation]
        return {
            "parameters": self.parameters,
            "std_error": self.std_error,
            "relative_std_error": self.relative_std_error,
            "correlation": {"parameters": self.names, "matrix": corr},
            "loss_initial": self.loss_initial,
            "loss_final": self.loss_final,
            "converged": self.converged,
            "stop_reason": self.stop_reason,
            "gauss_newton_decrement": self.gauss_newton_decrement,
            "steps": self.steps,
            "evaluations": self.evaluations,
            "warnings": self.warnings,
            "rms_before": self.rms_before,
            "rms_after": self.rms_after,
            "loss_history": self.loss_history,
            "identifiability": self.identifiability,
            "settings": self.settings,
            "wall_time_s": self.wall_time_s,
            "units": "SI (m, kg, s, N, rad); rms in channel units",
        }


def _finite_or_none(v):
    v = float(v)
    return v if math.isfinite(v) else None


def plot_fit(result: CalibrationResult, out: pathlib.Path) -> list[str]:
    """Write ``fit_<reference>.png`` (per channel: data, before and after; residuals) and
    ``loss_history.png`` into ``out``; returns the file names."""
    plt = pyplot()
    files = [_plot_reference(plt, ref, out) for ref in result.references]
    fig, a = plt.subplots(figsize=(7, 4), layout="constrained")
    hist = np.asarray(result.loss_history)
    a.semilogy(np.arange(hist.size), hist, "C0.-", ms=3)
    a.set_xlabel("optimizer step")
    a.set_ylabel("loss L [-] (weighted, scaled least squares)")
    a.set_title(f"loss history ({result.settings['optimizer']}; {result.stop_reason})")
    a.grid(alpha=0.3, which="both")
    fig.savefig(out / "loss_history.png", dpi=110)
    plt.close(fig)
    return [*files, "loss_history.png"]


def _plot_reference(plt, ref: dict, out: pathlib.Path) -> str:
    chans = ref["channels"]
    fig, ax = plt.subplots(len(chans), 2, figsize=(12, 2.6 * len(chans) + 0.6),
                           squeeze=False, layout="constrained")  # fmt: skip
    t = ref["t"]
    for i, c in enumerate(chans):
        unit = CHANNEL_UNITS[c]
        a = ax[i, 0]
        a.plot(t, ref["data"][c], ".", ms=3, color="0.4", label="reference data")
        a.plot(t, ref["before"][c], "C1--", lw=1.2, label="start (before)")
        a.plot(t, ref["after"][c], "C0", lw=1.4, label="fitted (after)")
        a.set_ylabel(f"{c} [{unit}]")
        a.grid(alpha=0.3)
        if i == 0:
            a.legend(fontsize=8)
            a.set_title("fit against reference")
        a = ax[i, 1]
        a.plot(t, ref["data"][c] - ref["after"][c], ".", ms=3, color="C0", label="after")
        a.axhline(0.0, color="k", lw=0.8)
        a.set_ylabel(f"data - fit, {c} [{unit}]")
        a.grid(alpha=0.3)
        if i == 0:
            a.set_title("residual after the fit")
    for a in ax[-1]:
        a.set_xlabel("time t [s]")
    fig.suptitle(f"calibration: reference {ref['name']}")
    name = f"fit_{re.sub(r'[^A-Za-z0-9_.-]+', '_', ref['name'])}.png"
    fig.savefig(out / name, dpi=110)
    plt.close(fig)
    return name
