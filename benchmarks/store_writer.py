"""The sweep store's raw chunk writer against zarr's public API, side by side in one process.

    python benchmarks/store_writer.py [--members 10240] [--repeats 5] [--out FILE.json]

The grid of `sweep_e2e.py` (``plan.radius`` x ``plan.speed``, default tolerances, 201
saved states, chunks of 256): one chunk is solved once, and its results are written as
every chunk of a new store, by `SweepStore.write_chunk` as a sweep writes them: once with
the raw writer (`mole_jax._sweep._zarr_raw`, the default where zarr is a checked release)
and once through zarr's public API (``SweepStore.raw_writes = False``), alternating, after
one warm-up store of each. Without syncing (``fsync=False``), so that both write the same
bytes to the page cache and the difference is the writer's own work. Reported: the median
wall and CPU time of a whole store's writes per writer, and their ratio.
"""

import argparse
import json
import pathlib
import shutil
import statistics
import sys
import tempfile
import time

HERE = pathlib.Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))


def _write_all(sw, result, path: pathlib.Path, raw: bool) -> tuple[float, float]:
    """Write ``result`` as every chunk of a new store at ``path``; wall and CPU seconds."""
    from mole_jax._sweep import open_store

    store = open_store(path, sw, resume=False, fsync=False)
    store.raw_writes = raw
    wall, cpu = time.perf_counter(), time.process_time()
    for ci, index in enumerate(sw.chunks()):
        store.write_chunk(ci, index, result)
    store.flush()
    wall, cpu = time.perf_counter() - wall, time.process_time() - cpu
    assert len(store.done_chunks()) == sw.num_chunks
    return wall, cpu


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--members", type=int, default=10240, help="a multiple of 256")
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--out", type=pathlib.Path, default=HERE / "results/store_writer.json")
    args = parser.parse_args()
    from sweep_e2e import grid

    import mole_jax
    from mole_jax._sweep import _zarr_raw
    from mole_jax._sweep._batch import ChunkRunner

    if hasattr(mole_jax, "setup"):  # the command line's process: a device per core, the cache
        mole_jax.setup()
    sw = mole_jax.prepare_sweep({"control": {}, "plan": {}}, grid(args.members), num_save=201)
    if sw.size % sw.chunk_size:
        raise SystemExit(f"--members must be a multiple of the chunk size {sw.chunk_size}")
    runner = ChunkRunner(sw)
    runner.compile(mole_jax.QuietProgressMeter())
    result = runner(sw.chunks()[0])
    times: dict[str, list] = {"raw": [], "zarr": []}
    with tempfile.TemporaryDirectory(prefix="store-writer-") as tmp:
        for k in range(args.repeats + 1):  # the first of each: warm-up
            order = ("raw", "zarr") if k % 2 == 0 else ("zarr", "raw")
            for mode in order:
                path = pathlib.Path(tmp) / f"{mode}-{k}.zarr"
                wall, cpu = _write_all(sw, result, path, raw=mode == "raw")
                shutil.rmtree(path)
                if k:
                    times[mode].append({"wall_s": wall, "cpu_s": cpu})
                print(f"{mode:5s} {'warm-up' if not k else k}: {wall:.2f} s, CPU {cpu:.2f} s")
    med = {
        m: {f: statistics.median(t[f] for t in runs) for f in ("wall_s", "cpu_s")}
        for m, runs in times.items()
    }
    summary = {
        "members": sw.size,
        "chunks": sw.num_chunks,
        "chunk_size": sw.chunk_size,
        "num_save": sw.num_save,
        "zarr": _zarr_raw.zarr_version(),
        "median": med,
        "ratio_wall": med["zarr"]["wall_s"] / med["raw"]["wall_s"],
        "ratio_cpu": med["zarr"]["cpu_s"] / med["raw"]["cpu_s"],
        "runs": times,
    }
    print(json.dumps({k: v for k, v in summary.items() if k != "runs"}, indent=1))
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(summary, indent=1) + "\n")


if __name__ == "__main__":
    main()
