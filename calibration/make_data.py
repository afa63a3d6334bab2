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

Two more logs for the studies of real-data effects, made after the three above (so those
stay byte-identical):

- ``data/tracking_outliers.csv``: ``data/tracking_full.csv`` (the same noisy values) with
  three gross sensor glitches, ``GLITCHES``: ``P`` at sample 30 (t = 62.1 s) +40 noise
  standard deviations (+2.24 N), ``x`` at sample 55 (t = 112.2 s) -30 (-41.6 mm) and
  ``theta`` at sample 80 (t = 162.3 s) +30 (+5.5 mrad). No new random draws.
- ``data/tracking_sensor.csv``: the truth tracking run logged ``DELAY`` = 0.4 s late (the
  row stamped ``t`` holds the state and forces at ``t - 0.4 s``; fitted as the
  reference's time offset it is ``-0.4 s``) with constant sensor biases ``BIAS``: +2 mm in
  ``x`` and +0.5 N in ``P``; channels ``t, x, y, theta, P, F, M`` at the same 100 stamps
  as ``tracking_full.csv``, noise as above but from its own generator,
  ``numpy.random.default_rng(SENSOR_SEED)``.

Run from anywhere: ``python calibration/make_data.py`` (about half a minute). The
shipped CSVs were made on another machine: rerun elsewhere, the solver's round-off
changes the values by about 1e-7 relative (more on channels near zero), far below the
noise, so the files need not be byte-identical (``tracking_outliers.csv`` as shipped is
the shipped ``tracking_full.csv`` with ``GLITCHES`` added).
"""

import pathlib

import numpy as np

import mole_jax as mj

HERE = pathlib.Path(__file__).resolve().parent
SEED = 20261213
NOISE = 0.005  # fraction of each channel's standard deviation
N_TIMES = 100
#: ``data/tracking_outliers.csv``: (sample index, channel, size in noise standard deviations)
GLITCHES = ((30, "P", 40.0), (55, "x", -30.0), (80, "theta", 30.0))
#: ``data/tracking_sensor.csv``: logging delay (s), channel biases (channel units), seed
DELAY = 0.4
BIAS = {"x": 2e-3, "P": 0.5}
SENSOR_SEED = 20261214


def clean_run(
    config: pathlib.Path, n_times: int = N_TIMES, delay: float = 0.0
) -> dict[str, np.ndarray]:
    """Noise-free channels of a run at ``n_times`` times evenly spaced in (0, T].

    With ``delay > 0`` the channels are those ``delay`` seconds earlier (a late log), still
    stamped with the evenly spaced times.
    """
    run = mj.load_run(config)
    ts = np.linspace(0.0, run.duration, n_times + 1)[1:]
    if delay:
        sol = mj.simulate(run.model, ts - delay, run.solver, name=run.name)
    else:
        sol = mj.simulate(run.model, ts, run.solver, name=run.name)
    out = mj.outputs(run.model, sol)
    channels = {c: np.asarray(out[c]) for c in ("t", "x", "y", "theta", "P", "F", "M")}
    if delay:
        channels["t"] = ts
    return channels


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
    mj.setup()  # the compilation cache and CPU devices, as the command line has them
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

    # Study (e): the full tracking log with gross glitches, sized by each channel's noise.
    glitched = {c: v.copy() for c, v in full.items()}
    for i, c, size in GLITCHES:
        glitched[c][i] += size * NOISE * np.std(tracking[c])
    write_csv(glitched, HERE / "data" / "tracking_outliers.csv")

    # Study (g): the tracking run logged late, with biased x and P.
    late = clean_run(HERE / "runs" / "tracking_truth.toml", delay=DELAY)
    sensor = noisy(late, ("x", "y", "theta", "P", "F", "M"), np.random.default_rng(SENSOR_SEED))
    for c, b in BIAS.items():
        sensor[c] = sensor[c] + b
    write_csv(sensor, HERE / "data" / "tracking_sensor.csv")


if __name__ == "__main__":
    main()
