"""Render ``results/results.json`` (and ``results/calibration.json``) as ``RESULTS.md``.

``python benchmarks/report.py [--results results/results.json] [--out RESULTS.md]``

The targets (issue 5) are checked here, and every miss is printed with its factor; the
analysis of what limits each one is kept in ``LIMITS`` below, next to the numbers.
"""

import argparse
import json
import pathlib

HERE = pathlib.Path(__file__).resolve().parent

#: Targets on a 2-core CPU (issue 5): (key, description, comparison, value).
TARGETS = {
    "batch": ("batched runs vs best scipy method run serially", ">=", 100.0),
    "single": ("single run vs best scipy method", ">=", 20.0),
    "gradient": ("one gradient / one forward run", "<=", 3.0),
    "compile": ("first call compile time, s", "<", 5.0),
}

#: What was changed for speed, with the measured effect.
CHANGES = """\
### Changed for speed: jumps (`mole_jax/_simulate.py`)

The plan's rate jumps at its segment changes (t = 1,000 s and 3,618 s) and stops at its
end, which is where a Table 2 run ends. Saving every step showed the solver creeping up to
each of these times in ~30 shrinking steps, each after a rejection (Zeno-like): with
`ClipStepSizeController(jump_ts=...)` the step ends at `prevbefore(J)`, but a stage time
`t0 + c (t1 - t0)` (Kvaerno3's last stage, `c = 1`) can round onto `J`; and at the end the
last stage lands on `t1`, where the plan reports "stopped" (moving the end jump out, as
before, does not help: the vector field still sees it). `_solve` now (a) brackets each jump
by 16 ulps, `jump_ts = [J (1 - d), J (1 + d)]`, so every stage of the step before sits on
the left, a ~1e-11 s step crosses the jump, and the next starts on the right; (b) evaluates
the vector field at `min(t, t1 (1 - d))`, so no stage sees past the end. Same equations,
same or smaller errors against `shared/reference/*.csv`; steps for Table 2 (121 saves):

| rtol | steps before | steps after | position error vs tight reference, before / after |
|---|---|---|---|
| 1e-6 (default) | 490 (128 rejected) | 294 (11 rejected) | 2.6e-9 / 2.9e-9 m |
| 1e-4 | 236 (93 rejected) | 92 (2 rejected) | 2.4e-7 / 2.0e-7 m |
| 1e-3 | 74 (30 rejected) | 63 (1 rejected) | 1.9e-4 / 1.2e-6 m |
| 1e-2 | 56 (20 rejected) | 49 (0 rejected) | 1.9e-4 / 5.4e-6 m |

Before, the loosest tolerance meeting 1e-5 m was rtol 1e-4 (the creeping at the end cost
1.9e-4 m at looser ones); after, rtol 1e-2. Measured in one process (medians of 30):
at the accuracy target 12.4-14.0 ms before, 2.9-3.1 ms after (**4.3-4.5x**); at the
default rtol 1e-6, 25.6 ms before, 14.7-15.3 ms after (1.7x).

The other references: total memory (Earth) 470 -> 274 steps, linear/lateral/tensor
857 -> 849, open loop 715 -> 715 (no jumps). Solvers with a stage beyond the step end
(Kvaerno4 `c = 1.15`, Kvaerno5 `c = 1.23`) still see a jump inside the step: Kvaerno3
stays the default (it is also the fastest here).
"""

#: What limits each target where it is missed: measured (profiles in README.md).
LIMITS = """\
### What limits the missed targets (measured, not guessed)

Profiles: `results/profile_single.txt` and `results/profile_batch1024.txt`
(`python benchmarks/profile_step.py --batch 1` / `--batch 1024`, Kvaerno3 rtol 1e-2).

- **Single run: the cost per evaluation on XLA:CPU, not the arithmetic, nor the steps.**
  At the accuracy target Kvaerno3 takes 49 steps; the trace counts 608 triangular solves,
  i.e. ~300 chord iterations (~6 per step: 3 implicit stages x 2) plus ~100 Jacobian/LU
  evaluations: about as many right-hand-side evaluations as LSODA's 419. Each mole_jax
  step executes ~510 XLA thunks on 11 numbers (stage loop, chord loops, LU and triangular
  solves, error norm, PID and jump clipping, dense output, saving): ~45-60 us per step,
  ~7 us per evaluation against scipy's ~25 us (Python overhead). So the ratio is ~3x, and
  20x would need ~6x fewer thunks per chord iteration (a fused, problem-specific step;
  diffrax's generic step cannot be trimmed from outside). The 49 steps are where the
  physics needs them (10 in the start transient; 18 and 19 after the two plan segment
  changes, which excite the -5.8e4 1/s rotational mode; 2-3 long steps in between); 14 of
  them regrow the step from the ~1e-11 s step that crosses each jump (see above), and a
  larger PID `factormax` removes some of them (49 -> 40 steps at factormax 1e5, measured,
  errors unchanged) but was not adopted: ~15%, and a riskier default for other runs.
- **Batch: the vmapped linear algebra and the whole-carry selects, on one core.** Per
  member-step the cost falls from ~45 us (batch 1) to ~8 us (batch >= 256) and then stays
  flat (1,900 runs/s from 256 to 4,096). At batch 1024, the batched `lu` and
  `triangular_solve` custom calls are 43% of the profiled time: the trace shows two `lu`
  per step (diffrax's Runge-Kutta step calls `root_finder.init` before its stage loop
  and again at the first stage) and ~12 triangular solves per step; `vmap` of the while
  loops turns every branch into selects over the whole carry (~1,260 thunks per step).
  The process uses 1.2 of the 2 cores (`getrusage`); sharding the batch over two CPU
  devices (`shard_map`, `pmap`) fails inside lineax (`pytree does not match
  out_structure`). An explicit-inverse linear solver (batched `inv`, fused mat-vec) is
  slower (1,530 against 1,840 runs/s at batch 1024).
- **Gradient (met with forward mode).** Reverse mode through `RecursiveCheckpointAdjoint`
  costs 3.3-3.5x a forward run in our runs (it recomputes the steps from checkpoints and
  differentiates the chord iterations); forward mode (`ForwardMode`, 9 tangents through
  every step) 1.4-1.9x. For a handful of parameters, use `ForwardMode` + `jax.jacfwd`.
- **Compile.** ~4-5 s for one structure on an idle core; 8-17 s while other developers
  compile on this machine (vmapped and gradient structures compile separately).
"""


def _ms(seconds) -> str:
    return "-" if seconds is None else f"{seconds * 1e3:.2f}"


def _e(x) -> str:
    return "-" if x is None else f"{x:.1e}"


def _status(key: str, value) -> str:
    if value is None:
        return "not measured"
    _, op, target = TARGETS[key]
    met = {">=": value >= target, "<=": value <= target, "<": value < target}[op]
    if met:
        return "**met**"
    factor = target / value if op == ">=" else value / target
    return f"missed by {factor:.1f}x"


def render(results: dict, calibration: dict | None = None) -> str:
    """The markdown report."""
    m = results["machine"]
    lines = ["# mole_jax benchmarks", ""]
    if results.get("quick"):
        lines += ["> **Quick mode** (smoke test): small sizes, few repeats. Not for quoting.", ""]
    lines += [
        "Generated by `python benchmarks/run_all.py` from `benchmarks/results/results.json`."
        " Every figure is a median of repeated runs after a warm-up (`block_until_ready`);"
        " every ratio is measured in the same process. The machine is shared with other"
        " developers: load average "
        f"{m['load_average_start'][0]:.1f} at the start, "
        f"{m.get('load_average_end', [float('nan')])[0]:.1f} at the end, on "
        f"{m['cores']} cores. Expect 20-50% noise; min and max are in the JSON.",
        "",
        "## Machine",
        "",
        "| | |",
        "|---|---|",
        f"| CPU | {m['cpu']} ({m['cores']} cores) |",
        f"| platform | {m['platform']} |",
        f"| python | {m['python']} |",
        f"| jax / diffrax / equinox | {m['jax']} / {m['diffrax']} / {m['equinox']} |",
        f"| numpy / scipy | {m['numpy']} / {m['scipy']} |",
        f"| mole_jax | {m['mole_jax']} (JAX backend: {m['jax_backend']}) |",
        f"| total benchmark wall time | {results.get('wall_s', 0):.0f} s |",
        "",
    ]
    ref = results.get("reference", {})
    lines += [
        "## Accuracy target",
        "",
        f"Largest position error over the 121 saved times, `max |r - r_ref|` <= "
        f"{results['target_m']:g} m, against a tight reference: {ref.get('method', '')}.",
    ]
    if "vs_lsoda_1e-11_m" in ref:
        lines.append(
            f"The reference agrees with LSODA at rtol 1e-11 to {ref['vs_lsoda_1e-11_m']:.1e} m."
        )
    if "vs_shared_reference_rel" in ref:
        rel = ref["vs_shared_reference_rel"]
        lines.append(
            "Against the project's shared reference (`shared/reference/table2_track.csv`), "
            "max |diff| / range: "
            + ", ".join(f"{k} {v:.1e}" for k, v in rel.items())
            + " (velocities are sampled on the plan's jumps there)."
        )
    lines += [
        "Each method's tolerance is the loosest on a half-decade grid (atol = 1e-3 rtol)"
        " whose error, and the next tighter one's, meet the target.",
        "",
    ]
    summary = []
    single = results.get("single")
    if single:
        lines += _single(single)
        summary.append(("single", single.get("speedup")))
    batch = results.get("batch")
    if batch:
        lines += _batch(batch)
        summary.append(("batch", batch.get("speedup")))
    grad = results.get("gradient")
    if grad:
        lines += _gradient(grad)
        summary.append(("gradient", grad.get("ratio")))
    start = results.get("startup")
    if start:
        lines += _startup(start)
        summary.append(("compile", start.get("first_call", {}).get("compile_s")))
    f32 = results.get("float32")
    if f32:
        lines += _float32(f32)
    if calibration:
        lines += _calibration(calibration)
    table = ["## Targets", "", "| target | measured | status |", "|---|---|---|"]
    for key, value in summary:
        desc, op, target = TARGETS[key]
        shown = (
            "-" if value is None else (f"{value:.1f}x" if key != "compile" else f"{value:.1f} s")
        )
        if key == "gradient" and value is not None:
            shown = f"{value:.2f}x"
        table.append(f"| {desc} {op} {target:g} | {shown} | {_status(key, value)} |")
    lines[lines.index("## Accuracy target") : lines.index("## Accuracy target")] = [
        *table,
        "",
    ]
    lines += ["", CHANGES, "", LIMITS]
    return "\n".join(lines) + "\n"


def _single(s: dict) -> list[str]:
    out = [
        "## 1. One Table 2 tracking run (5,003 s simulated, 121 saved times)",
        "",
        "| method | tolerance | error, m | steps / f-evals | median, ms | vs mole_jax |",
        "|---|---|---|---|---|---|",
    ]
    best = s.get("best_mole_jax")
    t_jax = s["methods"][best]["timing"]["median_s"] if best else None
    for name, e in s["methods"].items():
        t = e.get("timing", {}).get("median_s")
        ratio = f"{t / t_jax:.1f}x slower" if (t and t_jax and name != best) else ""
        if name == best:
            ratio = "**fastest mole_jax**"
        if e["kind"] == "scipy":
            label = f"scipy `solve_ivp` {name.removeprefix('scipy_')} (analytic Jacobian)"
            work = f"{e.get('nfev', '-')} f, {e.get('njev', '-')} J, {e.get('nlu', '-')} LU"
            tol = f"rtol {e['rtol']:g}" if e["rtol"] else "none met"
        elif e["kind"] == "numpy":
            label = f"NumPy fixed step: {e['scheme']}"
            work = f"{e.get('steps', '-')} steps"
            tol = f"dt {e['dt_s']:g} s" if e.get("dt_s") else "none met"
        else:
            label = f"mole_jax `{e['solver']}` (jit)"
            work = f"{e.get('num_steps', '-')} steps ({e.get('num_rejected', '-')} rejected)"
            tol = f"rtol {e['rtol']:g}" if e["rtol"] else "none met"
        out.append(f"| {label} | {tol} | {_e(e.get('error_m'))} | {work} | {_ms(t)} | {ratio} |")
        if "timing_fd_jacobian" in e:
            t_fd = e["timing_fd_jacobian"]["median_s"]
            out.append(f"| ... same, finite-difference Jacobian | | | | {_ms(t_fd)} | |")
    d = s.get("mole_jax_defaults")
    if d:
        out.append(
            f"| mole_jax project defaults ({d['solver']}, rtol {d['rtol']:g}, atol {d['atol']:g},"
            f" {d['n_save']} saved times) | | | {d['num_steps']} steps |"
            f" {_ms(d['timing']['median_s'])} | |"
        )
    fs = s["methods"].get("numpy_fixed_step", {})
    if fs:
        out += [
            "",
            f"An explicit fixed-step method would be limited by stability, not accuracy: RK4"
            f" needs dt < {fs['explicit_rk4_stable_dt_s']:.1e} s against the -5.8e4 1/s"
            f" eigenvalue, {fs['explicit_rk4_steps_needed']:.1e} steps (not run).",
        ]
    if s.get("speedup"):
        out += [
            "",
            f"**Single-run speed-up of {s['best_mole_jax']} over the best scipy method "
            f"({s['best_scipy']}): {s['speedup']:.1f}x.**",
        ]
    out.append("")
    for name, e in s["methods"].items():
        if "search" in e:
            unit = "dt" if e["kind"] == "numpy" else "rtol"
            pts = ", ".join(f"{t:g}: {_e(err)}" for t, err in e["search"])
            out.append(f"- tolerance search {name} ({unit}: error m): {pts}")
    out.append("")
    return out


def _batch(b: dict) -> list[str]:
    out = [
        f"## 2. Batched sweep throughput ({b['varied']}; `eqx.filter_vmap` of"
        f" `mole_jax.solve`, {b['solver']} rtol {b['rtol']:g})",
        "",
        "| batch | first call (compile + run), s | median per call, ms | runs/s |"
        " steps (max member) | vs scipy serial |",
        "|---|---|---|---|---|---|",
    ]
    s = b["scipy"]
    for r in b["mole_jax"]:
        out.append(
            f"| {r['batch']} | {r['first_call_s']:.1f} | {_ms(r['timing']['median_s'])} |"
            f" {r['runs_per_s']:.0f} | {r['max_steps_member']} |"
            f" {r['runs_per_s'] / s['runs_per_s']:.1f}x |"
        )
    out += [
        f"| scipy {s['method']} serial loop (rtol {s['rtol']:g}, {s['runs']} runs) | | |"
        f" {s['runs_per_s']:.0f} | | 1x |",
        "",
    ]
    if "member_errors_m" in b:
        errs = ", ".join(f"{k}: {v:.1e} m" for k, v in b["member_errors_m"].items())
        out += [f"Accuracy of the extreme members against their own tight scipy runs: {errs}.", ""]
    out += [
        f"**Best batched throughput: {b['speedup']:.1f}x the serial scipy loop "
        f"(batch {b['best_batch']}).**",
        "",
    ]
    return out


def _gradient(g: dict) -> list[str]:
    out = [
        f"## 3. Gradient of a calibration loss ({g['loss']}; w.r.t. {g['parameters']};"
        f" {g['solver']} rtol {g['rtol']:g})",
        "",
        "| adjoint | forward, ms | gradient, ms | ratio | peak memory fwd / grad (XLA) |"
        " compile fwd / grad, s |",
        "|---|---|---|---|---|---|",
    ]
    for name, e in g["adjoints"].items():
        mem = (
            f"{e.get('forward_peak_bytes', 0) / 1024:.0f} KiB /"
            f" {e.get('gradient_peak_bytes', 0) / 1024:.0f} KiB"
        )
        out.append(
            f"| {name} | {_ms(e['forward']['median_s'])} | {_ms(e['gradient']['median_s'])} |"
            f" {e['ratio']:.2f} | {mem} | {e['forward_compile_s']:.1f} /"
            f" {e['gradient_compile_s']:.1f} |"
        )
    if "check_dloss_dkp_axial" in g:
        c = g["check_dloss_dkp_axial"]
        out += [
            "",
            f"Check (rtol 1e-8): dL/dK_P,axial = {c['grad']:.6e} by reverse mode,"
            f" {c['central_difference']:.6e} by central difference.",
        ]
    out += ["", f"**Best ratio: {g['ratio']:.2f}x one forward run.**", ""]
    return out


def _startup(s: dict) -> list[str]:
    f = s.get("first_call", {})
    out = ["## 4. Start-up", ""]
    if "compile_s" in f:
        out += [
            "Fresh process, `load_run(None)` then `simulate` (defaults: rtol 1e-6,"
            f" {f['n_save']} saved times): import {f['import_s']:.1f} s, load_run"
            f" {f['load_run_s']:.1f} s, first call {f['first_call_s']:.1f} s, warm call"
            f" {f['warm_call_s'] * 1e3:.1f} ms, so **compile {f['compile_s']:.1f} s**.",
        ]
    if "cli_simulate" in s:
        c = s["cli_simulate"]
        out += [
            "",
            f"Cold `{c['command']}` (import, compile, run, outputs, CSV/JSON/PNG):"
            f" **{c['wall_s_median']:.1f} s** wall (median of {len(c['wall_s'])}).",
        ]
    out.append("")
    return out


def _float32(f: dict) -> list[str]:
    out = [
        "## 5. float64 against float32",
        "",
        "| dtype | rtol | ok | error, m | steps | median, ms |",
    ]
    out.append("|---|---|---|---|---|---|")
    for label in ("float64", "float32"):
        for r in f.get(label, {}).get("runs", []):
            out.append(
                f"| {label} | {r['rtol']:g} | {r['ok']} | {_e(r['error_m'])} |"
                f" {r['num_steps']} | {_ms(r['median_s'])} |"
            )
    if f.get("float32_meets_target"):
        out += ["", f"float32 meets the target at rtol {f['float32_rtol']:g}."]
    else:
        out += [
            "",
            "**float32 does not meet the target: the run fails.** Saving every step shows it"
            " stalls just after the plan's second segment change (t = 3618.009 s, 61 steps"
            " accepted and 2,939 rejected of 3,000): the fast rotational transient there needs"
            " steps of ~1e-5 s, but float32 time is quantised at ulp(3618 s) = 2.4e-4 s, so"
            " every step is a multiple of it, too long, and rejected, until max_steps. (It"
            " gets past the change at 1,000 s, where ulp = 6e-5 s.) float64 is needed for the"
            " time of a 5,000 s run with a -5.8e4 1/s mode.",
        ]
    out.append("")
    return out


def _calibration(c: dict) -> list[str]:
    rows = c.get("results", [])
    out = [
        "## Calibration fit (`benchmarks/bench_calibration.py`, results/calibration.json)",
        "",
        f"{c.get('benchmark', '')}",
        "",
        "| checkpoints | forward, s | compile, s | loss+grad step, s | Jacobian, s | fit, s |"
        " peak RSS, MB |",
        "|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        out.append(
            f"| {r.get('checkpoints')} | {r.get('forward_s', 0):.3f} | {r.get('compile_s', 0):.1f}"
            f" | {r.get('step_s', 0):.3f} | {r.get('jacobian_s', 0):.3f} |"
            f" {r.get('fit_s', 0):.1f} | {r.get('peak_rss_mb', 0):.0f} |"
        )
    out.append("")
    return out


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description="Render RESULTS.md from results JSON.")
    parser.add_argument("--results", type=pathlib.Path, default=HERE / "results" / "results.json")
    parser.add_argument(
        "--calibration", type=pathlib.Path, default=HERE / "results" / "calibration.json"
    )
    parser.add_argument("--out", type=pathlib.Path, default=HERE / "RESULTS.md")
    args = parser.parse_args(argv)
    results = json.loads(args.results.read_text())
    calibration = None
    if args.calibration.is_file():
        calibration = json.loads(args.calibration.read_text())
    args.out.write_text(render(results, calibration))
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
