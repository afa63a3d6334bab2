"""The Rosenbrock stages unrolled (the default) against in a loop (``stage_loop=True``).

Section 3's loss (the Table 2 run, 121 saved times, nine parameters ``C_x, C_y, C_theta,
K_P, K_D``, 5-20 % off the truth of a reference solve at rtol 1e-10), Rodas4P2 at rtol
1e-4 (atol 1e-7): for the forward loss, its reverse-mode gradient (the checkpointed
adjoint) and its forward-mode Jacobian (``jax.jacfwd``, ``diffrax.ForwardMode``), the
time to trace and lower, the time to compile and the median run time (``--repeats``
calls of every program in turn, after a warm-up, ``block_until_ready``); then a vmapped
batch of ``--batch`` forward runs (rtol 1e-6), its compile time and runs/s. Both
variants in one process, without the compilation cache. Writes
``benchmarks/results/stage_loop.json``.

    python benchmarks/stage_loop.py [--repeats 15] [--batch 256]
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

import mole_jax

HERE = pathlib.Path(__file__).resolve().parent
VARIANTS = {"unrolled": False, "loop": True}


def main(argv=None) -> int:
    mole_jax.setup(cache=None)  # no cache: every program compiles here
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--repeats", type=int, default=15)
    parser.add_argument("--batch", type=int, default=256)
    parser.add_argument("--out", type=pathlib.Path, default=HERE / "results" / "stage_loop.json")
    args = parser.parse_args(argv)
    cfg = mole_jax.load_run(None)
    base = cfg.model
    ts = jnp.linspace(0.0, cfg.duration, 121)
    tight = mole_jax.SolverConfig(rtol=1e-10, atol=1e-13)
    truth = mole_jax.solve(base, ts, tight).ys[:, :2]
    p0 = jnp.concatenate(
        [jnp.asarray([12.0, 12.0, 120.0]), base.driver.kp * 1.05, base.driver.kd * 0.9]
    )

    def model_at(p):
        return eqx.tree_at(
            lambda m: (m.damping.cx, m.damping.cy, m.damping.ctheta, m.driver.kp, m.driver.kd),
            base, (p[0], p[1], p[2], p[3:6], p[6:9]),
        )  # fmt: skip

    def loss_with(config):
        return lambda p: jnp.sum((mole_jax.solve(model_at(p), ts, config).ys[:, :2] - truth) ** 2)

    programs, results = {}, {}
    for variant, loop in VARIANTS.items():
        solver = mole_jax.Rodas4P2(stage_loop=loop)
        for name, transform, adjoint in [
            ("forward", lambda f: f, diffrax.RecursiveCheckpointAdjoint()),
            ("gradient", jax.grad, diffrax.RecursiveCheckpointAdjoint()),
            ("jacfwd", jax.jacfwd, diffrax.ForwardMode()),
        ]:
            config = mole_jax.SolverConfig(solver=solver, rtol=1e-4, atol=1e-7, adjoint=adjoint)
            start = time.perf_counter()
            lowered = jax.jit(transform(loss_with(config))).lower(p0)
            traced = time.perf_counter()
            programs[variant, name] = lowered.compile()
            done = time.perf_counter()
            results[f"{variant}/{name}"] = {
                "trace_lower_s": traced - start,
                "compile_s": done - traced,
                "value": jnp.ravel(programs[variant, name](p0)).tolist(),
            }
    times = {key: [] for key in programs}
    for _ in range(args.repeats):
        for key, program in programs.items():
            start = time.perf_counter()
            jax.block_until_ready(program(p0))
            times[key].append(time.perf_counter() - start)
    for (variant, name), samples in times.items():
        results[f"{variant}/{name}"]["run_ms"] = 1e3 * statistics.median(samples)

    batch = p0 * jnp.exp(
        0.2 * jax.random.uniform(jax.random.PRNGKey(0), (args.batch, 9), minval=-1, maxval=1)
    )
    batched = {}
    for variant, loop in VARIANTS.items():
        config = mole_jax.SolverConfig(solver=mole_jax.Rodas4P2(stage_loop=loop))
        start = time.perf_counter()
        run = jax.vmap(lambda p, c=config: mole_jax.solve(model_at(p), ts, c).ys)
        batched[variant] = jax.jit(run).lower(batch).compile()
        results[f"{variant}/batch"] = {"compile_s": time.perf_counter() - start}
    samples = {variant: [] for variant in batched}
    for _ in range(max(3, args.repeats // 3)):
        for variant, program in batched.items():
            start = time.perf_counter()
            jax.block_until_ready(program(batch))
            samples[variant].append(time.perf_counter() - start)
    for variant, s in samples.items():
        results[f"{variant}/batch"]["runs_per_s"] = args.batch / statistics.median(s)

    for key, r in results.items():
        shown = {k: round(v, 2) for k, v in r.items() if k != "value"}
        print(f"{key:20s} {shown}")
    for name in ("forward", "gradient", "jacfwd"):
        a = jnp.asarray(results[f"unrolled/{name}"]["value"])
        b = jnp.asarray(results[f"loop/{name}"]["value"])
        diff = float(jnp.max(jnp.abs(a - b)) / jnp.max(jnp.abs(a)))
        results[f"loop/{name}"]["relative_difference"] = diff
        print(f"{name}: loop against unrolled, largest relative difference {diff:.1e}")
    args.out.parent.mkdir(parents=True, exist_ok=True)
    info = {"batch": args.batch, "repeats": args.repeats, "devices": len(jax.devices())}
    args.out.write_text(json.dumps({"settings": info, "results": results}, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
