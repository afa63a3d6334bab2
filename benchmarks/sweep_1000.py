"""A 1,000-member sweep on the CPU: time and memory (issue 3).

    python benchmarks/sweep_1000.py [--chunk 256] [--num-save 201]

Table 2 tracking (the paper's plan, 2 mm/s, ~5,000 s simulated per member) over a
10 x 10 x 10 grid of R_s, V_s and the soil stiffness k1 (k2/k1 = 0.5). Prints the
sweep's own memory report (saved bytes per member, XLA's buffers per chunk, peak RSS),
the wall times and the failures.
"""

import argparse
import json
import resource
import time

import numpy as np

import mole_jax


def main() -> None:
    mole_jax.setup()  # the compilation cache and CPU devices, as the command line has them
    ap = argparse.ArgumentParser()
    ap.add_argument("--chunk", type=int, default=256)
    ap.add_argument("--num-save", type=int, default=201)
    args = ap.parse_args()
    axes = {
        "plan.radius": list(np.geomspace(30.0, 300.0, 10)),
        "plan.speed": list(np.linspace(0.001, 0.02, 10)),
        "soil.k1": list(np.geomspace(1.0, 100.0, 10)),
    }
    t0 = time.perf_counter()
    sw = mole_jax.prepare_sweep(
        {"soil": {"k2_over_k1": 0.5}}, axes, num_save=args.num_save, chunk_size=args.chunk
    )
    t_prep = time.perf_counter() - t0
    ds = sw.run(mole_jax.TextProgressMeter())
    mem = json.loads(ds.attrs["memory"])
    timing = json.loads(ds.attrs["timing"])
    status = ds["status"].values.ravel()
    print(
        json.dumps(
            {
                "members": sw.size,
                "devices": ds.attrs["num_devices"],
                "num_save": sw.num_save,
                "chunk_size": sw.chunk_size,
                "prepare_s": round(t_prep, 2),
                **{k: round(v, 2) for k, v in timing.items()},
                "ms_per_member": round(timing["run_s"] / sw.size * 1e3, 2),
                "failed": int(np.sum(status != "ok")),
                "dataset_bytes": int(ds.nbytes),
                **mem,
                "peak_rss_MB": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024,
                "num_steps_range": [int(ds["num_steps"].min()), int(ds["num_steps"].max())],
            },
            indent=1,
        )
    )


if __name__ == "__main__":
    main()
