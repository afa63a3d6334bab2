"""Benchmark: the memory of a calibration's reverse-mode gradient (L-BFGS, Adam) on the
Table 2 case, by checkpoint count. (The end-to-end study benchmark is
``bench_calibration.py``.)

The reference is the paper's Table 2 tracking run (Moon, 5,003 s simulated, Table 2
gains, the paper's damping), saved at ``--times`` evenly spaced times with 0.5 % Gaussian
noise on ``x, y, theta, P, F, M``. The fit starts 2.5x off in ``control.kp[0]``,
``control.kd[0]``, ``damping.cx``, ``damping.ctheta``.

Each variant (``--checkpoints`` of ``diffrax.RecursiveCheckpointAdjoint``; ``default``
is diffrax's own choice) runs in its own subprocess, so that its peak resident memory
(``resource.getrusage(RUSAGE_SELF).ru_maxrss``) is its own. Per variant it measures:

- ``forward_s``: one jitted forward solve (median of 5, after compilation);
- ``compile_s``: the first value-and-gradient call (trace + compile + run);
- ``step_s``: one value-and-gradient call, the cost of an optimizer step (median of
  ``--repeats`` after one warm-up; results are pulled to the host, so they are ready);
- ``jacobian_compile_s``, ``jacobian_s``: the forward-mode Jacobian of the report;
- ``fit_s``, ``fit_steps``, ``fit_evaluations``: a full L-BFGS fit (``--fit-steps``
  budget) reusing the compiled functions; the fitted values and standard errors;
- ``peak_rss_mb``: peak resident memory of the process (``rss_before_fit_mb``: the peak
  before the calibration starts, after generating the data: JAX, XLA and one forward
  compile); ``temp_mb``: XLA's temporary buffers of the compiled value-and-gradient (the
  checkpoints and the reverse pass live there).

Writes ``benchmarks/results/calibration_memory.json`` and prints a markdown table.

    python benchmarks/calibration_memory.py [--checkpoints default 2048] [--times 200]
"""

import argparse
import json
import pathlib
import platform
import resource
import statistics
import subprocess
import sys
import time

HERE = pathlib.Path(__file__).resolve().parent
START = {"kp": [400.0, 8e3, 1e4], "kd": [250.0, 100.0, 1e4], "cx": 25.0, "ctheta": 40.0}
TRUTH = {"control.kp[0]": 1e3, "control.kd[0]": 100.0, "damping.cx": 10.0, "damping.ctheta": 100.0}


def worker(checkpoints: int | None, n_times: int, repeats: int, fit_steps: int) -> dict:
    import jax
    import numpy as np

    import mole_jax as mj
    from mole_jax._calibrate import CHANNELS
    from mole_jax._calibrate._problem import loss_and_grad

    mj.setup()  # the compilation cache, as the command line has it
    run = mj.load_run(None)  # Table 2
    ts = np.linspace(0.0, run.duration, n_times + 1)[1:]
    sol = mj.simulate(run.model, ts, run.solver)
    out = mj.outputs(run.model, sol)
    forward = []
    for _ in range(5):
        t0 = time.perf_counter()
        mj.simulate(run.model, ts, run.solver).ys.block_until_ready()
        forward.append(time.perf_counter() - t0)
    rng = np.random.default_rng(0)
    data = {"t": ts}
    for c in CHANNELS:
        clean = np.asarray(out[c])
        data[c] = clean + 0.005 * np.std(clean) * rng.standard_normal(ts.size)
    start = {
        "control": {"kp": START["kp"], "kd": START["kd"]},
        "damping": {"cx": START["cx"], "ctheta": START["ctheta"]},
    }
    refs = [mj.Reference(start, data, name="table2")]
    rss_before = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    problem = mj.build_problem(refs, list(TRUTH), checkpoints=checkpoints)
    t0 = time.perf_counter()
    problem.loss_and_grad(problem.u0)
    compile_s = time.perf_counter() - t0
    steps = []
    for k in range(repeats + 1):
        t0 = time.perf_counter()
        _, grad, ok = problem.loss_and_grad(problem.u0 + 0.01 * (k + 1))
        steps.append(time.perf_counter() - t0)
    t0 = time.perf_counter()
    problem.jacobian(problem.p0)
    jac_compile = time.perf_counter() - t0
    t0 = time.perf_counter()
    problem.jacobian(problem.p0 * 1.01)
    jac_s = time.perf_counter() - t0
    temp_mb = None
    try:
        lowered = loss_and_grad.lower(jax.numpy.asarray(problem.u0), problem.objective)
        analysis = lowered.compile().compiled.memory_analysis()
        temp_mb = analysis.temp_size_in_bytes / 2**20
    except Exception:  # noqa: BLE001 (not every backend/version reports it)
        pass
    t0 = time.perf_counter()
    result = mj.calibrate(refs, list(TRUTH), solver=mj.LBFGS(steps=fit_steps),
                          checkpoints=checkpoints, progress=False, profile=None)  # fmt: skip
    fit_s = time.perf_counter() - t0
    return {
        "checkpoints": checkpoints if checkpoints is not None else "default",
        "duration_s": float(run.duration),
        "n_times": n_times,
        "solver_steps": int(sol.num_steps),
        "forward_s": statistics.median(forward),
        "compile_s": compile_s,
        "step_s": statistics.median(steps[1:]),
        "jacobian_compile_s": jac_compile,
        "jacobian_s": jac_s,
        "fit_s": fit_s,
        "fit_steps": result.steps,
        "fit_evaluations": result.evaluations,
        "fit_converged": result.converged,
        "fitted": dict(zip(result.names, map(float, result.values), strict=True)),
        "std_error": dict(zip(result.names, result.errors, strict=True)),
        "rss_before_fit_mb": rss_before,
        "peak_rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024,
        "temp_mb": temp_mb,
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--checkpoints", nargs="+", default=["default", "64", "2048"])
    parser.add_argument("--times", type=int, default=200)
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--fit-steps", type=int, default=60)
    parser.add_argument("--worker", action="store_true", help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.worker:
        c = None if args.checkpoints[0] == "default" else int(args.checkpoints[0])
        print(json.dumps(worker(c, args.times, args.repeats, args.fit_steps)))
        return
    rows = []
    for c in args.checkpoints:
        cmd = [
            sys.executable,
            __file__,
            "--worker",
            "--checkpoints",
            c,
            "--times",
            str(args.times),
            "--repeats",
            str(args.repeats),
            "--fit-steps",
            str(args.fit_steps),
        ]
        print(f"... checkpoints = {c}", file=sys.stderr)
        done = subprocess.run(cmd, capture_output=True, text=True, check=True)
        rows.append(json.loads(done.stdout.strip().splitlines()[-1]))
    import jax

    doc = {
        "benchmark": "calibration fit, Table 2 case (5,003 s), 4 parameters, lbfgs",
        "machine": {
            "platform": platform.platform(),
            "processor": platform.processor(),
            "jax": jax.__version__,
            "devices": [str(d) for d in jax.devices()],
        },  # fmt: skip
        "results": rows,
    }
    (HERE / "results").mkdir(exist_ok=True)
    (HERE / "results" / "calibration_memory.json").write_text(json.dumps(doc, indent=2) + "\n")
    print("| checkpoints | forward [s] | compile [s] | step (value+grad) [s] | jacobian [s] "
          "| fit [s] (steps/evals) | RSS before / peak [MB] | XLA temp [MB] |")  # fmt: skip
    print("|---|---|---|---|---|---|---|---|")
    for r in rows:
        temp = "n/a" if r["temp_mb"] is None else f"{r['temp_mb']:.1f}"
        print(
            f"| {r['checkpoints']} | {r['forward_s']:.3f} | {r['compile_s']:.1f} | "
            f"{r['step_s']:.3f} | {r['jacobian_s']:.3f} | {r['fit_s']:.1f} "
            f"({r['fit_steps']}/{r['fit_evaluations']}) | {r['rss_before_fit_mb']:.0f} / "
            f"{r['peak_rss_mb']:.0f} | {temp} |"
        )


if __name__ == "__main__":
    main()
