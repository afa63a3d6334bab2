"""A sweep over the extremes of the parameters against a benign sweep of the same size,
side by side in one process (docs/reliability.md, "Extreme parameters").

The extremes: every combination (a grid) of ``soil.k1`` 1e-3, 10 (the default), 1e6 N/m;
``damping.cx`` (and so ``damping.cy``) 1e-3, 10, 1e4 kg/s; the PD gains (``control.kp``
and ``control.kd``, all three axes) times 1e-3, 1, 1e3; ``plan.speed`` 1e-4, 2e-3 (the
default), 0.1 m/s: 3^4 = 81 members with ``--levels 3``, the 16 corners with
``--levels 2``. The benign sweep has as many members, each key within a factor of two of
its default. Both run the short plan of ``tests/test_sweep.py`` (kickoff 1 m, total
depth 4 m), the default solver and step budget (``solver.max_steps`` 16,384), one
compiled program (the same structure and chunk shape), so the wall times compare runs,
not compilations.

Reported: each member's status and solver steps; every member finished (no hang) within
the step budget, as success or with a status naming the failure; the wall time of each
sweep's run and their ratio; how much of the extremes' time the slowest chunk's loop
accounts for (the lockstep efficiency). Writes ``results/extremes.json`` and its section
of ``RESULTS.md`` (between ``<!-- extremes:begin/end -->``)::

    python benchmarks/extremes.py              # 81 members each, a few minutes on 2 cores
    python benchmarks/extremes.py --levels 2   # the 16 corners
"""

import argparse
import collections
import itertools
import json
import pathlib
import re
import textwrap
import time

import numpy as np

import mole_jax as mj
from mole_jax._config import BY_NAME

HERE = pathlib.Path(__file__).resolve().parent
BASE = {"plan": {"kickoff_depth": 1.0, "total_depth": 4.0}}
KP = BY_NAME["control.kp"].default
KD = BY_NAME["control.kd"].default
K1 = BY_NAME["soil.k1"].default
CX = BY_NAME["damping.cx"].default
SPEED = BY_NAME["plan.speed"].default
#: Per key: its extremes and the default between them (``--levels 3``).
EXTREMES = {
    "soil.k1": [1e-3, K1, 1e6],
    "damping.cx": [1e-3, CX, 1e4],
    "gain": [1e-3, 1.0, 1e3],
    "plan.speed": [1e-4, SPEED, 0.1],
}
BENIGN = {
    "soil.k1": [K1 / 2, K1, 2 * K1],
    "damping.cx": [CX / 2, CX, 2 * CX],
    "gain": [0.5, 1.0, 2.0],
    "plan.speed": [SPEED / 2, SPEED, 2 * SPEED],
}


def members(levels: dict, n: int) -> tuple[dict, list[tuple]]:
    """The zip axes of the grid of ``levels`` (``n`` per key: the ends, and the middle
    where ``n`` is 3), the gains as a factor on both gain lists; and the grid's points."""
    picked = {k: (v if n == 3 else [v[0], v[-1]]) for k, v in levels.items()}
    points = list(itertools.product(*picked.values()))
    axes = {
        "soil.k1": [p[0] for p in points],
        "damping.cx": [p[1] for p in points],
        "control.kp": [[g * p[2] for g in KP] for p in points],
        "control.kd": [[g * p[2] for g in KD] for p in points],
        "plan.speed": [p[3] for p in points],
    }
    return axes, points


def run(axes: dict, num_save: int, chunk_size: int | None) -> dict:
    sw = mj.sweep(BASE, axes, mode="zip", num_save=num_save, chunk_size=chunk_size,
                  progress=False)  # fmt: skip
    timing = json.loads(sw.attrs["timing"])
    chunk = json.loads(sw.attrs["memory"])["chunk_size"]
    status = [str(s) for s in np.ravel(sw["status"].values)]
    steps = np.ravel(sw["num_steps"].values).astype(int)
    return {
        "status": status,
        "num_steps": steps.tolist(),
        "duration_s": np.ravel(sw["duration"].values).tolist(),
        "run_s": timing["run_s"],
        "compile_s": timing.get("compile_s"),
        "lockstep_efficiency": sw.attrs.get("lockstep_efficiency"),
        # The slowest member of each chunk: what its loop cost (lockstep).
        "loop_steps": [int(steps[i : i + chunk].max()) for i in range(0, len(steps), chunk)],
    }


def _kind(status: str) -> str:
    """A status without its numbers: ``ok`` or the failure's name."""
    return re.sub(r" \(.*\)$", "", status)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--levels", type=int, choices=(2, 3), default=3)
    p.add_argument("--num-save", type=int, default=51)
    p.add_argument("--chunk-size", type=int, default=None, help="default: the sweep's")
    p.add_argument("--out", type=pathlib.Path, default=HERE / "results" / "extremes.json")
    p.add_argument("--results-md", type=pathlib.Path, default=HERE / "RESULTS.md")
    p.add_argument("--render", action="store_true",
                   help="only write RESULTS.md's section from the --out JSON")  # fmt: skip
    args = p.parse_args(argv)
    if args.render:
        _write_section(args.results_md, json.loads(args.out.read_text()))
        return 0
    mj.setup()  # the compilation cache, CPU devices and error mode, as the command line has them
    max_steps = BY_NAME["solver.max_steps"].default
    ex_axes, points = members(EXTREMES, args.levels)
    bn_axes, _ = members(BENIGN, args.levels)
    start = time.perf_counter()
    # The benign sweep first: it compiles the program both use (same shapes).
    benign = run(bn_axes, args.num_save, args.chunk_size)
    extreme = run(ex_axes, args.num_save, args.chunk_size)
    # And the benign again, warm, to time it as the extremes are timed.
    benign = run(bn_axes, args.num_save, args.chunk_size)
    wall = time.perf_counter() - start
    ratio = extreme["run_s"] / benign["run_s"]
    kinds = collections.Counter(_kind(s) for s in extreme["status"])
    over = [i for i, k in enumerate(extreme["num_steps"]) if k > max_steps]
    report = {
        "members": len(points),
        "max_steps": max_steps,
        "num_save": args.num_save,
        "extreme": extreme,
        "benign": benign,
        "points": [dict(zip(EXTREMES, pt, strict=True)) for pt in points],
        "statuses": dict(kinds),
        "wall_ratio": ratio,
        "over_budget": over,
        "total_s": wall,
    }
    args.out.parent.mkdir(exist_ok=True)
    args.out.write_text(json.dumps(report, indent=1))
    print(f"{len(points)} members each; statuses of the extremes: {dict(kinds)}")
    print(f"benign: {benign['run_s']:.2f} s run, steps median "
          f"{np.median(benign['num_steps']):.0f}, max {max(benign['num_steps'])}")  # fmt: skip
    eff = (extreme["lockstep_efficiency"], benign["lockstep_efficiency"])
    print(f"extreme: {extreme['run_s']:.2f} s run, steps median "
          f"{np.median(extreme['num_steps']):.0f}, max {max(extreme['num_steps'])}; "
          f"{ratio:.2f}x the benign run; lockstep efficiency {eff[0]:.2f} (benign "
          f"{eff[1]:.2f})")  # fmt: skip
    for i, s in enumerate(extreme["status"]):
        if s != "ok":
            print(f"  {report['points'][i]}: {s} ({extreme['num_steps'][i]} steps)")
    assert not over, f"members past the step budget: {over}"
    _write_section(args.results_md, report)
    return 0


def _write_section(path: pathlib.Path, r: dict) -> None:
    """The ``extremes`` section of RESULTS.md (replaced in place, else appended)."""
    ex, bn = r["extreme"], r["benign"]
    failed = [(r["points"][i], s, ex["num_steps"][i]) for i, s in enumerate(ex["status"])
              if s != "ok"]  # fmt: skip
    lines = [
        "<!-- extremes:begin -->",
        "## Extreme parameters (`benchmarks/extremes.py`, results/extremes.json)",
        "",
        f"A grid of {r['members']} members over `soil.k1` 1e-3 to 1e6 N/m, `damping.cx` "
        "1e-3 to 1e4 kg/s, the PD gains times 1e-3 to 1e3 and `plan.speed` 1e-4 to 0.1 m/s "
        "(each key's extremes and its default), against a benign sweep of as many members "
        "(each key within a factor of two of its default); the plan of kickoff 1 m, total "
        f"depth 4 m, {r['num_save']} saved states, the default step budget "
        f"({r['max_steps']:,}), one compiled program: run times without compilation "
        "(`run_s`), one run on this 2-core machine, shared with other work.",
        "",
        "| sweep | run, s | solver steps: median | max | loop steps per chunk | "
        "lockstep efficiency | statuses |",
        "|---|---|---|---|---|---|---|",
    ]
    for name, s in (("benign", bn), ("extremes", ex)):
        kinds = collections.Counter(_kind(x) for x in s["status"])
        lines.append(
            f"| {name} | {s['run_s']:.2f} | {np.median(s['num_steps']):.0f} | "
            f"{max(s['num_steps'])} | {', '.join(map(str, s['loop_steps']))} | "
            f"{s['lockstep_efficiency']:.2f} | "
            + ", ".join(f"{k}: {v}" for k, v in kinds.items())
            + " |"
        )
    bound = r["max_steps"] / max(bn["loop_steps"])
    lines += [
        "",
        f"The extremes' run takes **{r['wall_ratio']:.1f}x** the benign one's. Their median "
        "member takes as many steps as the benign median; the factor is the lockstep: a "
        "chunk's loop runs until its slowest member is done, and a member that spends the "
        f"budget makes it {r['max_steps']:,} steps against the benign chunk's "
        f"{max(bn['loop_steps'])}. Each step costing about the same, that bounds the factor "
        f"by the budget over the benign loop's steps, {bound:.0f}x here. Every member "
        "finished within the step budget, as `ok` or with a status naming its failure (a "
        "spent budget with the time it reached: its last saved state, and the next saved "
        "time, not reached):",
        "",
    ]
    if failed:
        lines += ["| soil.k1 | damping.cx | gains x | plan.speed | status | steps |",
                  "|---|---|---|---|---|---|"]  # fmt: skip
        for pt, s, k in failed:
            lines.append(f"| {pt['soil.k1']:g} | {pt['damping.cx']:g} | {pt['gain']:g} | "
                         f"{pt['plan.speed']:g} | {s} | {k} |")  # fmt: skip
    else:
        lines.append("none failed.")
    lines += ["<!-- extremes:end -->", ""]
    # Prose wrapped as the rest of RESULTS.md is; tables and markers as they are.
    lines = [x if x.startswith(("|", "<!--", "#")) else textwrap.fill(x, 90) for x in lines]
    section = "\n".join(lines)
    text = path.read_text() if path.exists() else ""
    if "<!-- extremes:begin -->" in text:
        text = re.sub(r"<!-- extremes:begin -->.*?<!-- extremes:end -->\n?", section, text,
                      flags=re.S)  # fmt: skip
    else:
        text = text.rstrip("\n") + "\n\n" + section
    path.write_text(text)


if __name__ == "__main__":
    raise SystemExit(main())
