"""The posterior's log-density gradient in forward mode against reverse mode, on the
shipped posterior studies, as the sampler evaluates it: the chains as one vmapped batch.

    python benchmarks/posterior_gradient.py [--chains 4] [--repeats 20]

For each study (``calibration/posterior.toml``: 3 parameters, the open-loop push;
``calibration/well_determined.toml``: 3 parameters, the 200 s tracking log), at the
study's own starting values: trace + compile time, and the median run time of the
batch's ``(value, gradient)``, in both modes, side by side in one process, with the
largest relative difference of the gradients. Writes ``results/posterior_gradient.json``.
"""

import argparse
import json
import pathlib
import statistics
import time

import jax
import jax.numpy as jnp
import numpy as np

import mole_jax as mj
from mole_jax._calibrate._posterior import _density
from mole_jax._calibrate._study import load_study

ROOT = pathlib.Path(__file__).resolve().parents[1]
STUDIES = ("calibration/posterior.toml", "calibration/well_determined.toml")


def _target(study_path: str) -> tuple[_density.Target, int]:
    study = load_study(ROOT / study_path)
    problem = mj.build_problem(study.references, study.options["parameters"])
    p0 = np.array([c.start for c in problem.free])
    u0 = problem.to_transformed(p0)
    n = len(problem.names)
    target = _density.Target(
        objective=problem.objective,
        kappa=tuple(jnp.ones(6) for _ in problem.refs),
        weight=jnp.ones(len(problem.refs)),
        center=jnp.asarray(u0),
        sqrt_cov=0.01 * jnp.eye(n),
        prior_only=False,
    )
    return target, n


def _measure(target, n, mode, chains, repeats) -> tuple[dict, np.ndarray]:
    f = jax.jit(jax.vmap(lambda z: _density.value_and_grad(target, z, mode)))
    z = jnp.asarray(np.random.default_rng(0).normal(size=(chains, n)))
    t0 = time.perf_counter()
    compiled = f.lower(z).compile()
    compile_s = time.perf_counter() - t0
    out = jax.block_until_ready(compiled(z))
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        jax.block_until_ready(compiled(z))
        times.append(time.perf_counter() - t0)
    (_, ok), grad = out
    assert bool(np.all(ok)), f"{mode}: a member failed"
    return {"compile_s": compile_s, "run_ms": 1e3 * statistics.median(times)}, np.asarray(grad)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--chains", type=int, default=4)
    p.add_argument("--repeats", type=int, default=20)
    args = p.parse_args()
    rows = []
    for path in STUDIES:
        target, n = _target(path)
        fwd, g_fwd = _measure(target, n, "forward", args.chains, args.repeats)
        rev, g_rev = _measure(target, n, "reverse", args.chains, args.repeats)
        diff = float(np.max(np.abs(g_fwd - g_rev)) / np.max(np.abs(g_rev)))
        rows.append(
            {
                "study": path,
                "parameters": n,
                "chains": args.chains,
                "forward": fwd,
                "reverse": rev,
                "run_ratio_reverse_over_forward": rev["run_ms"] / fwd["run_ms"],
                "gradient_difference": diff,
            }
        )
        print(json.dumps(rows[-1]))
    out = ROOT / "benchmarks" / "results" / "posterior_gradient.json"
    out.write_text(json.dumps({"chains": args.chains, "rows": rows}, indent=2) + "\n")


if __name__ == "__main__":
    main()
