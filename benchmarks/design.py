"""Design end to end: ``mole-jax design`` on the shipped study (a), cold and warm, and a
16-point Pareto front (study (c)), warm, as a user runs them.

    python benchmarks/design.py [--quick] [--repeats N]

Cold: a new process with an empty compilation cache (``MOLE_JAX_CACHE_DIR`` set to a new
folder). Warm: a new process with that cache filled by the cold run. Each is the wall time
of the whole command, files written, medians over ``--repeats`` runs (the cold run once
per repeat, each with its own empty cache); the front runs twice, its first run compiling
its own program. Writes ``benchmarks/results/design.json``.
"""

import argparse
import json
import pathlib
import statistics
import subprocess
import sys
import tempfile
import time

ROOT = pathlib.Path(__file__).resolve().parents[1]
STUDY_A = ROOT / "designs" / "lunar_dogleg.toml"
STUDY_C = ROOT / "designs" / "lunar_dogleg_pareto.toml"


def _run(argv: list[str], cache: pathlib.Path, out: pathlib.Path) -> float:
    env = {"MOLE_JAX_CACHE_DIR": str(cache)}
    import os

    env = {**os.environ, **env}
    start = time.perf_counter()
    proc = subprocess.run(
        [sys.executable, "-m", "mole_jax", *argv, "--out", str(out), "--force", "--quiet"],
        env=env, capture_output=True, text=True,
    )  # fmt: skip
    wall = time.perf_counter() - start
    if proc.returncode != 0:
        raise SystemExit(f"{' '.join(argv)} failed ({proc.returncode}):\n{proc.stderr}")
    return wall


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--quick", action="store_true", help="one repeat, a 4-point front")
    args = p.parse_args()
    repeats = 1 if args.quick else args.repeats
    points = 4 if args.quick else 16
    cold, warm, front = [], [], []
    with tempfile.TemporaryDirectory() as tmp:
        tmp = pathlib.Path(tmp)
        for r in range(repeats):
            cache = tmp / f"cache{r}"
            cold.append(_run(["design", str(STUDY_A)], cache, tmp / "a"))
            warm.append(_run(["design", str(STUDY_A)], cache, tmp / "a"))
            argv = ["design", str(STUDY_C), "--pareto", "max_error", "--points", str(points)]
            # The front's own program (one more output) compiles on its first run.
            front_cold = _run(argv, cache, tmp / "c")
            front.append(_run(argv, cache, tmp / "c"))
        doc = json.loads((tmp / "a" / "design.json").read_text())
    result = {
        "study_a_cold_s": statistics.median(cold),
        "study_a_warm_s": statistics.median(warm),
        "pareto_points": points,
        "pareto_first_s": front_cold,
        "pareto_warm_s": statistics.median(front),
        "pareto_over_study_a_warm": statistics.median(front) / statistics.median(warm),
        "runs": {"cold": cold, "warm": warm, "pareto": front},
        "study_a": {
            "converged": doc["converged"],
            "objective": doc["objective"],
            "evaluations": doc["evaluations"],
            "timing": doc["timing"],
        },
    }
    out = ROOT / "benchmarks" / "results" / "design.json"
    out.write_text(json.dumps(result, indent=2) + "\n")
    print(json.dumps({k: v for k, v in result.items() if k != "runs"}, indent=2))


if __name__ == "__main__":
    main()
