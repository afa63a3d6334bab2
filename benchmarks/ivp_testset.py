"""Work-precision of the Rosenbrock solvers on the Test Set for IVP Solvers.

``python benchmarks/ivp_testset.py [--quick] [--out benchmarks/results/ivp_testset.json]``

HIRES, ROBER, VDPOL (epsilon 1e-6), OREGO and E5 (`mole_jax.testset`: the test set's
problems and reference solutions) at several tolerances (atol = the problem's
``atol_ratio`` * rtol), with mole_jax's ``Rodas4P2``, ``Rodas4P``, ``Ros3`` (``DenseLU()``:
stage solves by products with ``W^-1``, refined once; ``Rodas4P2`` also with
``DenseLU(inverse=False)``, triangular solves, and with ``DenseLU(refine=0)``, the plain
LU solve from before the E5 fix, to show what the refinement buys and what each costs),
diffrax's ``Kvaerno3``/``Kvaerno5`` and scipy's ``Radau``/``BDF`` (analytic Jacobian).
For each: correct digits against the reference (`mole_jax.testset.correct_digits`),
median wall time after a warm-up call (compilation excluded; ``block_until_ready``; the
methods take turns, round by round), steps and status. Also the orders with constant
steps (end value and dense output) on HIRES' transient, and what each `DenseLU` variant
(refined or not, ``W^-1`` or triangular solves) costs Rodas4P2 at rtol 1e-6.

Writes the JSON and replaces the block between ``<!-- ivp_testset:begin -->`` and
``<!-- ivp_testset:end -->`` in ``benchmarks/RESULTS.md`` (appended if absent); nothing
else of that file is touched. ``--quick``: two tolerances, one repeat, written to
``results/ivp_testset_quick.json``, no RESULTS.md.
"""

import argparse
import json
import os
import pathlib
import platform
import statistics
import sys
import time

import diffrax
import jax
import jax.numpy as jnp
import numpy as np
import scipy
import scipy.integrate

import mole_jax as mj
from mole_jax import testset

HERE = pathlib.Path(__file__).resolve().parent
BEGIN, END = "<!-- ivp_testset:begin -->", "<!-- ivp_testset:end -->"
MAX_STEPS = 100_000
#: Initial step for every diffrax solver (diffrax's automatic choice makes Kvaerno5 reject
#: every step on VDPOL). Small against every problem's first transient.
DT0 = 1e-6

DIFFRAX = {
    "rodas4p2": lambda: mj.Rodas4P2(mj.DenseLU()),
    "rodas4p": lambda: mj.Rodas4P(mj.DenseLU()),
    "ros3": lambda: mj.Ros3(mj.DenseLU()),
    "rodas4p2 (LU solves)": lambda: mj.Rodas4P2(mj.DenseLU(inverse=False)),
    "rodas4p2 (refine=0)": lambda: mj.Rodas4P2(mj.DenseLU(refine=0)),
    "kvaerno3": diffrax.Kvaerno3,
    "kvaerno5": diffrax.Kvaerno5,
}
SCIPY = ("Radau", "BDF")


def interleaved_times(fns: dict, repeats: int) -> dict:
    """Median, min and max wall time of each ``fns[name]()`` over ``repeats`` rounds, the
    methods taking turns within each round, so that a change in the machine's load hits
    them alike. Each is called once before (compilation, first-call overheads)."""
    for fn in fns.values():
        fn()
    times = {name: [] for name in fns}
    for _ in range(repeats):
        for name, fn in fns.items():
            start = time.perf_counter()
            fn()
            times[name].append(time.perf_counter() - start)
    return {n: (statistics.median(t), min(t), max(t)) for n, t in times.items()}


def diffrax_runner(problem, solver):
    term = diffrax.ODETerm(problem.vector_field)

    @jax.jit
    def run(y0, rtol):
        controller = diffrax.PIDController(rtol=rtol, atol=problem.atol_ratio * rtol)
        sol = diffrax.diffeqsolve(
            term, solver, problem.t0, problem.t1, DT0, y0, stepsize_controller=controller,
            max_steps=MAX_STEPS, throw=False,
        )  # fmt: skip
        return (
            sol.ys[-1],
            sol.stats["num_accepted_steps"],
            sol.stats["num_rejected_steps"],
            (sol.result == diffrax.RESULTS.successful),
        )

    def call(rtol):
        out = run(jnp.asarray(problem.y0), jnp.asarray(rtol))
        jax.block_until_ready(out)
        y, acc, rej, ok = out
        return np.asarray(y), int(acc), int(rej), bool(ok)

    return call


def scipy_runner(problem, method):
    def call(rtol):
        sol = scipy.integrate.solve_ivp(
            problem.rhs, (problem.t0, problem.t1), problem.y0, method=method,
            jac=problem.jacobian, rtol=rtol, atol=problem.atol_ratio * rtol,
        )  # fmt: skip
        return sol.y[:, -1], len(sol.t) - 1, None, bool(sol.success)

    return call


def work_precision(problems, rtols, repeats):
    rows = []
    for p in problems:
        runners = {name: diffrax_runner(p, make()) for name, make in DIFFRAX.items()}
        runners.update({f"scipy {m}": scipy_runner(p, m) for m in SCIPY})
        for rtol in rtols:
            results = {name: call(rtol) for name, call in runners.items()}
            timing = interleaved_times(
                {n: (lambda c=c, r=rtol: c(r)) for n, c in runners.items()}, repeats
            )
            for name, (y, acc, rej, ok) in results.items():
                med, lo, hi = timing[name]
                row = dict(
                    problem=p.name, method=name, rtol=rtol, atol=p.atol_ratio * rtol,
                    digits=testset.correct_digits(y, p), successful=ok,
                    accepted_steps=acc, rejected_steps=rej, median_s=med, min_s=lo, max_s=hi,
                    y=[float(v) for v in y],
                )  # fmt: skip
                if p.name == "E5":
                    row["invariant"] = float(y[1] - y[2] - y[3])
                rows.append(row)
                print(f"  {p.name:5s} {name:20s} rtol {rtol:.0e}: {row['digits']:6.2f} digits "
                      f"{med * 1e3:9.2f} ms {acc:6d} steps ok={ok}", flush=True)  # fmt: skip
    return rows


def orders(quick):
    """Constant steps on HIRES, t in [0, 5]: end-value order (against scipy Radau at rtol
    1e-13) and Rodas4P2's dense-output order at mid-step times."""
    p = testset.HIRES
    t1 = 5.0
    # Below ~50 steps the errors of the 4th-order methods still fall faster than h^4 (the
    # transient is resolved only from there on).
    ns = [50, 100, 200] if quick else [50, 100, 200, 400]
    mids = {n: (np.arange(n) + 0.5) * t1 / n for n in ns}
    grid = np.unique(np.concatenate([*mids.values(), [t1]]))
    ref = scipy.integrate.solve_ivp(
        p.rhs, (0.0, t1), p.y0, method="Radau", jac=p.jacobian, rtol=1e-13, atol=1e-17,
        t_eval=grid,
    )  # fmt: skip
    out = {}
    for name in ("rodas4p2", "rodas4p", "ros3"):
        errors, dense = [], []
        for n in ns:
            sol = diffrax.diffeqsolve(
                diffrax.ODETerm(p.vector_field), DIFFRAX[name](), 0.0, t1, t1 / n,
                jnp.asarray(p.y0), saveat=diffrax.SaveAt(ts=jnp.asarray([*mids[n], t1])),
                max_steps=n + 1,
            )  # fmt: skip
            ys = np.asarray(sol.ys)
            exact = ref.y[:, np.searchsorted(grid, [*mids[n], t1])].T
            errors.append(float(np.max(np.abs(ys[-1] - exact[-1]))))
            dense.append(float(np.max(np.abs(ys[:-1] - exact[:-1]))))
        h = t1 / np.array(ns)
        out[name] = dict(
            steps=ns, end_errors=errors, dense_errors=dense,
            end_order=float(np.polyfit(np.log(h), np.log(errors), 1)[0]),
            dense_order=float(np.polyfit(np.log(h), np.log(dense), 1)[0]),
        )  # fmt: skip
        print(f"  {name}: end order {out[name]['end_order']:.2f}, "
              f"dense order {out[name]['dense_order']:.2f}", flush=True)  # fmt: skip
    return out


#: The stage-solve variants of `solve_costs`, on Rodas4P2.
SOLVES = {
    "W^-1, refined (default)": lambda: mj.DenseLU(),
    "LU solves, refined": lambda: mj.DenseLU(inverse=False),
    "LU solves, unrefined (before the E5 fix)": lambda: mj.DenseLU(refine=0),
    "W^-1, unrefined": lambda: mj.DenseLU(refine=0, inverse=True),
}


def solve_costs(rtol, repeats):
    """Rodas4P2 at one tolerance with each `DenseLU` variant: what the refinement and the
    explicit inverse cost or save, more rounds than the table (the differences are ~2x)."""
    out = {}
    for p in testset.PROBLEMS.values():
        runners = {name: diffrax_runner(p, mj.Rodas4P2(make())) for name, make in SOLVES.items()}
        digits = {name: testset.correct_digits(call(rtol)[0], p) for name, call in runners.items()}
        timing = interleaved_times({n: (lambda c=c: c(rtol)) for n, c in runners.items()}, repeats)
        out[p.name] = {
            name: dict(digits=digits[name], median_s=med, min_s=lo, max_s=hi)
            for name, (med, lo, hi) in timing.items()
        }
        print(f"  {p.name}: " + ", ".join(f"{n} {v['median_s'] * 1e3:.2f} ms"
                                         for n, v in out[p.name].items()), flush=True)  # fmt: skip
    return out


def machine():
    return dict(
        platform=platform.platform(), processor=platform.processor() or platform.machine(),
        cpu_count=os.cpu_count(), python=platform.python_version(), jax=jax.__version__,
        diffrax=diffrax.__version__, scipy=scipy.__version__,
        load_average_start=list(os.getloadavg()),
        date=time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime()),
    )  # fmt: skip


# --------------------------------------------------------------------------------------
# RESULTS.md section
# --------------------------------------------------------------------------------------


def _cell(row):
    if not row["successful"]:
        return "failed"
    d = row["digits"]
    return f"{d:.1f} / {row['median_s'] * 1e3:.3g} / {row['accepted_steps']}"


def render(results) -> str:
    m = results["machine"]
    rows = results["work_precision"]
    rtols = results["rtols"]
    lines = [
        BEGIN,
        "## Test Set for IVP Solvers: work-precision (`benchmarks/ivp_testset.py`, "
        "results/ivp_testset.json)",
        "",
        f"Measured {m['date']} on this machine ({m['cpu_count']} CPU cores, {m['processor']}, "
        f"shared: load average {m['load_average_start'][0]:.1f} at the start, "
        f"{m['load_average_end'][0]:.1f} at the end, so medians vary by up to 2x between "
        f"runs; the digits and steps are reproducible; jax {m['jax']}, "
        f"diffrax {m['diffrax']}, scipy {m['scipy']}). Problems, end times and reference "
        "solutions from the Test Set for IVP Solvers (Mazzia & Magherini, Bari; "
        "`mole_jax.testset`); atol = the problem's `atol_ratio` x rtol (HIRES 1e-4, ROBER "
        "1e-14, VDPOL and OREGO 1, E5 1e-20). Each cell: correct digits (min over "
        "components of -log10 |rel. error|; E5's y1 ~ 1e-290 and y4 = 0 measured in absolute "
        "terms against 1e-30) / median wall time in ms after a warm-up call (compilation "
        f"excluded, `block_until_ready`, {results['repeats']} rounds in which the methods take "
        "turns) / accepted steps "
        "(scipy: steps). mole_jax solvers use `DenseLU()` (stage solves by `W^-1`, refined "
        "once); `rodas4p2 (LU solves)` is `DenseLU(inverse=False)` (triangular solves, "
        "refined once), `rodas4p2 (refine=0)` the plain LU solve from before the E5 fix. "
        "diffrax solvers start at dt0 = 1e-6 "
        f"with `PIDController` defaults; max_steps = {MAX_STEPS:,}. scipy with the analytic "
        'Jacobian. "failed": not successful (max_steps, or scipy\'s status).',
        "",
    ]
    for problem in testset.PROBLEMS:
        sub = [r for r in rows if r["problem"] == problem]
        if not sub:
            continue
        lines += [f"**{problem}** ({testset.PROBLEMS[problem].description})", ""]
        lines.append("| method | " + " | ".join(f"rtol {r:.0e}" for r in rtols) + " |")
        lines.append("|---|" + "---|" * len(rtols))
        for method in dict.fromkeys(r["method"] for r in sub):
            cells = []
            for rtol in rtols:
                match = [r for r in sub if r["method"] == method and r["rtol"] == rtol]
                cells.append(_cell(match[0]) if match else "")
            lines.append(f"| {method} | " + " | ".join(cells) + " |")
        if problem == "E5":
            lines += ["", "E5, final y2 - y3 - y4 (conserved, exactly 0 in the ODE):", ""]
            lines.append("| method | " + " | ".join(f"rtol {r:.0e}" for r in rtols) + " |")
            lines.append("|---|" + "---|" * len(rtols))
            for method in dict.fromkeys(r["method"] for r in sub):
                cells = []
                for rtol in rtols:
                    match = [r for r in sub if r["method"] == method and r["rtol"] == rtol]
                    cells.append(f"{match[0]['invariant']:.1e}" if match else "")
                lines.append(f"| {method} | " + " | ".join(cells) + " |")
        lines.append("")
    o = results["orders"]
    lines += [
        "**Orders with constant steps** (HIRES, t in [0, 5] (its fast transient), "
        f"{o['rodas4p2']['steps'][0]}-{o['rodas4p2']['steps'][-1]} steps, against scipy "
        "Radau at rtol 1e-13; slope of log error against log h):",
        "",
        "| method | end value | dense output (mid-step) |",
        "|---|---|---|",
    ]
    for name, v in o.items():
        lines.append(f"| {name} | {v['end_order']:.2f} | {v['dense_order']:.2f} |")
    sv = results["solves"]
    names = list(next(iter(sv.values())))
    lines += [
        "",
        f"**What the stage solves cost** (Rodas4P2, rtol {results['solves_rtol']:.0e}, "
        f"median / min ms of {results['solves_repeats']} rounds in which the variants take "
        "turns, the minimum being the steadier figure on a shared machine; correct digits in "
        "brackets):",
        "",
        "| problem | " + " | ".join(names) + " |",
        "|---|" + "---|" * len(names),
    ]
    for problem, v in sv.items():
        cells = [
            f"{v[n]['median_s'] * 1e3:.3g} / {v[n]['min_s'] * 1e3:.3g} ({v[n]['digits']:.1f})"
            for n in names
        ]
        lines.append(f"| {problem} | " + " | ".join(cells) + " |")
    lines += ["", f"Benchmark wall time: {results['wall_s']:.0f} s.", END]
    return "\n".join(lines) + "\n"


def write_section(path: pathlib.Path, text: str):
    old = path.read_text() if path.exists() else ""
    if BEGIN in old and END in old:
        head, rest = old.split(BEGIN, 1)
        tail = rest.split(END, 1)[1].lstrip("\n")
        new = head + text + tail
    else:
        new = old.rstrip("\n") + "\n\n" + text
    path.write_text(new)


def main(argv=None) -> int:
    mj.setup()  # the compilation cache and CPU devices, as the command line has them
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--quick", action="store_true", help="small and fast; no RESULTS.md")
    parser.add_argument("--out", type=pathlib.Path, default=None,
                        help="default results/ivp_testset.json (--quick: _quick.json)")  # fmt: skip
    parser.add_argument("--results-md", type=pathlib.Path, default=HERE / "RESULTS.md")
    args = parser.parse_args(argv)
    if args.out is None:
        args.out = HERE / "results" / f"ivp_testset{'_quick' if args.quick else ''}.json"
    start = time.perf_counter()
    rtols = [1e-4, 1e-6] if args.quick else [1e-4, 1e-6, 1e-8]
    repeats = 1 if args.quick else 7
    results = dict(quick=args.quick, machine=machine(), rtols=rtols, repeats=repeats)
    print("work-precision ...", flush=True)
    results["work_precision"] = work_precision(testset.PROBLEMS.values(), rtols, repeats)
    print("orders ...", flush=True)
    results["orders"] = orders(args.quick)
    print("stage solves ...", flush=True)
    results["solves_rtol"] = 1e-6
    results["solves_repeats"] = 5 if args.quick else 21
    results["solves"] = solve_costs(results["solves_rtol"], results["solves_repeats"])
    results["machine"]["load_average_end"] = list(os.getloadavg())
    results["wall_s"] = time.perf_counter() - start
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(results, indent=2, default=float) + "\n")
    if not args.quick:
        write_section(args.results_md, render(results))
    print(f"wrote {args.out} ({results['wall_s']:.0f} s)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
