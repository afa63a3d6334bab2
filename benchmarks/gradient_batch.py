"""Batched gradients: ``vmap(grad)`` and ``vmap(jacfwd)`` throughput beside the forward runs.

The loss is benchmarks/RESULTS.md section 3's: the Table 2 tracking run, the sum over 121
saved times of the squared distance from a reference trajectory (the truth), as a function
of nine parameters (``C_x, C_y, C_theta``, ``K_P``, ``K_D``), perturbed member by member.
For each batch size: runs/s of the vmapped forward loss, of its reverse-mode gradient
(``RecursiveCheckpointAdjoint``; ``vmap_grad_interpolated``: `mole_jax.InterpolatedAdjoint`;
``vmap_grad_sensitivity``: `mole_jax.SensitivityAdjoint`)
and of its forward-mode Jacobian (``ForwardMode``), each
the median of ``--repeats`` calls after one warm-up, with ``block_until_ready``; the
compile times; and how many members' gradients are finite (all must be).

    python benchmarks/gradient_batch.py [--sizes 64,256] [--rtol 1e-4] [--repeats 3]
        [--programs forward,vmap_grad,vmap_jacfwd,vmap_grad_interpolated,vmap_grad_sensitivity]
"""

import argparse
import json
import pathlib
import time

import diffrax
import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

import mole_jax

HERE = pathlib.Path(__file__).resolve().parent


def main(argv=None) -> int:
    mole_jax.setup()  # the compilation cache and CPU devices, as the command line has them
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--sizes", default="64,256", help="batch sizes, comma-separated")
    parser.add_argument("--rtol", type=float, default=1e-4)
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument(
        "--programs",
        default="forward,vmap_grad,vmap_jacfwd,vmap_grad_interpolated,vmap_grad_sensitivity",
    )
    parser.add_argument(
        "--out", type=pathlib.Path, default=HERE / "results" / "gradient_batch.json"
    )
    args = parser.parse_args(argv)
    cfg = mole_jax.load_run(None)
    base = cfg.model
    ts = jnp.linspace(0.0, cfg.duration, 121)
    truth = mole_jax.solve(base, ts, mole_jax.SolverConfig(rtol=1e-8, atol=1e-11)).ys[:, :2]
    p0 = jnp.concatenate([jnp.asarray([10.0, 10.0, 100.0]), base.driver.kp, base.driver.kd])

    def loss_with(adjoint):
        config = mole_jax.SolverConfig(rtol=args.rtol, atol=args.rtol * 1e-3, adjoint=adjoint)

        def loss(p):
            m = eqx.tree_at(
                lambda m: (m.damping.cx, m.damping.cy, m.damping.ctheta, m.driver.kp, m.driver.kd),
                base, (p[0], p[1], p[2], p[3:6], p[6:9]),
            )  # fmt: skip
            return jnp.sum((mole_jax.solve(m, ts, config).ys[:, :2] - truth) ** 2)

        return loss

    reverse = loss_with(diffrax.RecursiveCheckpointAdjoint())
    forward_mode = loss_with(diffrax.ForwardMode())
    interpolated = loss_with(mole_jax.InterpolatedAdjoint())
    sensitivity = loss_with(mole_jax.SensitivityAdjoint())
    programs = {
        "forward": jax.vmap(reverse),
        "vmap_grad": jax.vmap(jax.grad(reverse)),
        "vmap_jacfwd": jax.vmap(jax.jacfwd(forward_mode)),
        "vmap_grad_interpolated": jax.vmap(jax.grad(interpolated)),
        "vmap_grad_sensitivity": jax.vmap(jax.grad(sensitivity)),
    }
    chosen = args.programs.split(",")
    programs = {k: v for k, v in programs.items() if k in chosen}
    rng = np.random.default_rng(0)
    rows = []
    for size in (int(s) for s in args.sizes.split(",")):
        points = jnp.asarray(np.asarray(p0) * np.exp(rng.uniform(-0.2, 0.2, (size, 9))))
        row = {"batch": size}
        for name, fn in programs.items():
            start = time.perf_counter()
            compiled = jax.jit(fn).lower(points).compile()
            row[f"{name}_compile_s"] = time.perf_counter() - start
            out = jax.block_until_ready(compiled(points))
            times = []
            for _ in range(args.repeats):
                start = time.perf_counter()
                jax.block_until_ready(compiled(points))
                times.append(time.perf_counter() - start)
            row[f"{name}_runs_per_s"] = size / float(np.median(times))
            if name != "forward":
                row[f"{name}_finite_members"] = int(np.sum(np.all(np.isfinite(out), axis=1)))
            print(f"batch {size} {name}: {row[f'{name}_runs_per_s']:.1f} runs/s "
                  f"(compile {row[f'{name}_compile_s']:.1f} s)", flush=True)  # fmt: skip
        rows.append(row)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps({"rtol": args.rtol, "rows": rows}, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
