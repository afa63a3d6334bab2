"""Peak memory of a streamed sweep against its number of members (issue 10, section 4).

    python benchmarks/sweep_memory.py [--small 1000] [--large 100000] [--num-save 11]
                                      [--trajectories]

Runs ``mole-jax sweep FILE --out DIR --summaries-only`` (with ``--trajectories``: the
full trajectories too) in a fresh process for ``--small`` and ``--large`` members of one
cheap open-loop structure (``[drive] duration = 1.0``, ``solver.rtol = 1e-4``, a grid of
``drive.thrust`` x ``drive.duration``, the default chunk size) at the same ``num_save``,
and prints each process's peak RSS (``wait4``'s ``ru_maxrss``), wall time, the sweep's
own run/compile/write split, the store's size on disk, and the ratio large / small
(target: within 1.5x). A first, unmeasured run fills the compilation cache.
"""

import argparse
import os
import pathlib
import re
import subprocess
import sys
import tempfile
import time

SWEEP = """\
[drive]
thrust = 5.0
duration = 1.0
[solver]
rtol = 1e-4
[sweep]
num_save = {num_save}
"drive.thrust" = {thrust}
"drive.duration" = {duration}
"""


def _axes(n: int) -> tuple[list[float], list[float]]:
    """A grid of ``n`` members: ``n / 100`` thrusts x 100 durations (fewer for small n)."""
    durations = 100 if n >= 1000 else 10
    assert n % durations == 0, n
    k = n // durations
    thrust = [round(3.0 + 3.0 * i / max(k - 1, 1), 9) for i in range(k)]
    duration = [round(0.5 + 1.5 * i / (durations - 1), 9) for i in range(durations)]
    return thrust, duration


def _du(path: pathlib.Path) -> int:
    return sum(p.stat().st_size for p in path.rglob("*") if p.is_file())


def run(n: int, num_save: int, trajectories: bool, work: pathlib.Path) -> dict:
    thrust, duration = _axes(n)
    work.mkdir(exist_ok=True)
    f = work / f"sweep_{n}.toml"
    f.write_text(SWEEP.format(num_save=num_save, thrust=thrust, duration=duration))
    out = work / f"out_{n}"
    cmd = [sys.executable, "-m", "mole_jax", "sweep", str(f), "--out", str(out), "--quiet"]
    if not trajectories:
        cmd.append("--summaries-only")
    start = time.perf_counter()
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    _, status, usage = os.wait4(proc.pid, 0)
    wall = time.perf_counter() - start
    stdout, stderr = proc.stdout.read(), proc.stderr.read()
    proc.returncode = os.waitstatus_to_exitcode(status)
    if proc.returncode != 0:
        raise SystemExit(f"{' '.join(cmd)} failed ({proc.returncode}):\n{stderr[-3000:]}")
    m = re.search(r"([\d.]+) s run \+ ([\d.]+) s compile \+ ([\d.]+) s write", stdout)
    run_s, compile_s, write_s = (float(x) for x in m.groups()) if m else (None,) * 3
    return {
        "members": n,
        "peak_rss_mb": usage.ru_maxrss / 1024,
        "wall_s": wall,
        "run_s": run_s,
        "compile_s": compile_s,
        "write_s": write_s,
        "store_mb": _du(out / "sweep.zarr") / 1e6,
    }


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--small", type=int, default=1000)
    ap.add_argument("--large", type=int, default=100_000)
    ap.add_argument("--num-save", type=int, default=11)
    ap.add_argument("--trajectories", action="store_true")
    args = ap.parse_args()
    what = "trajectories and summaries" if args.trajectories else "summaries only"
    print(f"streamed sweep, {what}, num_save = {args.num_save}")
    with tempfile.TemporaryDirectory() as tmp:
        # A first run fills JAX's persistent compilation cache, so both measured runs
        # load the compiled chunk alike (compiling costs more memory than the sweep).
        run(args.small, args.num_save, args.trajectories, pathlib.Path(tmp) / "warm")
        rows = [run(n, args.num_save, args.trajectories, pathlib.Path(tmp)) for n in
                (args.small, args.large)]  # fmt: skip
    print(f"{'members':>9} {'peak RSS MB':>12} {'wall s':>8} {'run s':>7} {'compile s':>10} "
          f"{'write s':>8} {'store MB':>9}")  # fmt: skip
    for r in rows:
        print(
            f"{r['members']:>9} {r['peak_rss_mb']:>12.1f} {r['wall_s']:>8.1f} "
            f"{r['run_s']:>7.2f} {r['compile_s']:>10.1f} {r['write_s']:>8.2f} "
            f"{r['store_mb']:>9.1f}"
        )
    ratio = rows[1]["peak_rss_mb"] / rows[0]["peak_rss_mb"]
    verdict = "within" if ratio <= 1.5 else "ABOVE"
    print(f"peak RSS ratio {rows[1]['members']} / {rows[0]['members']}: {ratio:.2f}x "
          f"({verdict} the 1.5x target)")  # fmt: skip


if __name__ == "__main__":
    main()
