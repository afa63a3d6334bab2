"""The adjoints side by side on benchmarks/RESULTS.md section 3's loss.

The Table 2 tracking run (5,003 s, 121 saved times), the sum over the saved times of the
squared distance from a reference trajectory (a solve at rtol 1e-10 with Table 2's
damping and gains), as a function of nine parameters (``C_x, C_y, C_theta``, ``K_P``,
``K_D``) 5-20 % off the truth. For each adjoint (``checkpoint``:
``diffrax.RecursiveCheckpointAdjoint``, ``forward``: ``diffrax.ForwardMode`` with
``jax.jacfwd``, ``interpolated``: `mole_jax.InterpolatedAdjoint`, ``sensitivity``:
`mole_jax.SensitivityAdjoint`; a ``-loop`` suffix: the same with
``Rodas4P2(stage_loop=True)``, whose programs are smaller) and each ``rtol``
(``atol = 1e-3 rtol``): the forward loss's and the gradient's compile times and median
wall times (``--repeats`` rounds after a warm-up, each round one call of every program
of that ``rtol`` in turn, ``block_until_ready``; no persistent compilation cache, so
every compile is measured), their ratio, and
the gradient's error against central differences of solves at rtol 1e-10 (relative step
1e-5): the largest error of ``p_i dL/dp_i`` over the nine parameters, relative to the
largest ``|p_i dL/dp_i|``.

    python benchmarks/adjoint.py [--rtols 1e-4,1e-6,1e-8] [--repeats 7]
        [--adjoints checkpoint,forward,interpolated,sensitivity,sensitivity-loop]
"""

import argparse
import json
import pathlib
import statistics
import time

import diffrax
import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

import mole_jax

HERE = pathlib.Path(__file__).resolve().parent

ADJOINTS = {
    "checkpoint": diffrax.RecursiveCheckpointAdjoint,
    "forward": diffrax.ForwardMode,
    "interpolated": mole_jax.InterpolatedAdjoint,
    "sensitivity": mole_jax.SensitivityAdjoint,
}


def _round_robin(fns, repeats):
    """Median wall time of each of ``fns`` after a warm-up, the calls taken in turn
    (one of each per round), so that a change in the machine's load falls on all alike."""
    for fn in fns.values():
        fn()
    times = {name: [] for name in fns}
    for _ in range(repeats):
        for name, fn in fns.items():
            start = time.perf_counter()
            fn()
            times[name].append(time.perf_counter() - start)
    return {name: statistics.median(t) for name, t in times.items()}


def main(argv=None) -> int:
    # The command line's CPU devices, without its compilation cache (compiles are measured).
    mole_jax.setup(cache=None)
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--rtols", default="1e-4,1e-6,1e-8")
    parser.add_argument(
        "--adjoints", default="checkpoint,forward,interpolated,sensitivity,sensitivity-loop"
    )
    parser.add_argument("--repeats", type=int, default=7)
    parser.add_argument("--out", type=pathlib.Path, default=HERE / "results" / "adjoint.json")
    args = parser.parse_args(argv)
    cfg = mole_jax.load_run(None)
    base = cfg.model
    ts = jnp.linspace(0.0, cfg.duration, 121)
    tight = mole_jax.SolverConfig(rtol=1e-10, atol=1e-13)
    truth = mole_jax.solve(base, ts, tight).ys[:, :2]
    p0 = jnp.concatenate(
        [jnp.asarray([12.0, 12.0, 120.0]), base.driver.kp * 1.05, base.driver.kd * 0.9]
    )

    def loss_with(config):
        def loss(p):
            m = eqx.tree_at(
                lambda m: (m.damping.cx, m.damping.cy, m.damping.ctheta, m.driver.kp, m.driver.kd),
                base, (p[0], p[1], p[2], p[3:6], p[6:9]),
            )  # fmt: skip
            return jnp.sum((mole_jax.solve(m, ts, config).ys[:, :2] - truth) ** 2)

        return loss

    reference = jax.jit(loss_with(tight))
    fd = []
    for i in range(9):
        h = 1e-5 * float(p0[i])
        up, down = reference(p0.at[i].add(h)), reference(p0.at[i].add(-h))
        fd.append(float(up - down) / (2 * h))
    scaled_fd = np.asarray(fd) * np.asarray(p0)

    rows = []
    for rtol in (float(r) for r in args.rtols.split(",")):
        calls, row_of = {}, {}
        for name in args.adjoints.split(","):
            adjoint, _, loop = name.partition("-")
            solver = mole_jax.Rodas4P2(stage_loop=bool(loop))
            config = mole_jax.SolverConfig(
                solver=solver, rtol=rtol, atol=rtol * 1e-3, adjoint=ADJOINTS[adjoint]()
            )
            loss = loss_with(config)
            grad = jax.jacfwd(loss) if adjoint == "forward" else jax.grad(loss)
            row = row_of[name] = {"rtol": rtol, "adjoint": name}
            for label, fn in (("forward", loss), ("gradient", grad)):
                start = time.perf_counter()
                compiled = jax.jit(fn).lower(p0).compile()
                row[f"{label}_compile_s"] = time.perf_counter() - start
                calls[name, label] = lambda c=compiled: jax.block_until_ready(c(p0))
            g = np.asarray(compiled(p0))
            scaled = g * np.asarray(p0)
            row["error_vs_fd"] = float(
                np.max(np.abs(scaled - scaled_fd)) / np.max(np.abs(scaled_fd))
            )
            row["gradient_finite"] = bool(np.all(np.isfinite(g)))
        for (name, label), median in _round_robin(calls, args.repeats).items():
            row_of[name][f"{label}_s"] = median
        for name, row in row_of.items():
            row["ratio"] = row["gradient_s"] / row["forward_s"]
            rows.append(row)
            print(
                f"rtol {rtol:g} {name}: forward {row['forward_s'] * 1e3:.2f} ms, gradient "
                f"{row['gradient_s'] * 1e3:.2f} ms (ratio {row['ratio']:.2f}), compile "
                f"{row['forward_compile_s']:.1f} / {row['gradient_compile_s']:.1f} s, "
                f"error {row['error_vs_fd']:.1e}",
                flush=True,
            )
    args.out.parent.mkdir(parents=True, exist_ok=True)
    out = {"loss": "RESULTS.md section 3", "fd_scaled_gradient": scaled_fd.tolist(), "rows": rows}
    args.out.write_text(json.dumps(out, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
