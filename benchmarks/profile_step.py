"""Where the time of one jitted Table 2 run goes: a `jax.profiler` trace, summarised.

``python benchmarks/profile_step.py [--rtol 1e-2] [--batch 1]``

Prints the solver steps, the wall time per step, the number of XLA thunks (leaf ops)
executed per step, and the ops that take the most time. The profiler adds its own
overhead per op, so the op times are inflated; the counts are exact.
"""

import argparse
import collections
import glob
import gzip
import json
import pathlib
import sys
import tempfile
import time

HERE = pathlib.Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))

import equinox as eqx  # noqa: E402
import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

import mole_jax  # noqa: E402

_CONTAINERS = ("while", "cond", "$", "Pjit", "Thunk", "Common", "end:", "call")


def main(argv=None) -> int:
    mole_jax.setup()  # the compilation cache and CPU devices, as the command line has them
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--rtol", type=float, default=1e-2)
    parser.add_argument("--batch", type=int, default=1, help="vmap over this many members")
    parser.add_argument("--top", type=int, default=15)
    args = parser.parse_args(argv)
    from bench import stacked_models

    base = mole_jax.load_run(None).model
    ts = jnp.asarray(np.linspace(0.0, float(base.driver.plan.duration), 121))
    config = mole_jax.SolverConfig(rtol=args.rtol, atol=args.rtol * 1e-3)
    if args.batch == 1:
        model = base
        run = eqx.filter_jit(lambda m: mole_jax.solve(m, ts, config))
    else:
        model = stacked_models(base, np.linspace(80.0, 120.0, args.batch))
        run = eqx.filter_jit(eqx.filter_vmap(lambda m: mole_jax.solve(m, ts, config)))
    sol = jax.block_until_ready(run(model))
    steps = int(np.max(sol.num_steps))
    times = []
    for _ in range(20 if args.batch == 1 else 3):
        start = time.perf_counter()
        jax.block_until_ready(run(model))
        times.append(time.perf_counter() - start)
    wall = float(np.median(times))
    with tempfile.TemporaryDirectory() as tmp:
        with jax.profiler.trace(tmp):
            jax.block_until_ready(run(model))
        trace = glob.glob(f"{tmp}/**/*.trace.json.gz", recursive=True)[0]
        events = json.load(gzip.open(trace))["traceEvents"]
    leaf = [e for e in events if e.get("ph") == "X" and not e["name"].startswith(_CONTAINERS)]
    total = collections.Counter()
    count = collections.Counter()
    for e in leaf:
        kind = e["name"].split(".")[0]
        total[kind] += e["dur"]
        count[kind] += 1
    print(f"batch {args.batch}, rtol {args.rtol:g}: {steps} steps (slowest member), "
          f"{wall * 1e3:.2f} ms median, {wall / steps * 1e6:.1f} us per step, "
          f"{wall / steps / args.batch * 1e6:.2f} us per member-step")  # fmt: skip
    print(f"XLA thunks executed: {len(leaf)} ({len(leaf) / steps:.0f} per step)")
    print("top ops (profiled time, inflated by the profiler):")
    for kind, us in total.most_common(args.top):
        print(f"  {us / 1e3:8.3f} ms  {count[kind]:7d} x  {kind}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
