"""Render ``results/results.json`` (and ``results/calibration_memory.json``) as
``RESULTS.md``, keeping the sections other scripts write there between
``<!-- name:begin -->`` and ``<!-- name:end -->`` markers.

``python benchmarks/report.py [--results results/results.json] [--out RESULTS.md]``

The targets (issue 5) are checked here, and every miss is printed with its factor; the
analysis of what limits each one is kept in ``LIMITS`` below, next to the numbers.
"""

import argparse
import json
import pathlib
import re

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
### Changed for speed

**1. A Rosenbrock solver (`mole_jax/_rosenbrock.py`), now the default.** The tracking
system is stiff and nearly linear, so instead of an ESDIRK's Newton (chord) iterations per
stage, one exact Jacobian per step (`jax.linearize`, pushed along 9 columns; `df/dt` from
the same linearisation) and one linear solve per stage. No iterations, no convergence
tests: a step is a fixed, short sequence of operations. The method matters:

| method (Table 2, rtol 1e-4) | steps | what limits it |
|---|---|---|
| ROS3 (order 3, L-stable) | 670 | order reduction (O(h^2) local error, see below) |
| Rodas3 (not shipped) | 10,168 at rtol 1e-6 | worse: O(h) in `vy`, ~0.25 s steps on the arc |
| Rodas4P (Steinebach 1995) | 61 | keeps order 3 on such problems |
| **Rodas4P2** (Steinebach 2020, default) | 52 | the same, with a better error estimate |
| Kvaerno3 (previous default) | 106 | - |

The PD loop is a stiff mode driven by the plan (a Prothero-Robinson problem): methods
without the extra order conditions lose order on it (`tests/test_rosenbrock.py` measures
it on `y' = lambda (y - sin t) + cos t`). At the default tolerance (rtol 1e-6): 214 steps
against Kvaerno3's 312.

**2. A 3x3 linear solve (`SecondOrderBlocks`).** The state is `(q, v, N, e)` with
`dq/dt = v` exactly, `dN/dt` independent of `N` and `e`, and nothing depending on the
quadratures `e` (work, dissipation); `tests/test_rosenbrock.py` checks this structure of
`Model`'s Jacobian for every driver, memory, projection and profile. Eliminating `q`, `N`
and `e` leaves one 3x3 system per stage, inverted explicitly (elementwise operations only,
no LAPACK call): equal to pivoted LU to 1e-12 of scale for `h` from 1e-7 s to 1e4 s.
Batched (1,024 members) it was 1,345 -> 1,863 runs/s over dense LU.

**3. Jumps without a bracket.** The plan's rate jumps at its segment changes. The solver
steps to the float below each jump `J` and restarts from the float above; the dynamics
take the plan's segments as `(start, end]` (`Plan.state(t, closed="right")`), so a stage
that rounds onto `J` still sees its own segment. This replaces the 16-ulp bracket, whose
~1e-11 s crossing step forced the step size to regrow from 1e-11 s twice per run: the
Rosenbrock method takes a 37 s step straight after the jump at 1,000 s (93 -> 52 steps at
rtol 1e-4). Kvaerno3 now takes 56 steps at 1e-2 (was 49 with the bracket): it rejects its
first step after each jump.

**4. Per-call overhead.** The plan's segment start points are computed once per solve
(`Plan.prepare`), not in a `lax.scan` inside every evaluation; `simulate` is a `jax.jit`
(no filtering) and fetches its two status flags in one transfer: ~0.3-0.5 ms less per call
at ~1 ms a run.
"""

#: What limits each target where it is missed: measured (profiles in README.md).
LIMITS = """\
### What limits the missed targets (measured, not guessed)

- **Single run: diffrax's loop on XLA:CPU, not the model.** The floor line under table 1
  runs the same solver on a linear ODE whose evaluations cost nothing: ~0.4-0.5 ms for
  41 steps, i.e. about 20x LSODA before any physics. Regressing time on steps for the model
  (rtol 1e-3 ... 1e-7, 68-493 steps, min of 30 runs) gives ~0.12 ms fixed and ~14 us per
  step (5 us of it the loop, the controller, saving and the 3x3 algebra; the rest six
  evaluations of the vector field and its linearisation, ~190 fused XLA kernels per step).
  At 52 steps that is ~1 ms; 20x LSODA needs ~0.5 ms, i.e. half the steps or half the
  kernels per step. The steps are where the physics needs them: 17 in the start-up
  transient (tolerance-limited by the tiny states at rest), ~28 on the arc (limited by the
  embedded estimate of `N_y`, ~80x pessimistic at 100 s steps: `benchmarks/README.md`),
  a few after each jump.
- **Batch: arithmetic per member-step, and the second core.** ~3 us per member and step
  from batch 256 on (six vector-field evaluations plus a 9-column linearisation of
  11 numbers); one XLA device uses ~1.2 of the 2 cores. One XLA host device per core
  (`--xla_force_host_platform_device_count=2`, members split with `shard_map`) gives
  1.5-1.7x more; the machine is shared, so the second core is not always free.
- **Gradient with the default solver.** A Rosenbrock step differentiates its own
  Jacobian, so a tangent through a step costs second derivatives of the vector field
  (9 parameters x 9 columns): forward mode is ~4x a (fast) forward run. Kvaerno3's chord
  iterations need no second derivatives: its forward-mode gradient is ~1.4x its own
  (slower) forward run, and in absolute time the two gradients are about equal.
- **Compile.** ~3.5-4.5 s for one structure on an idle core; 8-17 s while other
  developers compile on this machine (vmapped and gradient structures compile separately).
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
        if batch.get("speedup_devices"):
            summary.append(("batch", batch["speedup_devices"], "(one XLA device per core)"))
    grad = results.get("gradient")
    if grad:
        lines += _gradient(grad)
        summary.append(("gradient", grad.get("ratio"), f"({grad['solver']})"))
        if "kvaerno3" in grad:
            summary.append(("gradient", grad["kvaerno3"]["ratio"], "(kvaerno3)"))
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
    for key, value, *note in summary:
        desc, op, target = TARGETS[key]
        if note:
            desc = f"{desc} {note[0]}"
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
    floor = s.get("loop_floor")
    if floor and "timing" in floor:
        out += [
            "",
            f"Floor: the same solver, tolerance and saves on a linear 11-state ODE"
            f" (`y' = A y + b`, A the model's Jacobian; evaluations cost next to nothing):"
            f" {floor['num_steps']} steps in {_ms(floor['timing']['median_s'])} ms, against"
            f" {floor['model_num_steps']} steps in {_ms(floor['model_timing']['median_s'])} ms"
            " for the model. That much is diffrax's loop, the controller, saving and the"
            " solver's linear algebra on XLA:CPU.",
        ]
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
    dev = b.get("devices", {})
    for r in dev.get("rows", []):
        out.insert(
            -2,
            f"| {r['batch']} on {dev['devices']} XLA host devices (`shard_map`) |"
            f" {r['first_call_s']:.1f} | {_ms(r['timing']['median_s'])} |"
            f" {r['runs_per_s']:.0f} | {r['max_steps_member']} |"
            f" {r['runs_per_s'] / s['runs_per_s']:.1f}x |",
        )
    if "error" in dev:
        out += ["Multi-device run failed: " + dev["error"].splitlines()[-1], ""]
    if "member_errors_m" in b:
        errs = ", ".join(f"{k}: {v:.1e} m" for k, v in b["member_errors_m"].items())
        out += [f"Accuracy of the extreme members against their own tight scipy runs: {errs}.", ""]
    out += [
        f"**Best batched throughput: {b['speedup']:.1f}x the serial scipy loop "
        f"(batch {b['best_batch']}, one device)"
        + (
            f"; {b['speedup_devices']:.1f}x on one XLA host device per core"
            f" (batch {b['best_devices_batch']}).**"
            if b.get("speedup_devices")
            else ".**"
        ),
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
    blocks = [(g["solver"], g["adjoints"])]
    if "kvaerno3" in g:
        blocks.append((f"kvaerno3 rtol {g['kvaerno3']['rtol']:g}", g["kvaerno3"]["adjoints"]))
    for solver, adjoints in blocks:
        for name, e in adjoints.items():
            mem = (
                f"{e.get('forward_peak_bytes', 0) / 1024:.0f} KiB /"
                f" {e.get('gradient_peak_bytes', 0) / 1024:.0f} KiB"
            )
            out.append(
                f"| {solver}: {name} | {_ms(e['forward']['median_s'])} |"
                f" {_ms(e['gradient']['median_s'])} |"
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
    out += ["", f"**Best ratio ({g['solver']}): {g['ratio']:.2f}x one forward run.**"]
    if "kvaerno3" in g:
        out += [
            f"Kvaerno3: {g['kvaerno3']['ratio']:.2f}x its own forward run. The fastest gradient"
            f" costs {g['fastest_gradient_vs_fastest_forward']:.2f}x the fastest forward run.",
        ]
    out.append("")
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
        "## Calibration gradient memory (`benchmarks/calibration_memory.py`, "
        "results/calibration_memory.json)",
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
        "--calibration", type=pathlib.Path, default=HERE / "results" / "calibration_memory.json"
    )
    parser.add_argument("--out", type=pathlib.Path, default=HERE / "RESULTS.md")
    args = parser.parse_args(argv)
    results = json.loads(args.results.read_text())
    calibration = None
    if args.calibration.is_file():
        calibration = json.loads(args.calibration.read_text())
    kept = ""
    if args.out.is_file():
        blocks = re.findall(r"<!-- (\w+):begin -->.*?<!-- \1:end -->", args.out.read_text(), re.S)
        text = args.out.read_text()
        kept = "".join(
            "\n" + re.search(rf"<!-- {b}:begin -->.*?<!-- {b}:end -->", text, re.S)[0] + "\n"
            for b in blocks
        )
    args.out.write_text(render(results, calibration) + kept)
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
