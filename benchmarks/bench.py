"""Benchmarks of mole_jax against scipy on this machine, side by side in one process.

``python benchmarks/bench.py [--quick] [--out benchmarks/results/results.json]``

Sections (each figure a median of repeated runs after a warm-up, ``block_until_ready``):

1. ``single``: one Table 2 tracking run (5,003 s simulated, 121 saved times), jitted
   mole_jax against ``scipy.integrate.solve_ivp`` BDF / LSODA / Radau (analytic Jacobian)
   and a NumPy fixed-step loop, each at the loosest tolerance meeting the accuracy target
   (max position error over the saved times <= ``TARGET`` m against a tight reference).
2. ``batch``: throughput (runs/s) of ``eqx.filter_vmap`` over `mole_jax.solve` on stacked
   models (arc radius varied 80-120 m) against the best scipy method run serially.
3. ``gradient``: one gradient of a calibration loss (sum of squared position errors
   against a reference trajectory) w.r.t. damping and PD gains, against one forward run;
   peak memory from XLA's memory analysis.
4. ``startup``: compile time of the first call and the wall time of a cold
   ``mole-jax simulate`` (subprocesses).
5. ``float32``: the single run in float32 (``MOLE_JAX_ENABLE_X64=0``, subprocess).

Timings assert nothing: the machine is shared and noisy. `--quick` runs everything small
(for CI: it checks that the benchmark runs and writes valid JSON).
"""

import argparse
import json
import os
import pathlib
import platform
import statistics
import subprocess
import sys
import tempfile
import time

HERE = pathlib.Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))

import diffrax  # noqa: E402
import equinox as eqx  # noqa: E402
import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402
import scipy  # noqa: E402
import scipy_reference as sr  # noqa: E402

import mole_jax  # noqa: E402
from mole_jax._plan import Plan  # noqa: E402

#: The default solver's name (``solver.method``), from the key registry.
DEFAULT_SOLVER = next(k.default for k in mole_jax.KEYS if k.name == "solver.method")

#: Accuracy target: max over the saved times of the position error |r - r_ref|, m.
TARGET = 1e-5
#: atol = ATOL_RATIO * rtol for every method (one knob per method in the search).
ATOL_RATIO = 1e-3
#: Number of saved times (the shared reference's sampling).
N_SAVE = 121
SCIPY_METHODS = ("BDF", "LSODA", "Radau")


# --------------------------------------------------------------------------------------
# Helpers
# --------------------------------------------------------------------------------------


def median_time(fn, repeats: int, warmup: int = 1) -> dict:
    """Median (and min, max) wall time of ``fn()`` over ``repeats`` calls, s.

    ``fn`` must block until its result is ready.
    """
    for _ in range(warmup):
        fn()
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        fn()
        times.append(time.perf_counter() - start)
    return {
        "median_s": statistics.median(times),
        "min_s": min(times),
        "max_s": max(times),
        "repeats": repeats,
    }


def position_error(ys: np.ndarray, ref: np.ndarray) -> float:
    """Largest distance between the saved positions ``(x, y)`` and the reference's, m."""
    ys = np.asarray(ys)
    return float(np.max(np.hypot(ys[:, 0] - ref[:, 0], ys[:, 1] - ref[:, 1])))


def machine() -> dict:
    """The machine and software the numbers come from."""
    cpu = "unknown"
    try:
        for line in pathlib.Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    return {
        "cpu": cpu,
        "cores": os.cpu_count(),
        "platform": platform.platform(),
        "python": platform.python_version(),
        "jax": jax.__version__,
        "jaxlib": jax.lib.__version__ if hasattr(jax.lib, "__version__") else None,
        "diffrax": diffrax.__version__,
        "equinox": eqx.__version__,
        "numpy": np.__version__,
        "scipy": scipy.__version__,
        "mole_jax": mole_jax.__version__,
        "jax_backend": jax.default_backend(),
        "load_average_start": list(os.getloadavg()),
    }


def rtol_grid(quick: bool) -> list[float]:
    """Candidate relative tolerances, loosest first (half decades)."""
    exps = np.arange(2.0, 5.01, 1.0) if quick else np.arange(2.0, 8.01, 0.5)
    return [float(10.0**-e) for e in exps]


def loosest(errors: list[tuple[float, float]], target: float) -> float | None:
    """The loosest rtol whose error, and the next tighter one's, meet ``target``.

    ``errors`` is ``[(rtol, error)]`` loosest first. Requiring two in a row guards
    against a lucky cancellation at one loose tolerance.
    """
    for i, (rtol, err) in enumerate(errors):
        nxt = errors[i + 1][1] if i + 1 < len(errors) else err
        if err <= target and nxt <= target:
            return rtol
    return None


# --------------------------------------------------------------------------------------
# mole_jax side
# --------------------------------------------------------------------------------------


class MoleRunner:
    """A jitted Table 2 run at tolerances given as data (no recompile per tolerance)."""

    def __init__(self, solver_name: str, ts: np.ndarray, model=None):
        self.solver = mole_jax.SOLVERS[solver_name]()
        self.name = solver_name
        self.model = mole_jax.load_run(None).model if model is None else model
        self.ts = jnp.asarray(ts)
        ts_j = self.ts
        solver = self.solver

        def run(model, rtol, atol):
            config = mole_jax.SolverConfig(solver=solver, rtol=rtol, atol=atol)
            return mole_jax.solve(model, ts_j, config)

        self._run = jax.jit(run)  # a Model's leaves are arrays: no filtering needed
        self._tolerances = {}
        start = time.perf_counter()
        jax.block_until_ready(self(1e-6))
        self.first_call_s = time.perf_counter() - start

    def __call__(self, rtol: float, model=None):
        model = self.model if model is None else model
        # Tolerances as device arrays made once: two host-to-device copies per call would
        # add ~0.1 ms to a ~1 ms run.
        if rtol not in self._tolerances:
            dtype = self.ts.dtype
            self._tolerances[rtol] = (
                jnp.asarray(rtol, dtype),
                jnp.asarray(rtol * ATOL_RATIO, dtype),
            )
        sol = self._run(model, *self._tolerances[rtol])
        return jax.block_until_ready(sol)


def stacked_models(base, radii: np.ndarray):
    """``len(radii)`` copies of ``base`` with the dogleg arc radius set per member."""
    n = len(radii)
    stacked = jax.tree.map(lambda x: jnp.broadcast_to(x, (n, *jnp.shape(x))), base)
    p = base.driver.plan
    kickoff, total = float(np.sum(np.asarray(p.lengths)[:1])), 10.0
    plans = jax.vmap(lambda r: Plan.dogleg(kickoff, r, 3.0, total, float(p.speed)))(
        jnp.asarray(radii)
    )
    return eqx.tree_at(lambda m: m.driver.plan, stacked, plans)


# --------------------------------------------------------------------------------------
# Sections
# --------------------------------------------------------------------------------------


def section_single(ctx: dict, quick: bool) -> dict:
    """One Table 2 run: tolerance search for each method, then timings."""
    ts, ref = ctx["ts"], ctx["ref"]
    grid = rtol_grid(quick)
    repeats_jax, repeats_scipy = (3, 1) if quick else (21, 5)
    out: dict = {"target_m": TARGET, "atol_ratio": ATOL_RATIO, "n_save": len(ts), "methods": {}}

    # scipy solve_ivp, analytic Jacobian, restarted at the plan's segment changes.
    for method in SCIPY_METHODS:
        errors = []
        for rtol in grid:
            try:
                res = sr.solve_ivp(t_eval=ts, method=method, rtol=rtol, atol=rtol * ATOL_RATIO)
                errors.append((rtol, position_error(res["y"], ref)))
            except RuntimeError:
                errors.append((rtol, float("inf")))
        chosen = loosest(errors, TARGET)
        entry = {"kind": "scipy", "jacobian": "analytic", "search": errors, "rtol": chosen}
        if chosen is not None:
            kw = dict(t_eval=ts, method=method, rtol=chosen, atol=chosen * ATOL_RATIO)
            res = sr.solve_ivp(**kw)
            entry.update(timing=median_time(lambda kw=kw: sr.solve_ivp(**kw), repeats_scipy))
            entry.update(error_m=position_error(res["y"], ref), nfev=res["nfev"],
                         njev=res["njev"], nlu=res["nlu"])  # fmt: skip
            if not quick:
                kw_fd = dict(kw, jacobian=False)
                entry["timing_fd_jacobian"] = median_time(
                    lambda kw=kw_fd: sr.solve_ivp(**kw), repeats_scipy
                )
        out["methods"][f"scipy_{method}"] = entry
        print(f"  scipy {method}: rtol {chosen}", _fmt_timing(entry.get("timing")), flush=True)

    # NumPy fixed-step loop (linearly implicit Euler): dt for accuracy, not stability.
    fixed = {"kind": "numpy", "scheme": "linearly implicit (Rosenbrock) Euler, analytic J",
             "search": []}  # fmt: skip
    dts = (20.0, 10.0, 5.0) if quick else (40.0, 20.0, 10.0, 5.0, 2.0)
    for dt in dts:
        res = sr.fixed_step(t_eval=ts, dt=dt)
        fixed["search"].append((dt, position_error(res["y"], ref)))
    chosen = loosest(fixed["search"], TARGET)
    fixed["dt_s"] = chosen
    if chosen is not None:
        res = sr.fixed_step(t_eval=ts, dt=chosen)
        fixed["steps"] = res["nsteps"]
        fixed["error_m"] = position_error(res["y"], ref)
        fixed["timing"] = median_time(lambda: sr.fixed_step(t_eval=ts, dt=chosen), repeats_scipy)
    # An explicit method is limited by stability: RK4's real-axis limit is |h lambda| < 2.785.
    fixed["explicit_rk4_stable_dt_s"] = 2.785 / ctx["fast_eigenvalue"]
    fixed["explicit_rk4_steps_needed"] = ctx["duration"] / fixed["explicit_rk4_stable_dt_s"]
    out["methods"]["numpy_fixed_step"] = fixed
    print(f"  numpy fixed step: dt {chosen}", _fmt_timing(fixed.get("timing")), flush=True)

    # mole_jax: the default solver and diffrax's ESDIRK (the others in the full run), jitted.
    solvers = (
        ["rodas4p2", "kvaerno3"]
        if quick
        else ["rodas4p2", "rodas4p", "ros3", "kvaerno3", "kvaerno5", "implicit_euler"]
    )
    for name in solvers:
        runner = MoleRunner(name, ts)
        errors, steps = [], {}
        for rtol in grid:
            sol = runner(rtol)
            ok = bool(sol.ok)
            errors.append((rtol, position_error(sol.ys, ref) if ok else float("inf")))
            steps[rtol] = int(sol.num_steps)
        chosen = loosest(errors, TARGET)
        entry = {"kind": "mole_jax", "solver": name, "search": errors, "rtol": chosen,
                 "first_call_s": runner.first_call_s}  # fmt: skip
        if chosen is not None:
            sol = runner(chosen)
            entry.update(timing=median_time(lambda r=runner, c=chosen: r(c), repeats_jax))
            entry.update(error_m=position_error(sol.ys, ref), num_steps=int(sol.num_steps),
                         num_rejected=int(sol.num_rejected_steps))  # fmt: skip
        out["methods"][f"mole_jax_{name}"] = entry
        if name == "kvaerno3":
            ctx["kvaerno3_rtol"] = chosen
        print(f"  mole_jax {name}: rtol {chosen}", _fmt_timing(entry.get("timing")), flush=True)
        if name == DEFAULT_SOLVER:
            out["loop_floor"] = _loop_floor(runner, entry, repeats_jax)

    # The project's defaults (rtol 1e-6, atol 1e-9, t1/10 saves = 25,182 times).
    if not quick:
        out["mole_jax_defaults"] = _defaults_run(repeats_jax)

    best_scipy = _best(out["methods"], "scipy")
    best_jax = _best(out["methods"], "mole_jax")
    if best_scipy and best_jax:
        s, j = out["methods"][best_scipy], out["methods"][best_jax]
        out["best_scipy"], out["best_mole_jax"] = best_scipy, best_jax
        out["speedup"] = s["timing"]["median_s"] / j["timing"]["median_s"]
        ctx["best_scipy"] = (best_scipy.removeprefix("scipy_"), s["rtol"])
        ctx["best_jax"] = (j["solver"], j["rtol"])
    return out


def _loop_floor(runner: "MoleRunner", entry: dict, repeats: int) -> dict:
    """What the solve costs without the model: the same solver, tolerance, save times and
    step budget on a linear 11-state ODE ``y' = A y + b`` (A the model's Jacobian in the
    arc), whose evaluations cost next to nothing. Its time per step is the floor set by
    diffrax's loop and the solver's linear algebra on this CPU."""
    if entry.get("rtol") is None:
        return {}
    model = runner.model
    z = jnp.full(11, 0.1)
    a = jax.jacfwd(lambda y: model.vector_field(jnp.asarray(2000.0), y))(z)
    ts, rtol = runner.ts, entry["rtol"]

    def linear(rtol):
        return diffrax.diffeqsolve(
            diffrax.ODETerm(lambda t, y, args: a @ y + 1e-3), runner.solver, 0.0, ts[-1],
            None, jnp.zeros(11), saveat=diffrax.SaveAt(ts=ts),
            stepsize_controller=diffrax.PIDController(rtol=rtol, atol=rtol * ATOL_RATIO),
            max_steps=mole_jax.DEFAULT_MAX_STEPS,
        )  # fmt: skip

    run = jax.jit(linear)
    sol = jax.block_until_ready(run(rtol))
    timing = median_time(lambda: jax.block_until_ready(run(rtol)), repeats)
    return {"num_steps": int(sol.stats["num_steps"]), "timing": timing,
            "model_num_steps": entry["num_steps"], "model_timing": entry["timing"]}  # fmt: skip


def _defaults_run(repeats: int) -> dict:
    """The project's defaults: rtol 1e-6, atol 1e-9, saves every t1/10 (25,182 times)."""
    cfg = mole_jax.load_run(None)
    ts = jnp.asarray(cfg.ts)
    run = eqx.filter_jit(lambda m: mole_jax.solve(m, ts, cfg.solver))
    sol = jax.block_until_ready(run(cfg.model))
    return {
        "solver": type(cfg.solver.solver).__name__, "rtol": cfg.solver.rtol,
        "atol": cfg.solver.atol, "n_save": len(cfg.ts), "num_steps": int(sol.num_steps),
        "timing": median_time(lambda: jax.block_until_ready(run(cfg.model)), repeats),
    }  # fmt: skip


def _best(methods: dict, kind: str) -> str | None:
    timed = {k: v for k, v in methods.items() if v.get("kind") == kind and "timing" in v}
    return min(timed, key=lambda k: timed[k]["timing"]["median_s"]) if timed else None


def _fmt_timing(t):
    return "(no timing)" if t is None else f"{t['median_s'] * 1e3:.2f} ms"


def section_batch(ctx: dict, quick: bool) -> dict:
    """Batched sweep throughput of vmap(solve) against the serial scipy loop."""
    ts = jnp.asarray(ctx["ts"])
    solver_name, rtol = ctx.get("best_jax", ("rodas4p2", 1e-4))
    solver = mole_jax.SOLVERS[solver_name]()
    config = mole_jax.SolverConfig(solver=solver, rtol=rtol, atol=rtol * ATOL_RATIO)
    base = mole_jax.load_run(None).model
    sizes = (2,) if quick else (1, 4, 16, 64, 256, 1024, 4096)
    batched = eqx.filter_jit(eqx.filter_vmap(lambda m: mole_jax.solve(m, ts, config)))
    out: dict = {"solver": solver_name, "rtol": rtol, "varied": "plan.radius 80-120 m",
                 "mole_jax": []}  # fmt: skip
    for n in sizes:
        models = stacked_models(base, np.linspace(80.0, 120.0, n))
        start = time.perf_counter()
        sol = jax.block_until_ready(batched(models))
        first = time.perf_counter() - start
        repeats = 1 if (quick or n >= 1024) else 3
        timing = median_time(lambda m=models: jax.block_until_ready(batched(m)), repeats, 0)
        row = {"batch": n, "first_call_s": first, "timing": timing,
               "runs_per_s": n / timing["median_s"], "all_ok": bool(np.all(sol.ok)),
               "max_steps_member": int(np.max(sol.num_steps)),
               "mean_steps_member": float(np.mean(sol.num_steps))}  # fmt: skip
        out["mole_jax"].append(row)
        print(f"  batch {n}: {row['runs_per_s']:.0f} runs/s", flush=True)
        if n == 4:
            # Accuracy of the extreme members against a tight scipy run of their own plan.
            out["member_errors_m"] = {}
            for i, r in ((0, 80.0), (3, 120.0)):
                tight = sr.solve_ivp(sr.Params(radius=r), ctx["ts"], method="LSODA",
                                     rtol=1e-11, atol=1e-13)  # fmt: skip
                out["member_errors_m"][f"radius_{r:g}"] = position_error(sol.ys[i], tight["y"])

    out["devices"] = _batch_on_devices(solver_name, rtol, (8,) if quick else (256, 512, 1024, 4096))

    method, s_rtol = ctx.get("best_scipy", ("LSODA", 1e-4))
    k = 2 if quick else 8
    radii = np.linspace(80.0, 120.0, k)

    def serial():
        for r in radii:
            sr.solve_ivp(sr.Params(radius=float(r)), t_eval=ctx["ts"], method=method,
                         rtol=s_rtol, atol=s_rtol * ATOL_RATIO)  # fmt: skip

    timing = median_time(serial, 1 if quick else 3, 0)
    out["scipy"] = {"method": method, "rtol": s_rtol, "runs": k, "timing": timing,
                    "runs_per_s": k / timing["median_s"]}  # fmt: skip
    best = max(out["mole_jax"], key=lambda r: r["runs_per_s"])
    out["best_batch"] = best["batch"]
    out["speedup"] = best["runs_per_s"] / out["scipy"]["runs_per_s"]
    rows = out["devices"].get("rows", [])
    if rows:
        best_dev = max(rows, key=lambda r: r["runs_per_s"])
        out["best_devices_batch"] = best_dev["batch"]
        out["speedup_devices"] = best_dev["runs_per_s"] / out["scipy"]["runs_per_s"]
    return out


_DEVICES_SCRIPT = r"""
import json, os, sys, time
sys.path.insert(0, sys.argv[1])
import numpy as np, jax, jax.numpy as jnp, equinox as eqx
from jax.sharding import Mesh, PartitionSpec
import mole_jax
mole_jax.setup()  # the cache; the device count is this process's XLA_FLAGS
from bench import stacked_models, median_time
solver, rtol = sys.argv[2], float(sys.argv[3])
sizes = [int(n) for n in sys.argv[4].split(",")]
base = mole_jax.load_run(None).model
ts = jnp.linspace(0.0, float(sys.argv[5]), int(sys.argv[6]))
config = mole_jax.SolverConfig(solver=mole_jax.SOLVERS[solver](), rtol=rtol, atol=rtol * 1e-3)
mesh = Mesh(np.array(jax.devices()), ("member",))
rows = []
for n in sizes:
    models = stacked_models(base, np.linspace(80.0, 120.0, n))
    dynamic, static = eqx.partition(models, eqx.is_array)
    def members(d):
        sol = jax.vmap(lambda m: mole_jax.solve(eqx.combine(m, static), ts, config))(d)
        return eqx.partition(sol, eqx.is_array)[0]
    # check_vma=False: the plan's scan starts from unvarying zeros.
    run = jax.jit(jax.shard_map(members, mesh=mesh, in_specs=PartitionSpec("member"),
                                out_specs=PartitionSpec("member"), check_vma=False))
    dynamic = jax.device_put(dynamic, jax.sharding.NamedSharding(mesh, PartitionSpec("member")))
    start = time.perf_counter()
    sol = jax.block_until_ready(run(dynamic))
    first = time.perf_counter() - start
    timing = median_time(lambda: jax.block_until_ready(run(dynamic)), 3, 0)
    rows.append({"batch": n, "first_call_s": first, "timing": timing,
                 "runs_per_s": n / timing["median_s"],
                 "all_ok": bool(np.all(np.asarray(sol.result) == 0)),
                 "max_steps_member": int(np.max(sol.num_steps))})
print(json.dumps({"devices": len(jax.devices()), "rows": rows}))
"""


def _batch_on_devices(solver: str, rtol: float, sizes) -> dict:
    """The batched runs split over one XLA host device per core (a subprocess with
    ``--xla_force_host_platform_device_count``), members sharded with ``shard_map``."""
    cores = os.cpu_count() or 1
    env = dict(os.environ)
    env["XLA_FLAGS"] = (
        env.get("XLA_FLAGS", "") + f" --xla_force_host_platform_device_count={cores}"
    ).strip()
    duration = float(sr.Table2(sr.Params()).plan.duration)
    args = [str(HERE), solver, repr(rtol), ",".join(map(str, sizes)), repr(duration), str(N_SAVE)]
    proc = subprocess.run([sys.executable, "-c", _DEVICES_SCRIPT, *args], capture_output=True,
                          text=True, env=env, timeout=1200)  # fmt: skip
    if proc.returncode != 0:
        return {"error": proc.stderr[-2000:]}
    out = json.loads(proc.stdout.strip().splitlines()[-1])
    for row in out["rows"]:
        print(f"  batch {row['batch']} on {out['devices']} devices: "
              f"{row['runs_per_s']:.0f} runs/s", flush=True)  # fmt: skip
    return out


def section_gradient(ctx: dict, quick: bool) -> dict:
    """Cost of one gradient of a calibration loss against one forward run."""
    ts = jnp.asarray(ctx["ts"])
    solver_name, rtol = ctx.get("best_jax", ("rodas4p2", 1e-4))
    base = mole_jax.load_run(None).model
    reference = jnp.asarray(ctx["ref"][:, :2])
    params0 = {
        "damping": jnp.asarray([12.0, 12.0, 120.0]),  # cx, cy, ctheta (truth 10, 10, 100)
        "kp": base.driver.kp * 1.05,
        "kd": base.driver.kd * 1.05,
    }
    out: dict = {
        "solver": solver_name,
        "rtol": rtol,
        "parameters": "cx, cy, ctheta, K_P, K_D",
        "loss": "sum over 121 saved times of |r - r_ref|^2, m^2",
        "adjoints": {},
    }
    repeats = 2 if quick else 11

    def model_of(params):
        d = params["damping"]
        m = eqx.tree_at(lambda m: (m.damping.cx, m.damping.cy, m.damping.ctheta),
                        base, (d[0], d[1], d[2]))  # fmt: skip
        return eqx.tree_at(lambda m: (m.driver.kp, m.driver.kd), m, (params["kp"], params["kd"]))

    def costs(solver_name, rtol):
        adjoints = {}
        choices = (
            ("recursive_checkpoint", diffrax.RecursiveCheckpointAdjoint()),
            ("forward_mode", diffrax.ForwardMode()),
        )
        # Quick mode: forward mode alone, whose gradient compiles in about half the time
        # of reverse mode's (RESULTS.md, section 3).
        for adjoint_name, adjoint in choices[1:] if quick else choices:
            config = mole_jax.SolverConfig(
                solver=mole_jax.SOLVERS[solver_name](), rtol=rtol, atol=rtol * ATOL_RATIO,
                adjoint=adjoint,
            )  # fmt: skip

            def loss(params, config=config):
                sol = mole_jax.solve(model_of(params), ts, config)
                return jnp.sum((sol.ys[:, :2] - reference) ** 2)

            fwd = jax.jit(loss)
            if adjoint_name == "forward_mode":
                grad = jax.jit(jax.jacfwd(loss))
            else:
                grad = jax.jit(jax.grad(loss))
            entry = {}
            for label, fn in (("forward", fwd), ("gradient", grad)):
                start = time.perf_counter()
                compiled = fn.lower(params0).compile()
                entry[f"{label}_compile_s"] = time.perf_counter() - start
                mem = compiled.memory_analysis()
                if mem is not None:
                    entry[f"{label}_peak_bytes"] = int(
                        mem.temp_size_in_bytes + mem.argument_size_in_bytes
                        + mem.output_size_in_bytes
                    )  # fmt: skip
                entry[label] = median_time(
                    lambda c=compiled: jax.block_until_ready(c(params0)), repeats
                )
            g = grad(params0)
            entry["gradient_finite"] = bool(all(np.all(np.isfinite(v)) for v in g.values()))
            entry["ratio"] = entry["gradient"]["median_s"] / entry["forward"]["median_s"]
            adjoints[adjoint_name] = entry
            print(
                f"  gradient {solver_name} ({adjoint_name}): ratio {entry['ratio']:.2f}", flush=True
            )
        return adjoints

    out["adjoints"] = costs(solver_name, rtol)
    # The ESDIRK for comparison: a Rosenbrock step differentiates its own Jacobian
    # (second derivatives of the vector field), Kvaerno3's chord iterations do not.
    other = ctx.get("kvaerno3_rtol")
    if not quick and other is not None and solver_name != "kvaerno3":
        out["kvaerno3"] = {"rtol": other, "adjoints": costs("kvaerno3", other)}
    # Check the reverse-mode gradient against a central difference along one direction.
    if not quick:
        config = mole_jax.SolverConfig(solver=mole_jax.SOLVERS[solver_name](), rtol=1e-8,
                                       atol=1e-11)  # fmt: skip

        def tight_loss(params):
            sol = mole_jax.solve(model_of(params), ts, config)
            return jnp.sum((sol.ys[:, :2] - reference) ** 2)

        g = jax.jit(jax.grad(tight_loss))(params0)
        h = 1e-2
        plus = dict(params0, kp=params0["kp"].at[0].add(h))
        minus = dict(params0, kp=params0["kp"].at[0].add(-h))
        fd = (jax.jit(tight_loss)(plus) - jax.jit(tight_loss)(minus)) / (2 * h)
        out["check_dloss_dkp_axial"] = {
            "grad": float(g["kp"][0]),
            "central_difference": float(fd),
        }
    best = min(out["adjoints"].values(), key=lambda e: e["ratio"])
    out["ratio"] = best["ratio"]
    if "kvaerno3" in out:
        k3 = min(out["kvaerno3"]["adjoints"].values(), key=lambda e: e["ratio"])
        out["kvaerno3"]["ratio"] = k3["ratio"]
        fastest_forward = min(e["forward"]["median_s"] for e in out["adjoints"].values())
        fastest_gradient = min(
            e["gradient"]["median_s"]
            for block in (out["adjoints"], out["kvaerno3"]["adjoints"])
            for e in block.values()
        )
        out["fastest_gradient_vs_fastest_forward"] = fastest_gradient / fastest_forward
    return out


_STARTUP_SCRIPT = r"""
import json, time, sys
t0 = time.perf_counter()
import jax, jax.numpy as jnp
import mole_jax
mole_jax.setup()  # as the command line does
t1 = time.perf_counter()
cfg = mole_jax.load_run(None)
t2 = time.perf_counter()
sol = mole_jax.simulate(cfg.model, cfg.ts, cfg.solver)
sol.ys.block_until_ready()
t3 = time.perf_counter()
runs = []
for _ in range(3):
    s = time.perf_counter()
    mole_jax.simulate(cfg.model, cfg.ts, cfg.solver).ys.block_until_ready()
    runs.append(time.perf_counter() - s)
runs.sort()
print(json.dumps({"import_s": t1 - t0, "load_run_s": t2 - t1, "first_call_s": t3 - t2,
                  "warm_call_s": runs[1], "compile_s": (t3 - t2) - runs[1],
                  "num_steps": int(sol.num_steps), "n_save": len(cfg.ts)}))
"""


def section_startup(ctx: dict, quick: bool) -> dict:
    """First-call compile time, and a cold ``mole-jax simulate`` (subprocesses)."""
    out: dict = {}
    env = dict(os.environ)
    proc = subprocess.run([sys.executable, "-c", _STARTUP_SCRIPT], capture_output=True,
                          text=True, env=env, timeout=300)  # fmt: skip
    if proc.returncode == 0:
        out["first_call"] = json.loads(proc.stdout.strip().splitlines()[-1])
    else:
        out["first_call"] = {"error": proc.stderr[-2000:]}
    walls = []
    for _ in range(0 if quick else 3):
        with tempfile.TemporaryDirectory() as tmp:
            start = time.perf_counter()
            proc = subprocess.run(
                [sys.executable, "-m", "mole_jax", "simulate", "--out", f"{tmp}/out", "--quiet"],
                capture_output=True, text=True, env=env, timeout=300,
            )  # fmt: skip
            walls.append(time.perf_counter() - start)
            if proc.returncode != 0:
                out["cli_error"] = proc.stderr[-2000:]
                break
    if walls:
        out["cli_simulate"] = {
            "wall_s_median": statistics.median(walls),
            "wall_s": walls,
            "command": "python -m mole_jax simulate --out DIR --quiet",
        }
    return out


_FLOAT32_SCRIPT = r"""
import json, sys, time
import numpy as np
import jax, jax.numpy as jnp, equinox as eqx
import mole_jax
mole_jax.setup()
ts = np.load(sys.argv[1]); ref = np.load(sys.argv[2]); solver = sys.argv[3]
rtols = [float(r) for r in sys.argv[4].split(",")]
repeats = int(sys.argv[5])
model = mole_jax.load_run(None).model
dtype = model.robot.mass.dtype
ts_j = jnp.asarray(ts, dtype)
s = mole_jax.SOLVERS[solver]()
def one(m, r, a):
    return mole_jax.solve(m, ts_j, mole_jax.SolverConfig(solver=s, rtol=r, atol=a))
run = eqx.filter_jit(one)
out = {"dtype": str(dtype), "solver": solver, "runs": []}
for rtol in rtols:
    r, a = jnp.asarray(rtol, dtype), jnp.asarray(rtol * 1e-3, dtype)
    sol = jax.block_until_ready(run(model, r, a))
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        jax.block_until_ready(run(model, r, a))
        times.append(time.perf_counter() - t0)
    ys = np.asarray(sol.ys, np.float64)
    err = float(np.max(np.hypot(ys[:, 0] - ref[:, 0], ys[:, 1] - ref[:, 1])))
    err = err if bool(sol.ok) else None
    out["runs"].append({"rtol": rtol, "ok": bool(sol.ok), "message": sol.message(), "error_m": err,
                        "num_steps": int(sol.num_steps), "median_s": float(np.median(times))})
print(json.dumps(out))
"""


def section_float32(ctx: dict, quick: bool) -> dict:
    """float64 against float32 (a subprocess with MOLE_JAX_ENABLE_X64=0)."""
    solver_name, rtol = ctx.get("best_jax", ("rodas4p2", 1e-4))
    rtols = sorted({rtol, 1e-3, 1e-4, 1e-5}, reverse=True)
    if quick:
        rtols = [rtol]
    repeats = 2 if quick else 11
    out: dict = {"target_m": TARGET}
    with tempfile.TemporaryDirectory() as tmp:
        np.save(f"{tmp}/ts.npy", ctx["ts"])
        np.save(f"{tmp}/ref.npy", ctx["ref"])
        args = [f"{tmp}/ts.npy", f"{tmp}/ref.npy", solver_name, ",".join(map(str, rtols)),
                str(repeats)]  # fmt: skip
        for label, x64 in (("float32", "0"),) if quick else (("float64", "1"), ("float32", "0")):
            env = dict(os.environ, MOLE_JAX_ENABLE_X64=x64)
            proc = subprocess.run([sys.executable, "-c", _FLOAT32_SCRIPT, *args],
                                  capture_output=True, text=True, env=env, timeout=600)  # fmt: skip
            if proc.returncode == 0:
                out[label] = json.loads(proc.stdout.strip().splitlines()[-1])
            else:
                out[label] = {"error": proc.stderr[-2000:]}
    f32 = out.get("float32", {}).get("runs", [])
    meets = [r for r in f32 if r["error_m"] is not None and r["error_m"] <= TARGET]
    out["float32_meets_target"] = bool(meets)
    if meets:
        loose = max(meets, key=lambda r: r["rtol"])
        f64 = {r["rtol"]: r for r in out.get("float64", {}).get("runs", [])}
        out["float32_rtol"] = loose["rtol"]
        if loose["rtol"] in f64:
            out["speedup_vs_float64"] = f64[loose["rtol"]]["median_s"] / loose["median_s"]
    return out


SECTIONS = {
    "single": section_single,
    "batch": section_batch,
    "gradient": section_gradient,
    "startup": section_startup,
    "float32": section_float32,
}


def reference(ctx: dict, quick: bool) -> dict:
    """The tight reference: scipy Radau, rtol 1e-10, restarted at the segment changes,
    cross-checked against LSODA (rtol 1e-11) and the project's shared reference."""
    p = sr.Params()
    model = sr.Table2(p)
    duration = model.plan.duration
    ts = np.linspace(0.0, duration, N_SAVE)
    tight = sr.solve_ivp(p, ts, method="Radau", rtol=1e-10, atol=1e-12)
    ctx.update(ts=ts, ref=tight["y"], duration=duration)
    info = {"method": "scipy Radau rtol 1e-10 atol 1e-12 (analytic Jacobian, restarts at jumps)"}
    if not quick:
        check = sr.solve_ivp(p, ts, method="LSODA", rtol=1e-11, atol=1e-13)
        info["vs_lsoda_1e-11_m"] = position_error(check["y"], tight["y"])
    shared = _shared_reference()
    if shared is not None:
        rows = sr.solve_ivp(p, shared["t"], method="Radau", rtol=1e-10, atol=1e-12)["y"]
        info["vs_shared_reference_rel"] = {
            name: float(np.max(np.abs(rows[:, i] - shared[name])) / (np.ptp(shared[name]) or 1))
            for i, name in enumerate(("x", "y", "theta", "vx", "vy", "omega"))
        }
    # The stiff eigenvalue of the rotational PD loop: J s^2 + (C + K_D) s + K_P = 0.
    j, c, kd = p.inertia, p.ctheta, p.kd[2]
    ctx["fast_eigenvalue"] = (c + kd) / j
    info["fast_eigenvalue_per_s"] = -ctx["fast_eigenvalue"]
    return info


def _shared_reference():
    for parent in HERE.parents:
        path = parent / "shared" / "reference" / "table2_track.csv"
        if path.is_file():
            return np.genfromtxt(path, delimiter=",", names=True)
    return None


def main(argv=None) -> int:
    mole_jax.setup()  # the compilation cache and CPU devices, as the command line has them
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--quick", action="store_true", help="small and fast (CI smoke test)")
    parser.add_argument("--out", type=pathlib.Path, default=HERE / "results" / "results.json")
    parser.add_argument("--sections", default=",".join(SECTIONS),
                        help=f"comma-separated subset of {','.join(SECTIONS)}")  # fmt: skip
    args = parser.parse_args(argv)
    sections = [s for s in args.sections.split(",") if s]
    for s in sections:
        if s not in SECTIONS:
            parser.error(f"unknown section {s!r}; choose from {', '.join(SECTIONS)}")
    start = time.perf_counter()
    ctx: dict = {}
    results: dict = {"quick": args.quick, "machine": machine(), "target_m": TARGET}
    print("reference ...", flush=True)
    results["reference"] = reference(ctx, args.quick)
    for name in sections:
        print(f"{name} ...", flush=True)
        t0 = time.perf_counter()
        results[name] = SECTIONS[name](ctx, args.quick)
        results[name]["section_wall_s"] = time.perf_counter() - t0
    results["machine"]["load_average_end"] = list(os.getloadavg())
    results["wall_s"] = time.perf_counter() - start
    args.out.parent.mkdir(parents=True, exist_ok=True)
    tmp = args.out.with_suffix(".tmp")
    tmp.write_text(json.dumps(results, indent=2, default=float) + "\n")
    tmp.replace(args.out)
    print(f"wrote {args.out} ({results['wall_s']:.0f} s)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
