"""Benchmark: a calibration study end to end, as a user runs it (``mole-jax calibrate``).

The study is ``calibration/joint.toml``: 7 parameters (the damping ``C_x`` and all six PD
gains) from 2 references (an open-loop push, positions only; the tracking log, positions
and actuator forces). Each variant is one fresh ``mole-jax calibrate`` process, timed
from the outside (import included):

- **cold**: an empty compilation cache (``MOLE_JAX_CACHE_DIR`` pointing at a new folder);
- **warm**: a second process on the cache the cold one left (what every later run of the
  same study structure costs).

Variants (``--variants``): ``default`` (the study as shipped: Levenberg-Marquardt, and
profile likelihoods of the poorly determined parameters), ``lm`` (``profile = "none"``:
the fit and its statistics alone), ``lbfgs`` and ``adam`` (``optimizer = ...``,
``profile = "none"``). For each: wall time, steps, final loss, converged, and the loss
against the best any variant found, and two times: to the whole output (the process's
wall time) and to ``fit.json`` with the fit and its statistics (when that file first
appears: the command writes it before the profiles, then again with them; for a
checkout that writes it once, the wall time less the profiles' ``phase_wall_s``).
``--source DIR`` runs another checkout of mole_jax (e.g. an older commit, for
before/after numbers on the same machine: ``git archive <commit> | tar -x -C DIR``);
variants whose keys that checkout does not know are skipped.

Writes ``benchmarks/results/calibration.json`` (or ``--out``), prints a markdown table,
and writes the section ``calibration`` of ``RESULTS.md`` (between its markers) from
``results/calibration.json`` and, if present, ``results/calibration_before.json`` (the
same benchmark run on an older checkout with ``--source DIR --out
results/calibration_before.json``).

    python benchmarks/bench_calibration.py [--variants default lm lbfgs adam] [--source DIR]
        [--repeats N]

``--repeats N`` runs each variant's cold and warm pair N times (each cold run on its own
empty cache) and reports the run of median wall time for each, with every wall time in
the JSON (``cold_walls_s``, ``warm_walls_s``): on a shared machine single runs vary by
up to 2x.
"""

import argparse
import json
import os
import pathlib
import platform
import re
import shutil
import subprocess
import sys
import tempfile
import time

HERE = pathlib.Path(__file__).resolve().parent
STUDY = HERE.parent / "calibration" / "joint.toml"
VARIANTS = {
    "default": "",
    "lm": 'profile = "none"\n',
    "lbfgs": 'optimizer = "lbfgs"\nprofile = "none"\n',
    "adam": 'optimizer = "adam"\nprofile = "none"\n',
    # For an older checkout (``--source``), which knows neither "lm" nor "profile": the
    # study as shipped (its own default optimizer), and with L-BFGS.
    "as-shipped": "",
    "lbfgs-plain": 'optimizer = "lbfgs"\n',
}


def variant_study(folder: pathlib.Path, extra: str) -> pathlib.Path:
    """The study with ``extra`` lines added to ``[fit]`` and its paths made absolute."""
    text = STUDY.read_text()
    base = STUDY.parent
    text = re.sub(r'(config|data) = "([^"]+)"', lambda m: f'{m[1]} = "{base / m[2]}"', text)
    text = text.replace("[fit]\n", "[fit]\n" + extra, 1)
    path = folder / "study.toml"
    path.write_text(text)
    return path


def run_cli(study: pathlib.Path, out: pathlib.Path, cache: pathlib.Path, source) -> dict:
    env = dict(os.environ, MOLE_JAX_CACHE_DIR=str(cache))
    # The checkout first on the path: ahead of an editable install's import hook.
    first = f"sys.path.insert(0, {str(source)!r}); " if source else ""
    code = f"import sys; {first}from mole_jax.cli import main; sys.exit(main())"
    cmd = [sys.executable, "-c", code, "calibrate", str(study), "--out", str(out), "--quiet"]
    t0 = time.perf_counter()
    first = None
    with tempfile.TemporaryFile("w+") as so, tempfile.TemporaryFile("w+") as se:
        proc = subprocess.Popen(cmd, env=env, stdout=so, stderr=se, text=True)
        # The time to the fit as a user sees it: when fit.json first appears (written
        # with the fit and its statistics, before the profiles).
        while proc.poll() is None:
            if first is None and (out / "fit.json").is_file():
                first = time.perf_counter() - t0
            time.sleep(0.05)
        wall = time.perf_counter() - t0
        so.seek(0), se.seek(0)
        done = subprocess.CompletedProcess(cmd, proc.returncode, so.read(), se.read())
    # 4: partial (the fit is written, an analysis of it failed: analysis_errors).
    if done.returncode not in (0, 4):
        return {"error": (done.stderr or done.stdout).strip().splitlines()[-1:], "wall_s": wall}
    doc = json.loads((out / "fit.json").read_text())
    return {
        "wall_s": wall,
        # None: fit.json appeared only at the end (no profiles, or an older checkout).
        "first_fit_json_s": first,
        "fit_wall_s": doc.get("wall_time_s"),
        # Within the process: to the fit (compiling included), then the rest.
        "phase_wall_s": doc.get("phase_wall_s"),
        "analysis_errors": doc.get("analysis_errors") or {},
        "steps": doc["steps"],
        "evaluations": doc.get("evaluations"),
        "loss_final": doc["loss_final"],
        "converged": doc["converged"],
        "stop_reason": doc.get("stop_reason"),
        "optimizer": doc.get("settings", {}).get("optimizer"),
        "parameters": doc["parameters"],
        "profiles": [p["parameter"] for p in doc.get("profiles") or []],
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--variants", nargs="+", default=["default", "lm", "lbfgs", "adam"])
    parser.add_argument("--source", type=pathlib.Path, default=None)
    parser.add_argument("--out", type=pathlib.Path, default=HERE / "results" / "calibration.json")
    parser.add_argument(
        "--repeats", type=int, default=1, help="cold and warm pairs per variant (median)"
    )
    parser.add_argument("--label", default=None, help="what RESULTS.md calls this run")
    args = parser.parse_args()
    rows = []
    started = time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime())
    with tempfile.TemporaryDirectory() as tmp:
        tmp = pathlib.Path(tmp)
        for name in args.variants:
            folder = tmp / name
            folder.mkdir()
            study = variant_study(folder, VARIANTS[name])
            runs = {"cold": [], "warm": []}
            for k in range(args.repeats):
                cache = folder / f"cache{k}"  # each repeat's cold run has an empty cache
                for phase in ("cold", "warm"):
                    print(f"... {name}: {phase} ({k + 1}/{args.repeats})", file=sys.stderr)
                    out = folder / f"out_{phase}"
                    runs[phase].append(run_cli(study, out, cache, args.source))
                    shutil.rmtree(out, ignore_errors=True)
            row = {"variant": name, "repeats": args.repeats}
            for phase, found in runs.items():
                # The run of median wall time stands for the phase; every wall is kept.
                ordered = sorted(found, key=lambda r: r["wall_s"])
                row[phase] = ordered[(len(ordered) - 1) // 2]
                row[f"{phase}_walls_s"] = [r["wall_s"] for r in found]
            rows.append(row)
    losses = [r[p]["loss_final"] for r in rows for p in ("cold", "warm") if "loss_final" in r[p]]
    best = min(losses) if losses else None
    import jax

    doc = {
        "benchmark": "mole-jax calibrate calibration/joint.toml (2 references, 7 parameters)",
        "source": str(args.source) if args.source else "this checkout",
        "label": args.label,
        "measured": f"{started} to {time.strftime('%H:%M UTC', time.gmtime())}",
        "machine": {
            "platform": platform.platform(),
            "cpus": os.cpu_count(),
            "jax": jax.__version__,
        },  # fmt: skip
        "best_loss": best,
        "results": rows,
    }
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(doc, indent=2) + "\n")
    print("\n".join(table(doc)))
    write_section()


def table(doc: dict) -> list[str]:
    """One run of the benchmark as a markdown table."""
    best = doc["best_loss"]
    out = ["| variant | optimizer | cold: all output [s] | cold: fit.json [s] | warm: all output "
           "[s] | warm: fit.json [s] | steps | final loss | loss / best | converged |",
           "|---|---|---|---|---|---|---|---|---|---|"]  # fmt: skip
    for r in doc["results"]:
        c, w = r["cold"], r["warm"]
        if "error" in c:
            out.append(f"| {r['variant']} | error: {c['error']} | | | | | | | | |")
            continue
        ratio = c["loss_final"] / best if best else float("nan")
        failed = f" (failed: {', '.join(c['analysis_errors'])})" if c.get("analysis_errors") else ""
        out.append(f"| {r['variant']} | {c['optimizer']} | {_wall(r, 'cold')} | {_to_fit(c)} | "
                   f"{_wall(r, 'warm')} | {_to_fit(w)} | {c['steps']} | "
                   f"{c['loss_final']:.4g} | {ratio:.4g} | {c['converged']}{failed} |")  # fmt: skip
    return out


def _wall(row: dict, phase: str) -> str:
    """The phase's (median) wall time, with the range where it was repeated."""
    walls = row.get(f"{phase}_walls_s") or [row[phase].get("wall_s", float("nan"))]
    text = f"{row[phase].get('wall_s', float('nan')):.1f}"
    return text if len(walls) < 2 else f"{text} ({min(walls):.1f}-{max(walls):.1f})"


def _to_fit(run: dict) -> str:
    """Seconds from the process's start to ``fit.json`` with the fit: when it first
    appeared where it is written before the profiles; else the wall time less what the
    process spent after the fit's statistics (the profiles and their writing)."""
    if run.get("first_fit_json_s") is not None:
        return f"{run['first_fit_json_s']:.1f}"
    phases = run.get("phase_wall_s")
    if not phases or "wall_s" not in run:
        return "n/a"
    after = phases.get("profiles", 0.0) + phases.get("on_fit", 0.0)
    return f"{run['wall_s'] - after:.1f}"


def write_section() -> None:
    """The ``calibration`` section of RESULTS.md, from the JSON files present."""
    now = HERE / "results" / "calibration.json"
    before = HERE / "results" / "calibration_before.json"
    if not now.is_file():
        return
    lines = [
        "<!-- calibration:begin -->",
        "## Calibration end to end (`benchmarks/bench_calibration.py`, results/calibration.json)",
        "",
        "`mole-jax calibrate calibration/joint.toml` (2 references, 7 parameters) as fresh "
        "processes, import included; cold: empty compilation cache; warm: the second process "
        "on the cache the first left. Loss / best: against the lowest loss any variant of "
        "either table reached (the earlier code also fitted the forces of the sample on the "
        "plan's end, which are now left out: its losses are over 3 more residuals). Variants: "
        "`default` is the study as shipped (Levenberg-Marquardt, then the profile likelihoods "
        "of its poorly determined parameters, here two gains); `lm` is the fit and its "
        'statistics alone (`profile = "none"`); `lbfgs`, `adam` the other optimisers '
        "(no profiles). All output: the process's wall time; fit.json: when `fit.json` with "
        "the fit and its statistics first appeared (written before the profiles, then again "
        "with them). Where a run was repeated, each time is the median run's, with the range "
        "in brackets. Targets (issues 11, 21): the default cold under 30 s, warm under 10 s.",
        "",
    ]
    docs = [("now", json.loads(now.read_text()))]
    if before.is_file():
        old = json.loads(before.read_text())
        docs.insert(0, (old.get("label") or f"before ({old['source']})", old))
    best = min(d["best_loss"] for _, d in docs if d["best_loss"] is not None)
    for label, d in docs:
        m = d["machine"]
        when = f", {d['measured']}" if d.get("measured") else ""
        label = d.get("label") or label
        lines += [f"**{label}** ({m['platform']}, {m['cpus']} CPUs, jax {m['jax']}{when})", "",
                  *table({**d, "best_loss": best}), ""]  # fmt: skip
    lines.append("<!-- calibration:end -->")
    block = "\n".join(lines)
    results = HERE / "RESULTS.md"
    text = results.read_text() if results.is_file() else ""
    pattern = re.compile(r"<!-- calibration:begin -->.*?<!-- calibration:end -->", re.S)
    text = (
        pattern.sub(lambda _: block, text) if pattern.search(text) else text + "\n" + block + "\n"
    )
    results.write_text(text)


if __name__ == "__main__":
    main()
