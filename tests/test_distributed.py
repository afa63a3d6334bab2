"""Sweeps on Dask: a real scheduler and two workers on loopback, a worker killed mid-sweep,
a local cluster, the same over TLS with temporary certificates (a client without them
refused); each equal, member by member, to the sweep in one process (which does not
import dask). A plain scheduler off loopback gets a warning.

Every process here listens on 127.0.0.1 only, is bounded in time and is ended in a
``finally``. One cheap open-loop sweep (1 s simulated, ``rtol = 1e-4``, 5 saved states,
chunks of 2) serves every test, so each worker process compiles once.
"""

import asyncio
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
from mole_jax._sweep._distributed import exposure, worker_devices  # noqa: E402
from mole_jax.cli import main  # noqa: E402

#: Compiles or runs long: left out of the quick tier (tests/conftest.py).
pytestmark = pytest.mark.slow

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

mole_jax.setup()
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
from mole_jax._sweep import _distributed

real = _distributed.__dict__.setdefault("mj_test_original", _distributed.run_chunk_task)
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

_distributed.run_chunk_task = run_chunk_task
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


def _certificates(root: pathlib.Path) -> dict[str, pathlib.Path]:
    """A temporary self-signed certificate and its key, in files: the CA of every role
    (scheduler, workers, client), as `Security.temporary` makes it for one cluster."""
    sec = distributed.security.Security.temporary()
    files = {"ca": root / "ca.pem", "cert": root / "cert.pem", "key": root / "key.pem"}
    files["ca"].write_text(sec.tls_ca_file)
    files["cert"].write_text(sec.tls_client_cert)
    files["key"].write_text(sec.tls_client_key)
    files["key"].chmod(0o600)
    return files


async def _connect_once(address: str, security) -> None:
    """Open and close one Dask connection to ``address`` (`distributed.comm.connect`)."""
    from distributed.comm import connect

    args = security.get_connection_args("client") if security is not None else {}
    comm = await connect(address, timeout="5s", **args)
    await comm.close()


def test_tls_scheduler_and_two_workers(tmp_path, reference, capsys):
    """(d) A ``tls://`` scheduler and two workers with temporary certificates: the sweep
    through ``--scheduler tls://... --tls-ca-file --tls-cert --tls-key`` equals the
    single-process one; a connection with a certificate the scheduler's CA did not sign,
    or in plain TCP, is refused, and so is the CLI without the certificate options (one
    line, exit 2)."""
    root = tmp_path / "tls"
    root.mkdir()
    certs = _certificates(root)
    tls = ["--tls-ca-file", str(certs["ca"]), "--tls-cert", str(certs["cert"]),
           "--tls-key", str(certs["key"])]  # fmt: skip
    procs, logs = [], []

    def start(name, args):
        log = open(root / f"{name}.log", "w")  # noqa: SIM115  (closed in finally)
        logs.append(log)
        cmd = [sys.executable, "-m", "dask", *args]
        procs.append(subprocess.Popen(cmd, stdout=log, stderr=subprocess.STDOUT))

    try:
        sched_file = root / "scheduler.json"
        start(
            "scheduler",
            ["scheduler", "--protocol", "tls", "--host", "127.0.0.1", "--port", "0",
             "--no-dashboard", "--dashboard-address", "127.0.0.1:0", "--scheduler-file",
             str(sched_file), "--idle-timeout", "300", *tls],
        )  # fmt: skip
        _wait_for(sched_file.exists, START_S, "the scheduler's address")
        address = json.loads(sched_file.read_text())["address"]
        assert address.startswith("tls://127.0.0.1:")
        for name in ("w1", "w2"):
            start(
                name,
                ["worker", address, "--nthreads", "1", "--no-nanny", "--no-dashboard",
                 "--host", "127.0.0.1", "--death-timeout", "60", "--name", name, *tls],
            )  # fmt: skip
        security = distributed.security.Security(
            tls_ca_file=str(certs["ca"]), tls_client_cert=str(certs["cert"]),
            tls_client_key=str(certs["key"]), require_encryption=True,
        )  # fmt: skip
        with distributed.Client(address, timeout="30s", security=security) as client:
            client.wait_for_workers(2, timeout=START_S)

        # Refused: a certificate the scheduler's CA did not sign, and plain TCP to the TLS
        # port (at the connection itself, without a Client's event-loop thread).
        stranger = distributed.security.Security.temporary()
        for where, sec in [(address, stranger), (address.replace("tls://", "tcp://"), None)]:
            with pytest.raises((OSError, TimeoutError)):
                asyncio.run(_connect_once(where, sec))
        asyncio.run(_connect_once(address, security))  # the right one is let in
        # And the command line without the certificate: one line, exit 2.
        toml = tmp_path / "sweep.toml"
        toml.write_text(SWEEP_TOML)
        refused = ["sweep", str(toml), "--out", str(tmp_path / "refused"), "--quiet"]
        assert main([*refused, "--scheduler", address]) == 2
        err = capsys.readouterr().err.strip()
        assert len(err.splitlines()) == 1 and "could not connect" in err, err
        assert "--tls-ca-file" in err

        ds = _join(
            *_bounded(lambda: _cli_sweep(tmp_path, "d", "--scheduler", address, *tls)),
            SWEEP_S,
            "the sweep on the TLS scheduler",
        )
        _assert_same(ds, reference)
        assert "warning" not in capsys.readouterr().err
    finally:
        for p in procs:
            if p.poll() is None:
                p.kill()
        for p in procs:
            p.wait(timeout=START_S)
        for log in logs:
            log.close()


@pytest.mark.parametrize("security", [None, True], ids=["tcp", "tls"])
def test_local_cluster(tmp_path, reference, security):
    """(c) ``--workers 2`` (here through `Sweep.run`, which the CLI calls with it; the CLI
    itself costs a second to plot): a local cluster of two worker processes gives the same
    sweep; with ``security=True`` (``--tls``) over TLS, with temporary certificates."""
    sw = mole_jax._sweep.prepare(BASE, AXES, **OPTIONS)
    run = _bounded(lambda: sw.run(store=tmp_path / "c.zarr", workers=2, security=security))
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


@pytest.mark.parametrize(
    "args, error",
    [
        (["--workers", "2", "--tls-ca-file", "ca.pem"], "are for --scheduler"),
        (["--scheduler", "tls://127.0.0.1:1", "--tls"], "is for --workers"),
        (["--scheduler", "tcp://127.0.0.1:1", "--tls-ca-file", "x"], "need a tls:// scheduler"),
        (["--scheduler", "tls://127.0.0.1:1", "--tls-ca-file", "nowhere.pem"], "no such file"),
        (["--tls"], "are for --workers (--tls) or --scheduler"),
    ],
)
def test_cli_tls_arguments(tmp_path, capsys, args, error):
    """TLS options that do not fit: one line, exit 2, before any work."""
    (tmp_path / "sweep.toml").write_text(SWEEP_TOML)
    (tmp_path / "x").write_text("")
    args = [str(tmp_path / a) if a.endswith(".pem") or a == "x" else a for a in args]
    out = tmp_path / "out"
    assert main(["sweep", str(tmp_path / "sweep.toml"), "--out", str(out), *args]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and error in err, err
    assert not out.exists()


def test_plain_scheduler_off_loopback_is_warned_about(tmp_path, capsys):
    assert exposure("tcp://10.1.2.3:8786") is not None
    assert exposure("10.1.2.3:8786") is not None  # Dask's default protocol: tcp
    for safe in ("tcp://127.0.0.1:8786", "tcp://localhost:8786", "tcp://[::1]:8786",
                 "tls://10.1.2.3:8786", "inproc://1.2.3.4/5/6"):  # fmt: skip
        assert exposure(safe) is None, safe
    # On the command line, before any work: here the sweep file is bad, so nothing runs.
    (tmp_path / "bad.toml").write_text('[sweep]\n"plan.radus" = [1.0]\n')
    argv = ["sweep", str(tmp_path / "bad.toml"), "--scheduler", "tcp://10.1.2.3:8786",
            "--out", str(tmp_path / "out")]  # fmt: skip
    assert main(argv) == 2
    warning, error = capsys.readouterr().err.strip().splitlines()
    assert warning.startswith("warning: --scheduler tcp://10.1.2.3:8786 is plain TCP")
    assert "anyone who can reach" in warning and "run code as you" in warning
    assert "plan.radus" in error


def test_worker_devices_divide_the_chunk():
    """A local worker's share of the cores, as a divisor of the chunk size (so its
    `prepare` keeps the client's chunks)."""
    assert worker_devices(cores=2, workers=2, chunk_size=2) == 1
    assert worker_devices(cores=8, workers=2, chunk_size=256) == 4
    assert worker_devices(cores=8, workers=2, chunk_size=6) == 3
    assert worker_devices(cores=2, workers=4, chunk_size=7) == 1
