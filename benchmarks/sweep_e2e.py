"""End to end: `mole-jax sweep` of Table 2 members, against the kernel and serial scipy.

    python benchmarks/sweep_e2e.py [--sizes 16,1024,10000] [--out results/sweep_e2e.json]

For each size N, a grid over ``plan.radius`` x ``plan.speed`` (N members; default
tolerances, 201 saved states) runs through the real command line in fresh processes
against one compilation cache (``MOLE_JAX_CACHE_DIR``, empty at the start): once cold
(compiling, unless an earlier size compiled the same chunk) and three times warm (the
cache serving the compile; the median by wall time is reported, all three are in the
JSON). Wall time is split into compile, solve and write from the sweep's own timing
attributes; runs/s end to end is N over the whole command's wall time minus the
interpreter's import of mole_jax.

The kernel's runs/s is the same members' solve alone, in this process, after warm-up
(median of 3), run as the sweep runs them (chunk i + 1 submitted before chunk i's
results are fetched to the host). The serial scipy LSODA rate is measured in fresh
interpreters before and after (the better of the two), on 8 members of the same grid
spread over both axes, at the accuracy-matched tolerances of RESULTS.md (both within
1e-5 m of a tight reference: Rodas4P2 rtol 1e-4, LSODA rtol 1e-4).
"""

import argparse
import json
import os
import pathlib
import statistics
import subprocess
import sys
import tempfile
import time

import numpy as np

HERE = pathlib.Path(__file__).resolve().parent
WARM_RUNS = 3
sys.path.insert(0, str(HERE))


def grid(n: int) -> dict[str, list[float]]:
    """An n-member grid: radius x speed, close to square."""
    a = int(np.sqrt(n))
    while n % a:
        a -= 1
    return {
        "plan.radius": [float(x) for x in np.geomspace(30.0, 300.0, n // a)],
        "plan.speed": [float(x) for x in np.linspace(0.002, 0.01, a)],
    }


def sweep_file(path: pathlib.Path, n: int, rtol: float | None) -> None:
    lines = ["[control]", "[plan]"]
    if rtol is not None:
        lines += ["[solver]", f"rtol = {rtol}", f"atol = {rtol * 1e-3}"]
    lines += ["[sweep]", 'mode = "grid"', "num_save = 201"]
    lines += [f'"{k}" = {json.dumps(v)}' for k, v in grid(n).items()]
    path.write_text("\n".join(lines) + "\n")


def run_cli(sweep: pathlib.Path, out: pathlib.Path, cache: pathlib.Path) -> dict:
    env = {**os.environ, "MOLE_JAX_CACHE_DIR": str(cache)}
    start = time.perf_counter()
    proc = subprocess.run(
        [sys.executable, "-m", "mole_jax", "sweep", str(sweep), "--out", str(out), "--force",
         "--quiet"], env=env, capture_output=True, text=True,
    )  # fmt: skip
    wall = time.perf_counter() - start
    if proc.returncode != 0:
        raise RuntimeError(proc.stderr[-2000:])
    timing = _timing(out)
    return {"wall_s": wall, **timing}


def _timing(out: pathlib.Path) -> dict:
    import xarray as xr

    store = out / "sweep.zarr"
    if store.exists():
        ds = xr.open_zarr(store, consolidated=True)
    else:
        ds = xr.open_dataset(out / "sweep.nc")
    return {k: v for k, v in json.loads(ds.attrs["timing"]).items()}


def import_time(runs: int = 5) -> float:
    """Wall time of a process that only imports mole_jax and sets it up as the command line
    does (start, import, `mole_jax.setup`, and the exit the command line makes:
    `mole_jax.cli.entry`'s, without the interpreter's teardown): the median of ``runs``
    (one varies by +-0.2 s on the shared machine, which alone moves the 10,000-member
    ratio by 3 %)."""
    code = "import os, mole_jax; mole_jax.setup(); os._exit(0)"
    walls = []
    for _ in range(runs):
        start = time.perf_counter()
        subprocess.run([sys.executable, "-c", code], check=True)
        walls.append(time.perf_counter() - start)
    return statistics.median(walls)


def kernel_rate(n: int, rtol: float | None) -> float:
    """Members' solve alone (prepared, compiled), runs/s: median of 3."""
    import mole_jax
    from mole_jax._sweep._batch import ChunkRunner

    base = {"control": {}, "plan": {}}
    if rtol is not None:
        base["solver"] = {"rtol": rtol, "atol": rtol * 1e-3}
    sw = mole_jax.prepare_sweep(base, grid(n), num_save=201)
    runner = ChunkRunner(sw)
    runner.compile(mole_jax.QuietProgressMeter())
    chunks = sw.chunks()
    runner(chunks[0])
    times = []
    for _ in range(3):
        start = time.perf_counter()
        # As the sweep runs them: chunk i + 1 submitted before chunk i is fetched (a
        # kernel includes fetching its outputs to the host).
        running = runner.submit(chunks[0])
        for c in chunks[1:]:
            following = runner.submit(c)
            runner.fetch(running)
            running = following
        runner.fetch(running)
        times.append(time.perf_counter() - start)
    return n / statistics.median(times)


def scipy_rate_fresh(k: int = 8) -> float:
    """`scipy_rate` in a fresh interpreter: the serial baseline as a scipy user runs it,
    not in this process after JAX has run its sweeps (measured here in-process after the
    sweeps: 57 runs/s, against 92 alone)."""
    code = (f"import sys; sys.path.insert(0, {str(HERE)!r}); import sweep_e2e as e; "
            f"print(e.scipy_rate({k}))")  # fmt: skip
    out = subprocess.run([sys.executable, "-c", code], check=True, capture_output=True, text=True)
    return float(out.stdout.strip().splitlines()[-1])


def lsoda_members(k: int, n: int = 10_000) -> list[tuple[float, float]]:
    """``k`` members of the n-member grid, evenly spaced in member order (radius-major):
    (radius, speed) pairs spanning both axes, as the sweeps run them."""
    g = grid(n)
    radius, speed = np.meshgrid(g["plan.radius"], g["plan.speed"], indexing="ij")
    picks = np.linspace(0, n - 1, k).round().astype(int)
    return [(float(radius.flat[i]), float(speed.flat[i])) for i in picks]


def scipy_rate(k: int = 8) -> float:
    import scipy_reference as sr

    members = lsoda_members(k)
    times = []
    for _ in range(3):
        start = time.perf_counter()
        for r, v in members:
            # t_eval None: 121 saves over the plan (the saving costs LSODA nothing).
            sr.solve_ivp(sr.Params(radius=r, speed=v), None, method="LSODA", rtol=1e-4, atol=1e-7)
        times.append(time.perf_counter() - start)
    return k / statistics.median(times)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--sizes", default="16,1024,10000")
    ap.add_argument("--out", type=pathlib.Path, default=HERE / "results" / "sweep_e2e.json")
    args = ap.parse_args()
    import mole_jax

    mole_jax.setup()  # the kernel's runs in this process: the command line's cache and devices
    sizes = [int(s) for s in args.sizes.split(",")]
    result = {"import_s": import_time(), "rows": []}
    lsoda_before = scipy_rate_fresh()
    with tempfile.TemporaryDirectory() as tmp:
        tmp = pathlib.Path(tmp)
        for rtol in (None, 1e-4):
            cache = tmp / f"cache-{rtol}"
            for n in sizes:
                f = tmp / f"sweep-{n}-{rtol}.toml"
                sweep_file(f, n, rtol)
                cold = run_cli(f, tmp / f"out-{n}-{rtol}", cache)
                # The median of three warm runs (by wall time): one run varies by +-5 %.
                runs = sorted((run_cli(f, tmp / f"out-{n}-{rtol}", cache)
                               for _ in range(WARM_RUNS)), key=lambda r: r["wall_s"])  # fmt: skip
                warm = {**runs[len(runs) // 2], "walls_s": [r["wall_s"] for r in runs]}
                kernel = kernel_rate(n, rtol)
                e2e = n / (warm["wall_s"] - result["import_s"])
                row = {"members": n, "rtol": rtol or 1e-6, "cold": cold, "warm": warm,
                       "kernel_runs_per_s": kernel, "e2e_runs_per_s_warm": e2e,
                       "e2e_over_kernel": e2e / kernel}  # fmt: skip
                result["rows"].append(row)
                print(json.dumps(row), flush=True)
    # The best of two fresh measurements, before and after the sweeps (the ratio against
    # it is the conservative one).
    result["scipy_lsoda_runs_per_s"] = max(lsoda_before, scipy_rate_fresh())
    for row in result["rows"]:
        row["e2e_over_scipy"] = row["e2e_runs_per_s_warm"] / result["scipy_lsoda_runs_per_s"]
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(result, indent=1) + "\n")
    print(json.dumps(result, indent=1))


if __name__ == "__main__":
    main()
