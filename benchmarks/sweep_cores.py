"""Every core, per-device loops and cost-ordered chunks: sweep throughput (issue 10, section 3).

    nice -n 10 python benchmarks/sweep_cores.py [--members 2048] [--repeat 3] [--num-save 51]

A Table 2 tracking grid (``plan.speed`` 0.001-0.02 m/s x ``plan.radius`` 30-300 m,
default tolerances) run through the sweep's chunk runner in four ways:

1. one device, chunks in the given order (a subprocess with ``MOLE_JAX_CPU_DEVICES=1``:
   the device count is fixed per process);
2. every core, one lockstep loop sharded over the devices, given order;
3. every core, one loop per device (`jax.shard_map`), given order;
4. every core, one loop per device, members sorted into chunks by expected cost.

Each: runs/s (members / median wall time of ``--repeat`` full passes over the chunks,
after one warm-up pass; compile excluded) and the lockstep efficiency
``sum(member steps) / sum(loop steps x members per loop)``. Prints one JSON object.
"""

import argparse
import json
import os
import statistics
import subprocess
import sys
import time

import numpy as np


def _axes(members: int) -> dict:
    n_speed = max(int(round(np.sqrt(members / 2))), 1)
    n_radius = max(members // n_speed, 1)
    return {
        "plan.speed": list(np.linspace(0.001, 0.02, n_speed)),
        "plan.radius": list(np.geomspace(30.0, 300.0, n_radius)),
    }


def _measure(members: int, num_save: int, repeat: int, loop: str, order: str) -> dict:
    import jax

    import mole_jax
    from mole_jax._sweep._batch import ChunkRunner, lockstep_efficiency

    sw = mole_jax.prepare_sweep({}, _axes(members), num_save=num_save, order=order)
    runner = ChunkRunner(sw, loop=loop)
    compile_s = runner.compile(mole_jax.QuietProgressMeter())
    chunks = sw.chunks()

    def one_pass():
        return [runner(index) for index in chunks]

    results = one_pass()  # warm-up
    times = []
    for _ in range(repeat):
        start = time.perf_counter()
        one_pass()
        times.append(time.perf_counter() - start)
    stats = [r.stats() for r in results]
    steps = np.concatenate([r.num_steps for r in results])
    failed = int(sum(np.sum((r.result != 0) | ~r.finite) for r in results))
    median = statistics.median(times)
    return {
        "devices": len(jax.devices()),
        "loop": loop,
        "order": order,
        "members": sw.size,
        "chunk_size": sw.chunk_size,
        "num_save": sw.num_save,
        "compile_s": round(compile_s, 2),
        "median_s": round(median, 3),
        "times_s": [round(t, 3) for t in times],
        "runs_per_s": round(sw.size / median, 1),
        "lockstep_efficiency": round(lockstep_efficiency(stats), 4),
        "chunk_efficiency": [round(s["lockstep_efficiency"], 3) for s in stats],
        "num_steps_range": [int(steps.min()), int(steps.max())],
        "failed": failed,
    }


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--members", type=int, default=2048)
    ap.add_argument("--num-save", type=int, default=51)
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--case", nargs=2, metavar=("LOOP", "ORDER"), help=argparse.SUPPRESS)
    args = ap.parse_args()
    import mole_jax

    mole_jax.setup()  # one CPU device per core (MOLE_JAX_CPU_DEVICES=1 in the subprocess)
    if args.case:  # one case in this process (the one-device subprocess)
        row = _measure(args.members, args.num_save, args.repeat, *args.case)
        print(json.dumps(row))
        return
    env = {k: v for k, v in os.environ.items() if k not in ("XLA_FLAGS", "JAX_NUM_CPU_DEVICES")}
    env["MOLE_JAX_CPU_DEVICES"] = "1"
    cmd = [sys.executable, __file__, "--members", str(args.members), "--num-save",
           str(args.num_save), "--repeat", str(args.repeat),
           "--case", "lockstep", "given"]  # fmt: skip
    proc = subprocess.run(cmd, env=env, capture_output=True, text=True, check=True)
    rows = [json.loads(proc.stdout.strip().splitlines()[-1])]
    print(json.dumps(rows[-1]), file=sys.stderr, flush=True)
    for loop, order in [("lockstep", "given"), ("per_device", "given"), ("per_device", "cost")]:
        rows.append(_measure(args.members, args.num_save, args.repeat, loop, order))
        print(json.dumps(rows[-1]), file=sys.stderr, flush=True)
    print(json.dumps({"cores": len(os.sched_getaffinity(0)), "rows": rows}, indent=1))


if __name__ == "__main__":
    main()
