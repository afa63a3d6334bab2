"""Run every benchmark and write ``results/results.json`` and ``RESULTS.md``.

``python benchmarks/run_all.py [--quick] [--calibration]``

Runs `bench.py` (all five sections, in this process), then, with ``--calibration``,
``calibration_memory.py`` and ``bench_calibration.py`` in subprocesses (they write
``results/calibration_memory.json``, and ``results/calibration.json`` with its own section
of ``RESULTS.md``); `report.py` then renders ``RESULTS.md`` from the JSON files, keeping
the sections that other scripts wrote between markers.
"""

import argparse
import pathlib
import subprocess
import sys

HERE = pathlib.Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--quick", action="store_true", help="small and fast (CI smoke test)")
    parser.add_argument(
        "--calibration", action="store_true", help="also run bench_calibration.py (minutes)"
    )
    parser.add_argument("--results", type=pathlib.Path, default=HERE / "results" / "results.json")
    parser.add_argument("--report", type=pathlib.Path, default=HERE / "RESULTS.md")
    args = parser.parse_args(argv)

    import bench
    import report

    bench.main(["--out", str(args.results)] + (["--quick"] if args.quick else []))
    if args.calibration:
        for script in ("calibration_memory.py", "bench_calibration.py"):
            subprocess.run([sys.executable, str(HERE / script)], check=True)
    report.main(["--results", str(args.results), "--out", str(args.report)])
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
