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
    - `outliers`: samples beyond the outlier threshold (`_outliers`), largest first.
    - `jump_samples`: samples on a plan jump, whose ``P, F, M`` were left out
      (`_references`).
    - `multistart`: with ``starts > 1``, the starts and the distinct optima found
      (`_multistart`); else None.
    - `profiles`: profile likelihoods (`_profile`), one per profiled parameter.
    - `profiles_pending`: the parameters whose profiles are still to come: set only in
      the result that `calibrate` hands its ``on_fit`` before running them (the command
      writes it as ``fit.json`` first, so that a run stopped during the profiles keeps
      the fit); empty in the result `calibrate` returns.
    - `sensor`: fitted time offsets (s) and channel biases (channel units) with their
      standard errors, by reference (`Reference.offset`, `Reference.bias`).
    - `analysis_errors`: the secondary analyses that failed (``"statistics"``,
      ``"outliers"``, ``"multistart"``, ``"profile of <name>"``, ``"sensor"``; the
      command adds ``"plots"``, ``"posterior"``, ``"report"``), each with its reason;
      empty when all succeeded. A failed analysis's result is left out (its field keeps
      its empty value), and the fit and the others are kept.
    - `phase_wall_s`: seconds spent in ``"fit"`` (checks, compiling, the optimiser),
      ``"statistics"`` (with the outliers) and ``"profiles"``; they add up to
      `wall_time_s` but for the assembly of the result.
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
    outliers: list = dataclasses.field(default_factory=list)
    jump_samples: list = dataclasses.field(default_factory=list)
    multistart: dict | None = None
    profiles: list = dataclasses.field(default_factory=list)
    profiles_pending: list = dataclasses.field(default_factory=list)
    sensor: dict = dataclasses.field(default_factory=dict)
    analysis_errors: dict = dataclasses.field(default_factory=dict)
    phase_wall_s: dict = dataclasses.field(default_factory=dict)

    def to_json(self) -> dict:
        """The ``fit.json`` content (JSON-ready: every non-finite number is None)."""
        corr = [[_finite_or_none(v) for v in row] for row in self.correlation]
        return _json_ready(
            {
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
                "outliers": self.outliers,
                "jump_samples": self.jump_samples,
                "multistart": self.multistart,
                "profiles": self.profiles,
                "profiles_pending": self.profiles_pending,
                "sensor": self.sensor,
                "analysis_errors": self.analysis_errors,
                "phase_wall_s": self.phase_wall_s,
                "units": "SI (m, kg, s, N, rad); rms in channel units",
            }
        )


def _json_ready(obj):
    """``obj`` with non-finite floats as None and NumPy scalars as Python's: a failed
    analysis (a NaN decrement, a NaN RMS) must not keep ``fit.json`` from being written."""
    if isinstance(obj, dict):
        return {k: _json_ready(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [_json_ready(v) for v in obj]
    if isinstance(obj, np.ndarray):
        return _json_ready(obj.tolist())
    if isinstance(obj, bool | np.bool_):
        return bool(obj)
    if isinstance(obj, int | np.integer):
        return int(obj)
    if isinstance(obj, float | np.floating):
        return _finite_or_none(obj)
    return obj


def _finite_or_none(v):
    v = float(v)
    return v if math.isfinite(v) else None


def plot_fit(result: CalibrationResult, out: pathlib.Path, fit: bool = True) -> list[str]:
    """Write ``fit_<reference>.png`` (per channel: data, before and after; residuals,
    outliers circled), ``loss_history.png`` and, if any, ``profiles.png`` into ``out``;
    returns the file names. ``fit=False``: ``profiles.png`` alone (the others drawn
    already, from the same fit)."""
    plt = pyplot()
    if not fit:
        return [_plot_profiles(plt, result, out)] if result.profiles else []
    files = [
        _plot_reference(
            plt, ref, out, [o for o in result.outliers if o["reference"] == ref["name"]]
        )
        for ref in result.references
    ]
    if result.profiles:
        files.append(_plot_profiles(plt, result, out))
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


def _plot_profiles(plt, result: CalibrationResult, out: pathlib.Path) -> str:
    """Each profile: chi2 - chi2_min against the parameter, the 95 % threshold, the
    Gauss-Newton parabola and the interval."""
    from ._profile import CHI2_95

    n = len(result.profiles)
    cols = min(n, 3)
    rows = -(-n // cols)
    fig, axes = plt.subplots(
        rows, cols, figsize=(4.6 * cols, 3.6 * rows), squeeze=False, layout="constrained"
    )
    for a, pr in zip(axes.ravel(), result.profiles, strict=False):
        v = np.asarray(pr["values"])
        d = np.array([np.nan if x is None else x for x in pr["delta_chi2"]])
        j = result.names.index(pr["parameter"])
        p, err = float(result.values[j]), result.errors[j]
        a.plot(v, d, "o-", color="C0", ms=5, lw=1.2, zorder=2, label="profile (refitted)")
        if err is not None and err > 0:
            # Above the profile and dashed: where the two agree (a well-determined
            # parameter) the parabola is drawn over the profile, not hidden under it.
            fine = np.geomspace(v.min(), v.max(), 200)
            a.plot(
                fine,
                (np.log(fine / p) / (err / p)) ** 2,
                "--",
                color="C3",
                lw=2.0,
                dashes=(4, 2),
                zorder=3,
                label="Gauss-Newton parabola",
            )
        a.axhline(CHI2_95, color="0.3", lw=0.8, ls=":", label="95 % (3.84)")
        lo, hi = pr["interval_95"]
        a.axvspan(
            lo if lo is not None else v.min(),
            hi if hi is not None else v.max(),
            color="C0",
            alpha=0.08,
        )
        a.set_xscale("log")
        top = max(2 * CHI2_95, float(np.nanmax(d)) * 1.05 if np.isfinite(d).any() else 1)
        # A little below 0: a flat parabola (a poorly determined parameter) lies along
        # chi2 = 0 and would otherwise be drawn on the axis itself.
        a.set_ylim(-0.04 * top, top)
        a.set_xlabel(f"{pr['parameter']} [{_unit(pr['parameter'])}]")
        a.set_ylabel("chi2 - chi2_min [-]")
        a.grid(alpha=0.3, which="both")
        a.set_title(pr["parameter"] + ("" if pr["bounded"] else "  (not bounded)"), fontsize=10)
        a.legend(fontsize=7)
    for a in axes.ravel()[n:]:
        a.set_visible(False)
    fig.suptitle("profile likelihoods (shaded: 95 % interval)")
    fig.savefig(out / "profiles.png", dpi=110)
    plt.close(fig)
    return "profiles.png"


def _unit(name: str) -> str:
    """A component's unit: the key's, or the component's of a list key's units."""
    from .._config import BY_NAME

    base, _, rest = name.partition("[")
    unit = getattr(BY_NAME.get(base), "unit", "") or "-"
    parts = [u.strip() for u in unit.split(",")]
    if rest and len(parts) > 1:
        index = int(rest.rstrip("]"))
        return parts[index] if index < len(parts) else unit
    return unit


def _plot_reference(plt, ref: dict, out: pathlib.Path, outliers=()) -> str:
    chans = ref["channels"]
    fig, ax = plt.subplots(
        len(chans), 2, figsize=(12, 2.6 * len(chans) + 0.6), squeeze=False, layout="constrained"
    )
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
        bad = [o for o in outliers if o["channel"] == c]
        if bad:
            a.plot(
                [o["t"] for o in bad],
                [o["data_minus_model"] for o in bad],
                "o",
                ms=8,
                mfc="none",
                mec="C3",
                label="outlier",
            )
            a.legend(fontsize=8)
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
