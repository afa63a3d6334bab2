"""Generate the synthetic reference trajectories of the shipped calibration studies.

Each reference is a run of a *truth* configuration (``runs/*_truth.toml``) saved at
evenly spaced times, plus independent Gaussian noise on every channel with standard
deviation ``NOISE`` (0.5 %) of that channel's standard deviation over the clean run, drawn
from ``numpy.random.default_rng(SEED)`` (fixed seed, so the files are reproducible):

- ``data/tracking_full.csv``: PD tracking of the fast dogleg (``runs/tracking_truth.toml``:
  Table 2 gains, the paper's damping), 100 times over its ~200 s, channels
  ``t, x, y, theta, P, F, M`` (s, m, m, rad, N, N, N m): a test-bed run logging the
  position, inclination and the actuator forces.
- ``data/tracking_positions.csv``: the same run, positions only (``t, x, y, theta``): a
  logged mission without force sensors.
- ``data/push.csv``: an open-loop push (``runs/push_truth.toml``: constant thrust, lateral
  force and torque for 20 s), 100 times, ``t, x, y, theta``.

Run from anywhere: ``python calibration/make_data.py`` (about half a minute).
"""

import pathlib

import numpy as np

import mole_jax as mj

HERE = pathlib.Path(__file__).resolve().parent
SEED = 20261213
NOISE = 0.005  # fraction of each channel's standard deviation
N_TIMES = 100


def clean_run(config: pathlib.Path, n_times: int = N_TIMES) -> dict[str, np.ndarray]:
    """Noise-free channels of a run at ``n_times`` times evenly spaced in (0, T]."""
    run = mj.load_run(config)
    ts = np.linspace(0.0, run.duration, n_times + 1)[1:]
    sol = mj.simulate(run.model, ts, run.solver, name=run.name)
    out = mj.outputs(run.model, sol)
    return {c: np.asarray(out[c]) for c in ("t", "x", "y", "theta", "P", "F", "M")}


def noisy(clean: dict, channels, rng) -> dict[str, np.ndarray]:
    data = {"t": clean["t"]}
    for c in channels:
        sigma = NOISE * np.std(clean[c])
        data[c] = clean[c] + sigma * rng.standard_normal(clean[c].shape)
    return data


def write_csv(data: dict, path: pathlib.Path) -> None:
    cols = list(data)
    table = np.stack([data[c] for c in cols], axis=1)
    np.savetxt(path, table, delimiter=",", header=",".join(cols), comments="", fmt="%.12g")
    print(f"wrote {path.relative_to(HERE.parent)} ({table.shape[0]} rows: {', '.join(cols)})")


def main() -> None:
    rng = np.random.default_rng(SEED)
    (HERE / "data").mkdir(exist_ok=True)
    tracking = clean_run(HERE / "runs" / "tracking_truth.toml")
    full = noisy(tracking, ("x", "y", "theta", "P", "F", "M"), rng)
    write_csv(full, HERE / "data" / "tracking_full.csv")
    write_csv(
        {c: full[c] for c in ("t", "x", "y", "theta")}, HERE / "data" / "tracking_positions.csv"
    )
    push = clean_run(HERE / "runs" / "push_truth.toml")
    write_csv(noisy(push, ("x", "y", "theta"), rng), HERE / "data" / "push.csv")


if __name__ == "__main__":
    main()
