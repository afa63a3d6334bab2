"""Check a design's optimum by a sweep around it: no feasible neighbour may be better.

    python designs/check_optimum.py designs/lunar_dogleg.toml DESIGN_OUT [--members 256]
        [--spread 0.1] [--tolerance 1e-4] [--seed 0]

Reads ``DESIGN_OUT/design.json`` (from ``mole-jax design``), draws ``--members`` Latin-
hypercube points within +-``spread`` (relative) of the optimum's variables (kept within the
study's bounds), runs them through ``mole-jax sweep`` (the optimum's run configuration as
the base, one zip axis per design key, the design's number of saved times), and reads
the sweep's ``summary.csv``. A member is feasible where its metrics meet every constraint;
the check passes if no feasible member's objective beats the design's by more than
``tolerance`` (relative). Writes ``DESIGN_OUT/check/`` (the sweep's files) and
``DESIGN_OUT/check.json``, and exits 1 if the check fails.
"""

import argparse
import csv
import json
import pathlib
import subprocess
import sys

import numpy as np


def _toml_value(v) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int | float):
        return repr(float(v)) if isinstance(v, float) else str(v)
    if isinstance(v, str):
        return json.dumps(v)
    if isinstance(v, list):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    raise TypeError(f"cannot write {v!r} as TOML")


def to_toml(config: dict) -> str:
    """A run configuration (top-level scalars, then one table per section) as TOML."""
    lines = [f"{k} = {_toml_value(v)}" for k, v in config.items() if not isinstance(v, dict)]
    for table, entries in config.items():
        if isinstance(entries, dict):
            lines.append(f"\n[{table}]")
            lines += [f'"{k}" = {_toml_value(v)}' for k, v in entries.items()]
    return "\n".join(lines) + "\n"


def latin_hypercube(n: int, d: int, rng) -> np.ndarray:
    """``(n, d)`` points in [0, 1): one per stratum in every dimension."""
    cut = (np.arange(n)[:, None] + rng.uniform(size=(n, d))) / n
    for j in range(d):
        cut[:, j] = cut[rng.permutation(n), j]
    return cut


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("study", type=pathlib.Path)
    p.add_argument("design_out", type=pathlib.Path)
    p.add_argument("--members", type=int, default=256)
    p.add_argument("--spread", type=float, default=0.1)
    p.add_argument("--tolerance", type=float, default=1e-4)
    p.add_argument("--seed", type=int, default=0)
    args = p.parse_args(argv)

    import mole_jax as mj
    from mole_jax._config import resolve_values
    from mole_jax._design._design import design_config

    study = mj.load_design(args.study)
    doc = json.loads((args.design_out / "design.json").read_text())
    x_opt = np.array([v["optimum"] for v in doc["variables"]])
    lo = np.array([v.lo for v in study.variables])
    hi = np.array([v.hi for v in study.variables])
    rng = np.random.default_rng(args.seed)
    unit = latin_hypercube(args.members, x_opt.size, rng)
    a, b = np.maximum(x_opt * (1 - args.spread), lo), np.minimum(x_opt * (1 + args.spread), hi)
    points = a + unit * (b - a)

    base = design_config(study, x_opt)
    start = resolve_values(base).v
    axes: dict[str, list] = {}
    for j, v in enumerate(study.variables):
        if v.index is None:
            axes[v.key] = points[:, j].tolist()
        else:
            if v.key not in axes:
                axes[v.key] = [list(map(float, start[v.key][0])) for _ in range(args.members)]
            for m in range(args.members):
                axes[v.key][m][v.index] = float(points[m, j])
    folder = args.design_out / "check"
    folder.mkdir(parents=True, exist_ok=True)
    (folder / "run.toml").write_text(to_toml(base))
    num_save = study.num_save or int(mj.load_run(base).ts.shape[0])
    sweep_toml = 'base = "run.toml"\n\n[sweep]\nmode = "zip"\n'
    sweep_toml += f"num_save = {num_save}\n"
    sweep_toml += "".join(f'"{k}" = {_toml_value(v)}\n' for k, v in axes.items())
    (folder / "sweep.toml").write_text(sweep_toml)
    out = folder / "sweep"
    subprocess.run(
        [sys.executable, "-m", "mole_jax", "sweep", str(folder / "sweep.toml"), "--out",
         str(out), "--force", "--quiet", "--no-netcdf"],
        check=False,
    )  # fmt: skip
    with open(out / "summary.csv") as f:
        rows = list(csv.DictReader(f))

    def value(row, metric):
        cell = row.get(metric, "")
        return float(cell) if cell not in ("", None) else np.nan

    feasible, objective = [], []
    for row in rows:
        ok = row.get("status", "ok") == "ok"
        for c in study.constraints:
            g = value(row, c.metric)
            ok &= np.isfinite(g) and (c.hi is None or g <= c.hi) and (c.lo is None or g >= c.lo)
        feasible.append(bool(ok))
        objective.append(value(row, study.objective))
    feasible, objective = np.array(feasible), np.array(objective)
    f_star = doc["objective"]["optimum"]
    sense = 1.0 if doc["objective"]["sense"] == "minimize" else -1.0
    best = float(np.min(sense * objective[feasible]) * sense) if feasible.any() else None
    gap = None if best is None else sense * (f_star - best) / abs(f_star)
    passed = gap is None or gap <= args.tolerance
    report = {
        "members": len(rows),
        "spread": args.spread,
        "feasible": int(feasible.sum()),
        "design_objective": f_star,
        "best_feasible_objective": best,
        "relative_gap": gap,
        "tolerance": args.tolerance,
        "passed": bool(passed),
        "metric": study.objective,
    }
    (args.design_out / "check.json").write_text(json.dumps(report, indent=2) + "\n")
    print(json.dumps(report, indent=2))
    return 0 if passed else 1


if __name__ == "__main__":
    sys.exit(main())
