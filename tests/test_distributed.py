"""Sweeps on Dask: a real scheduler and two workers on loopback, a worker killed mid-sweep,
a local cluster; each equal, member by member, to the sweep in one process (which does
not import dask).

Every process here listens on 127.0.0.1 only, is bounded in time and is ended in a
``finally``. One cheap open-loop sweep (1 s simulated, ``rtol = 1e-4``, 5 saved states,
chunks of 2) serves every test, so each worker process compiles once.
"""

import json
import os
import pathlib
import signal
import subprocess
import sys
import threading
import time

import numpy as np
import pytest
import xarray as xr

distributed = pytest.importorskip(
    "distributed", reason="dask.distributed is not installed (pip install 'mole_jax[distributed]')"
)

import mole_jax  # noqa: E402
from mole_jax._sweep import COLUMNS, SUMMARY_UNITS, flat_members  # noqa: E402
from mole_jax._sweep._distributed import worker_devices  # noqa: E402
from mole_jax.cli import main  # noqa: E402

BASE = {"drive": {"duration": 1.0}, "solver": {"rtol": 1e-4}}
#: Two axes, the first after the second in sorted order: a worker must keep the grid's order.
AXES = {"drive.torque_bar": [0.0, 0.05], "drive.thrust_bar": [1.0, 2.0, 3.0, 4.0, 5.0]}
OPTIONS = {"num_save": 5, "chunk_size": 2}
SWEEP_TOML = """\
[drive]
duration = 1.0
[solver]
rtol = 1e-4
[sweep]
"drive.torque_bar" = [0.0, 0.05]
"drive.thrust_bar" = [1.0, 2.0, 3.0, 4.0, 5.0]
num_save = 5
chunk_size = 2
"""
#: Seconds a process start, or a sweep, may take here before the test fails.
START_S, SWEEP_S = 60.0, 120.0
#: The numeric member variables compared (trajectories and summaries).
COMPARED = (*COLUMNS, *(k for k in SUMMARY_UNITS if k != "num_steps"))

_REFERENCE = """
import json, sys
import numpy as np
import mole_jax
from mole_jax._sweep import flat_members
ds = flat_members(mole_jax.sweep(json.loads(sys.argv[1]), json.loads(sys.argv[2]),
                                 **json.loads(sys.argv[3])))
assert "distributed" not in sys.modules, "the single-process sweep imported distributed"
np.savez(sys.argv[4], **{c: ds[c].values for c in sys.argv[5].split(",")},
         status=ds["status"].values.astype(str))
"""


@pytest.fixture(scope="module")
def reference(tmp_path_factory):
    """The sweep in one process: a fresh one, which must not import distributed."""
    out = tmp_path_factory.mktemp("reference") / "reference.npz"
    args = [json.dumps(BASE), json.dumps(AXES), json.dumps(OPTIONS), str(out), ",".join(COMPARED)]
    subprocess.run([sys.executable, "-c", _REFERENCE, *args], check=True, timeout=START_S)
    with np.load(out) as f:
        return {k: f[k] for k in f.files}


def _assert_same(ds, reference) -> None:
    flat = flat_members(ds)
    np.testing.assert_array_equal(flat["status"].values.astype(str), reference["status"])
    for c in COMPARED:
        np.testing.assert_allclose(flat[c].values, reference[c], rtol=0, atol=1e-12, err_msg=c)


def _cli_sweep(tmp_path, name, *dask_args) -> xr.Dataset:
    """``mole-jax sweep`` with ``dask_args``: its sweep.nc."""
    toml = tmp_path / "sweep.toml"
    toml.write_text(SWEEP_TOML)
    out = tmp_path / name
    assert main(["sweep", str(toml), "--out", str(out), "--quiet", *dask_args]) == 0
    assert (out / "sweep.zarr").is_dir()
    return xr.load_dataset(out / "sweep.nc")


def _bounded(fn):
    """``fn()`` started in a thread: `_join` waits for it, failing the test past a time."""
    outcome = {}

    def target():
        try:
            outcome["value"] = fn()
        except BaseException as e:  # noqa: BLE001  (re-raised in the test's thread)
            outcome["error"] = e

    thread = threading.Thread(target=target, daemon=True)
    thread.start()
    return thread, outcome


def _join(thread, outcome, timeout: float, what: str):
    thread.join(timeout)
    assert not thread.is_alive(), f"{what} did not finish within {timeout:.0f} s"
    if "error" in outcome:
        raise outcome["error"]
    return outcome["value"]


def _wait_for(predicate, timeout: float, what: str) -> None:
    end = time.monotonic() + timeout
    while not predicate():
        if time.monotonic() > end:
            raise AssertionError(f"timed out after {timeout:.0f} s waiting for {what}")
        time.sleep(0.05)


# A worker preload (`dask worker --preload`): logs every chunk task this worker starts to
# MJ_TEST_DIR/tasks.log and, once MJ_TEST_DIR/arm exists, in the worker whose MJ_TEST_ROLE
# is "victim" lets one chunk task run and blocks the next (MJ_TEST_DIR/blocked then names
# its chunk) until the test kills the process; the other worker then takes 0.2 s per task,
# so that the victim surely gets a second one. Dask may import a preload twice (the file,
# then its copy): the original task function is kept on the module the first time.
_PRELOAD = """\
import os, pathlib, time
from mole_jax._sweep import _store

real = _store.__dict__.setdefault("mj_test_original", _store.run_chunk_task)
root = pathlib.Path(os.environ["MJ_TEST_DIR"])
victim = os.environ.get("MJ_TEST_ROLE") == "victim"
armed_calls = []

def log(*words):
    with open(root / "tasks.log", "a") as f:
        f.write(" ".join(map(str, words)) + "\\n")

def run_chunk_task(spec_json, options, chunk_index, store_path):
    log("start", chunk_index, os.getpid())
    if (root / "arm").exists():
        armed_calls.append(chunk_index)
        if victim and len(armed_calls) == 2:
            (root / "blocked").write_text(str(chunk_index))
            time.sleep(600)
        if not victim:
            time.sleep(0.2)
    stats = real(spec_json, options, chunk_index, store_path)
    log("done", chunk_index, os.getpid(), stats["members"])
    return stats

_store.run_chunk_task = run_chunk_task
"""


def _tasks(root: pathlib.Path, event: str) -> list[tuple[int, ...]]:
    """(chunk, worker pid[, members written]) of every chunk task started or done."""
    path = root / "tasks.log"
    lines = path.read_text().splitlines() if path.exists() else []
    return [tuple(map(int, w[1:])) for w in map(str.split, lines) if w[0] == event]


def _computed(root: pathlib.Path) -> list[tuple[int, int]]:
    """(chunk, worker pid) of every chunk task that ran its chunk and wrote it (a task
    that finds its chunk already in the store writes nothing: Dask runs a task again when
    the worker holding its result is lost before the client fetched it)."""
    return [(i, pid) for i, pid, members in _tasks(root, "done") if members > 0]


def test_scheduler_and_two_workers_killed_worker(tmp_path, reference):
    """(a) ``--scheduler`` with a ``dask scheduler`` and two ``dask worker`` processes
    equals the single-process sweep; (b) a worker SIGKILLed mid-sweep, in its second chunk,
    costs only that chunk, which the other worker runs again."""
    root = tmp_path / "cluster"
    root.mkdir()
    (root / "preload.py").write_text(_PRELOAD)
    procs: dict[str, subprocess.Popen] = {}
    logs = []

    def start(name, args, **env):
        log = open(root / f"{name}.log", "w")  # noqa: SIM115  (closed in finally)
        logs.append(log)
        procs[name] = subprocess.Popen(
            [sys.executable, "-m", "dask", *args],
            stdout=log,
            stderr=subprocess.STDOUT,
            env={**os.environ, "MJ_TEST_DIR": str(root), **env},
        )

    try:
        sched_file = root / "scheduler.json"
        start(
            "scheduler",
            ["scheduler", "--host", "127.0.0.1", "--port", "0", "--no-dashboard",
             "--dashboard-address", "127.0.0.1:0", "--scheduler-file", str(sched_file),
             "--idle-timeout", "300"],
        )  # fmt: skip
        _wait_for(sched_file.exists, START_S, "the scheduler's address")
        address = json.loads(sched_file.read_text())["address"]
        assert address.startswith("tcp://127.0.0.1:")
        for name in ("victim", "survivor"):
            start(
                name,
                ["worker", address, "--nthreads", "1", "--no-nanny", "--no-dashboard",
                 "--host", "127.0.0.1", "--death-timeout", "60", "--name", name,
                 "--preload", str(root / "preload.py")],
                MJ_TEST_ROLE=name,
            )  # fmt: skip
        with distributed.Client(address, timeout="30s") as client:
            client.wait_for_workers(2, timeout=START_S)

        # (a) through the CLI: equal to the single-process sweep, each chunk run once.
        ds = _join(
            *_bounded(lambda: _cli_sweep(tmp_path, "a", "--scheduler", address)),
            SWEEP_S,
            "the sweep on the scheduler",
        )
        _assert_same(ds, reference)
        num_chunks = json.loads(ds.attrs["memory"])["num_chunks"]
        assert num_chunks >= 3
        assert sorted(i for i, _ in _computed(root)) == list(range(num_chunks))
        assert len(_tasks(root, "start")) == num_chunks

        # (b) the victim is killed once it is in its second chunk task.
        (root / "tasks.log").unlink()
        (root / "arm").touch()
        sweep = _bounded(
            lambda: mole_jax._sweep.prepare(BASE, AXES, **OPTIONS).run(
                store=tmp_path / "b.zarr", scheduler=address
            )
        )
        blocked = root / "blocked"
        _wait_for(lambda: blocked.exists() or not sweep[0].is_alive(), SWEEP_S, "a blocked task")
        assert blocked.exists(), f"the victim never started a second chunk: {_computed(root)}"
        procs["victim"].send_signal(signal.SIGKILL)
        procs["victim"].wait(timeout=START_S)
        ds = _join(*sweep, SWEEP_S, "the sweep after a worker was killed")
        _assert_same(ds, reference)
        killed = int(blocked.read_text())
        victim, survivor = procs["victim"].pid, procs["survivor"].pid
        assert (killed, victim) in _tasks(root, "start")
        computed = _computed(root)
        # Each chunk was computed and written once: the killed one by the survivor.
        assert sorted(i for i, _ in computed) == list(range(num_chunks)), computed
        assert (killed, survivor) in computed
    finally:
        for p in procs.values():
            if p.poll() is None:
                p.kill()
        for p in procs.values():
            p.wait(timeout=START_S)
        for log in logs:
            log.close()


def test_local_cluster(tmp_path, reference):
    """(c) ``--workers 2`` (here through `Sweep.run`, which the CLI calls with it; the CLI
    itself costs a second to plot): a local cluster of two worker processes gives the same
    sweep."""
    sw = mole_jax._sweep.prepare(BASE, AXES, **OPTIONS)
    run = _bounded(lambda: sw.run(store=tmp_path / "c.zarr", workers=2))
    ds = _join(*run, SWEEP_S, "the sweep on a local cluster")
    _assert_same(ds, reference)
    timing = json.loads(ds.attrs["timing"])
    assert timing["prepare_s"] == sw.prepare_s > 0 and timing["chunks"] == sw.num_chunks


@pytest.mark.parametrize(
    "args, error",
    [
        (["--workers", "2", "--scheduler", "tcp://127.0.0.1:1"], "not allowed with"),
        (["--workers", "0"], "must be a positive integer"),
    ],
)
def test_cli_dask_arguments(tmp_path, capsys, args, error):
    with pytest.raises(SystemExit) as e:
        main(["sweep", str(tmp_path / "sweep.toml"), *args])
    assert e.value.code == 2 and error in capsys.readouterr().err


def test_worker_devices_divide_the_chunk():
    """A local worker's share of the cores, as a divisor of the chunk size (so its
    `prepare` keeps the client's chunks)."""
    assert worker_devices(cores=2, workers=2, chunk_size=2) == 1
    assert worker_devices(cores=8, workers=2, chunk_size=256) == 4
    assert worker_devices(cores=8, workers=2, chunk_size=6) == 3
    assert worker_devices(cores=2, workers=4, chunk_size=7) == 1
