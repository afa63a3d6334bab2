"""A posterior on a tracking reference, as a new user tries it: ``mole-jax calibrate
STUDY --posterior`` with the default ``[posterior]`` options (4 chains, 200 warmup
steps, 400 draws) on two well-determined parameters, ``damping.cx`` and
``control.kp[0]``, from an open-loop push (``calibration/data/push.csv``) and a 600 s
tracking log of 1,201 samples (positions, inclination and actuator forces).

    python benchmarks/posterior_tracking.py [--keep DIR]

The tracking log is made here, as ``calibration/make_data.py`` makes the shipped ones:
the truth (``calibration/runs/tracking_truth.toml`` with a total depth of 3 m, so 600 s
at 5 mm/s; the start is that truth with ``C_x`` = 25 and ``K_P1`` = 400) saved at 1,201
evenly spaced times, plus Gaussian noise of 0.5 % of each channel's standard deviation
(seed 20261221). One fresh process with an empty compilation cache, timed from the
outside; writes ``results/posterior_tracking.json`` with the wall time, the posterior's
phases and its diagnostics.
"""

import argparse
import json
import os
import pathlib
import subprocess
import sys
import tempfile
import time

import numpy as np

ROOT = pathlib.Path(__file__).resolve().parents[1]
CAL = ROOT / "calibration"
SEED = 20261221
NOISE = 0.005
SAMPLES = 1201
DEPTH = 3.0  # m: 600 s at the truth's 5 mm/s
#: The start: the truth with the two fitted parameters 2.5x off, as the shipped studies.
START = {"cx = 10.0": "cx = 25.0", "kp = [1e3, 8e3, 1e4]": "kp = [400.0, 8e3, 1e4]"}

STUDY = """[fit]
parameters = ["damping.cx", "control.kp[0]"]

[[reference]]
config = "{push_config}"
data = "{push_data}"

[[reference]]
config = "{tracking_config}"
data = "{tracking_data}"
"""


def _config(folder: pathlib.Path, name: str, changes: dict[str, str]) -> pathlib.Path:
    """The tracking truth at 3 m total depth, with ``changes`` (line -> line)."""
    text = (CAL / "runs" / "tracking_truth.toml").read_text()
    for old, new in {"total_depth = 1.0": f"total_depth = {DEPTH}", **changes}.items():
        assert old in text, old
        text = text.replace(old, new)
    path = folder / f"{name}.toml"
    path.write_text(text)
    return path


def _tracking_log(folder: pathlib.Path) -> pathlib.Path:
    import mole_jax as mj

    run = mj.load_run(_config(folder, "truth", {}))
    ts = np.linspace(0.0, run.duration, SAMPLES + 1)[1:]
    out = mj.outputs(run.model, mj.simulate(run.model, ts, run.solver))
    rng = np.random.default_rng(SEED)
    cols = {"t": ts}
    for c in ("x", "y", "theta", "P", "F", "M"):
        clean = np.asarray(out[c])
        cols[c] = clean + NOISE * np.std(clean) * rng.standard_normal(ts.size)
    path = folder / "tracking_600s.csv"
    table = np.stack(list(cols.values()), axis=1)
    np.savetxt(path, table, delimiter=",", header=",".join(cols), comments="", fmt="%.12g")
    return path


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--keep", type=pathlib.Path, default=None, help="keep the outputs here")
    args = p.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        tmp = pathlib.Path(tmp)
        study = tmp / "study.toml"
        study.write_text(
            STUDY.format(
                push_config=CAL / "runs" / "push_joint_start.toml",
                push_data=CAL / "data" / "push.csv",
                tracking_config=_config(tmp, "start", START),
                tracking_data=_tracking_log(tmp),
            )
        )
        out = args.keep or tmp / "out"
        env = dict(os.environ, MOLE_JAX_CACHE_DIR=str(tmp / "cache"))
        cmd = [sys.executable, "-m", "mole_jax", "calibrate", str(study), "--posterior",
               "--out", str(out), "--force", "--quiet"]  # fmt: skip
        t0 = time.perf_counter()
        proc = subprocess.run(cmd, env=env, capture_output=True, text=True)
        wall = time.perf_counter() - t0
        if proc.returncode not in (0, 4):
            raise SystemExit(f"calibrate failed ({proc.returncode}):\n{proc.stderr}")
        doc = json.loads((out / "fit.json").read_text())
    post = doc["posterior"]
    result = {
        "wall_s": wall,
        "exit_status": proc.returncode,
        "posterior_wall_time_s": post["wall_time_s"],
        "divergences": post["divergences"],
        "parameters": {
            k: {f: v[f] for f in ("mean", "sd", "rhat", "ess_bulk", "ess_tail")}
            for k, v in post["parameters"].items()
        },
        "warnings": post["warnings"],
        "fit": {"values": doc["parameters"], "loss_final": doc["loss_final"]},
    }
    path = ROOT / "benchmarks" / "results" / "posterior_tracking.json"
    path.write_text(json.dumps(result, indent=2) + "\n")
    print(json.dumps(result, indent=2))


if __name__ == "__main__":
    main()
