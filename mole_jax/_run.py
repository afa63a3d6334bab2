"""Running a validated configuration end to end: solve, derive outputs, summarise, write."""

import csv
import dataclasses
import json
import pathlib
import time
import warnings

import numpy as np

from ._config import RunConfig
from ._outputs import EXTRA_COLUMNS, TRAJECTORY_COLUMNS, UNITS, outputs, scales
from ._progress import AbstractProgressMeter, QuietProgressMeter
from ._simulate import Solution, simulate


@dataclasses.dataclass
class RunResult:
    """A finished run: its configuration, raw solution, outputs (NumPy) and summary."""

    config: RunConfig
    solution: Solution
    outputs: dict[str, np.ndarray]
    summary: dict


#: What each entry of `metrics` means, with its unit (``summary.json``'s
#: ``metric_definitions``). "Saved times" are the run's save times (``solver.num_save``);
#: S is the robot's reference point, the planned point is the plan's state at the same time.
METRIC_DEFINITIONS = {
    "final_x": "depth x of S at the last saved time, m",
    "final_y": "horizontal position y of S at the last saved time, m",
    "final_theta": "inclination theta (from vertical) at the last saved time, rad",
    "final_theta_deg": "inclination theta (from vertical) at the last saved time, deg",
    "max_Rc_over_R": "maximum over the saved times of the borehole ratio Rc/R "
    "(docs/model.md section 7), 1; null for open-loop runs",
    "mean_Rc_over_R": "mean over the saved times of the borehole ratio Rc/R, 1; "
    "null for open-loop runs",
    "max_F_over_P": "maximum over the saved times of |F/P|, lateral force over axial "
    "thrust (where |P| >= 1e-9 N), 1",
    "max_FM_over_P": "maximum over the saved times of |F_M/P|, torque over its lever arm "
    "(F_M = M / l_F) over axial thrust (where |P| >= 1e-9 N), 1",
    "rms_error": "root mean square over the saved times of the tracking error, the "
    "distance from S to the planned point, m; null for open-loop runs",
    "max_error": "maximum over the saved times of the tracking error, the distance from S "
    "to the planned point, m; null for open-loop runs",
    "max_P": "maximum over the saved times of the axial thrust P, N",
    "max_F": "maximum over the saved times of |F|, the lateral force, N",
    "max_M": "maximum over the saved times of |M|, the torque, N m",
    "work": "work done by the actuation up to the last saved time, the integral of "
    "P v_axial + F v_lateral + M omega, J",
    "dissipation": "energy dissipated by damping up to the last saved time, J",
}


#: The unit of each metric of `METRIC_DEFINITIONS` ("1": a ratio).
METRIC_UNITS = {
    "final_x": "m", "final_y": "m", "final_theta": "rad", "final_theta_deg": "deg",
    "max_Rc_over_R": "1", "mean_Rc_over_R": "1", "max_F_over_P": "1", "max_FM_over_P": "1",
    "rms_error": "m", "max_error": "m", "max_P": "N", "max_F": "N", "max_M": "N m",
    "work": "J", "dissipation": "J", "duration": "s",
}  # fmt: skip


#: The metrics a run may lack (None in ``summary.json``, NaN in a sweep): the borehole
#: ratio and tracking error of an open-loop run, a maximum with no finite value.
OPTIONAL_METRICS = frozenset(
    ("max_Rc_over_R", "mean_Rc_over_R", "max_F_over_P", "max_FM_over_P", "rms_error",
     "max_error", "max_F", "max_M")
)  # fmt: skip


def batch_metrics(columns: dict[str, np.ndarray], xp=np) -> dict[str, np.ndarray]:
    """The headline figures (`METRIC_DEFINITIONS`) of a block of runs at once, from their
    output columns: each ``(k, num_save)`` -> each metric ``(k,)``, SI, NaN where
    undefined. The one definition of the metrics: a sweep's per-member summaries, one
    run's `metrics` (a block of one) and a design's exact metrics (``xp=jax.numpy``,
    traced and differentiated, `mole_jax._design._metrics`) are all this function's
    reductions along the last axis. ``xp``: the array module, NumPy or ``jax.numpy``."""
    with np.errstate(all="ignore"), warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)  # all-NaN rows: open-loop runs
        err = columns["tracking_error"]
        has_plan = xp.any(xp.isfinite(err), axis=-1)

        def finite_max(a):
            fin = xp.isfinite(a)
            m = xp.max(xp.where(fin, a, -xp.inf), axis=-1)
            return xp.where(xp.any(fin, axis=-1), m, xp.nan)

        def planned(a):
            return xp.where(has_plan, a, xp.nan)

        theta = columns["theta"][:, -1]
        return {
            "final_x": columns["x"][:, -1].astype(float),
            "final_y": columns["y"][:, -1].astype(float),
            "final_theta": theta.astype(float),
            "final_theta_deg": xp.rad2deg(theta).astype(float),
            "max_Rc_over_R": finite_max(columns["Rc_over_R"]),
            "mean_Rc_over_R": planned(xp.nanmean(columns["Rc_over_R"], axis=-1)),
            "max_F_over_P": finite_max(xp.abs(columns["F_over_P"])),
            "max_FM_over_P": finite_max(xp.abs(columns["FM_over_P"])),
            "rms_error": planned(xp.sqrt(xp.mean(err**2, axis=-1))),
            "max_error": planned(xp.max(err, axis=-1)),
            "max_P": xp.max(columns["P"], axis=-1),
            "max_F": finite_max(xp.abs(columns["F"])),
            "max_M": finite_max(xp.abs(columns["M"])),
            "work": columns["work"][:, -1].astype(float),
            "dissipation": columns["dissipation"][:, -1].astype(float),
        }


#: The output columns `batch_metrics` reads.
METRIC_COLUMNS = ("x", "y", "theta", "Rc_over_R", "F_over_P", "FM_over_P", "tracking_error",
                  "P", "F", "M", "work", "dissipation")  # fmt: skip


def metrics(o: dict[str, np.ndarray]) -> dict[str, float | None]:
    """Headline figures of one run, from its outputs (SI; None where undefined): its
    `batch_metrics` as a block of one; each is defined in `METRIC_DEFINITIONS`."""
    block = batch_metrics({c: np.asarray(o[c])[None] for c in METRIC_COLUMNS})
    out = {}
    for name, v in block.items():
        v = float(v[0])
        out[name] = None if name in OPTIONAL_METRICS and np.isnan(v) else v
    return out


def plan_warnings(config: RunConfig) -> list[str]:
    """Warnings about the configuration's plan (e.g. a total depth within the arc); empty
    for open-loop runs."""
    return list(config.resolved.get("plan", {}).get("warnings", []))


def run(config: RunConfig, *, progress: AbstractProgressMeter | None = None) -> RunResult:
    """Simulate ``config`` (raising `SimulationError` on solver failure) and summarise it.

    ``progress`` reports the phases (default: `QuietProgressMeter`, nothing printed).
    """
    progress = QuietProgressMeter() if progress is None else progress
    start = time.perf_counter()
    with progress.phase(
        f"compiling and integrating {config.name} ({config.duration:g} s simulated)"
    ):
        solution = simulate(config.model, config.ts, config.solver, name=config.name)
        solution.ys.block_until_ready()
    with progress.phase("computing outputs"):
        out = {k: np.asarray(v) for k, v in outputs(config.model, solution).items()}
    wall = time.perf_counter() - start
    sc = scales(config.model)
    from ._version import __version__

    summary = {
        "mole_jax_version": __version__,
        "name": config.name,
        "mode": "tracking" if config.tracking else "open_loop",
        "configuration": config.resolved,
        "solver": {
            "method": config.resolved["solver"]["method"],
            "rtol": config.solver.rtol,
            "atol": config.solver.atol,
            "max_steps": config.solver.max_steps,
            "num_steps": int(solution.num_steps),
            "num_accepted_steps": int(solution.num_accepted_steps),
            "num_rejected_steps": int(solution.num_rejected_steps),
            "num_saved": int(solution.ts.shape[0]),
            "status": solution.message(),
            "wall_time_s": wall,
        },
        "scales": {
            k: float(getattr(sc, k))
            for k in ("k1", "k2", "g_r", "t1", "t2", "t_r", "v1", "v2", "friction_stiffness")
        },
        "metrics": metrics(out),
        "metric_definitions": METRIC_DEFINITIONS,
        "warnings": plan_warnings(config),
        "units": "SI (m, kg, s, N, rad); DLS in deg/30 m",
    }
    return RunResult(config=config, solution=solution, outputs=out, summary=summary)


def write_trajectory_csv(o: dict[str, np.ndarray], path: pathlib.Path) -> None:
    """One row per saved time; NaN is written as an empty field."""
    columns = [*TRAJECTORY_COLUMNS, *EXTRA_COLUMNS]
    data = np.stack([np.asarray(o[c], dtype=float) for c in columns], axis=1)
    with open(path, "w", newline="") as f:
        writer = csv.writer(f)
        writer.writerow(columns)
        for row in data:
            writer.writerow(["" if not np.isfinite(v) else f"{v:.12g}" for v in row])


def write_run(result: RunResult, out: pathlib.Path) -> None:
    """Write ``trajectory.csv``, ``summary.json`` and ``trajectory.png`` into ``out``."""
    from ._plot import plot_run

    write_trajectory_csv(result.outputs, out / "trajectory.csv")
    summary = dict(result.summary)
    summary["columns"] = {c: UNITS[c] for c in (*TRAJECTORY_COLUMNS, *EXTRA_COLUMNS)}
    (out / "summary.json").write_text(json.dumps(summary, indent=2, allow_nan=False) + "\n")
    mode = "PD tracking" if result.config.tracking else "open loop"
    gravity = result.config.resolved["gravity"]
    plot_run(
        result.outputs,
        out / "trajectory.png",
        title=f"{result.config.name}: {mode}, gravity {gravity}",
        tracking=result.config.tracking,
    )
