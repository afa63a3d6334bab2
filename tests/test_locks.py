"""One writer per output, with real processes: a second ``mole-jax sweep --resume`` of a
store another one is writing is refused (exit 2, naming the holder's PID) and the store
stays correct; ``simulate --force`` into a folder another run holds is refused and writes
nothing; a lock file left by a killed run is taken over, and the takeover is reported.

A run holds its lock from the start of the command to its end. To catch a run while it
holds its lock, whatever the machine's speed, the holder is stopped (SIGSTOP) once its lock
file names it, and continued after the second writer has been refused. The sweeps are
`test_store`'s (open loop, chunks of two), so this process compiles one chunk function.
"""

import json
import os
import signal
import socket
import subprocess
import sys
import time

import pytest
import xarray as xr
from test_store import GRID, _file, _same

from mole_jax import _sweep
from mole_jax._lock import LockedError, hold, lock_path
from mole_jax.cli import main

#: A one-second open-loop run: the cheapest real simulation.
QUICK = "[drive]\nthrust = 5.0\nduration = 1.0\n"
#: Seconds a process may take to take its lock, or to finish, before the test fails.
START_S, RUN_S = 120.0, 300.0


def _command(*args) -> list[str]:
    return [sys.executable, "-m", "mole_jax", *args]


def _started(args, out) -> subprocess.Popen:
    """``mole-jax ARGS`` in a process, returned once it holds the lock of ``out``."""
    proc = subprocess.Popen(
        _command(*args), stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True
    )
    file = lock_path(out)
    deadline = time.monotonic() + START_S
    while True:
        try:
            if json.loads(file.read_text()).get("pid") == proc.pid:
                return proc
        except (OSError, ValueError):
            pass
        if proc.poll() is not None:
            raise AssertionError(f"exited {proc.returncode}: {proc.communicate()[1][-2000:]}")
        assert time.monotonic() < deadline, "the first run never took its lock"
        time.sleep(0.01)


def _finish(proc: subprocess.Popen) -> tuple[int, str, str]:
    try:
        out, err = proc.communicate(timeout=RUN_S)
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.communicate()
        raise
    return proc.returncode, out, err


@pytest.mark.slow
def test_a_second_resume_of_a_store_is_refused(tmp_path, capsys):
    f = _file(tmp_path, GRID)
    out = tmp_path / "out"
    assert main(["sweep", f, "--out", str(out), "--quiet"]) == 0
    with xr.open_dataset(out / "sweep.nc") as nc:
        uninterrupted = nc.load()
    capsys.readouterr()
    # Chunk 1 lost: the first --resume has a chunk to write.
    store = out / _sweep.STORE_NAME
    (store / "chunk_done" / "c.1").unlink()

    first = _started(["sweep", f, "--out", str(out), "--resume", "--quiet"], out)
    try:
        first.send_signal(signal.SIGSTOP)
        second = subprocess.run(
            _command("sweep", f, "--out", str(out), "--resume", "--quiet"),
            capture_output=True,
            text=True,
            timeout=RUN_S,
        )
        assert second.returncode == 2, second.stderr[-2000:]
        err = second.stderr.strip()
        assert len(err.splitlines()) == 1 and "Traceback" not in err, err
        assert err.startswith(f"mole-jax sweep: error: --resume: the sweep store in {out}")
        assert f"PID {first.pid} on host {socket.gethostname()}" in err, err
        assert str(lock_path(out)) in err
    finally:
        first.send_signal(signal.SIGCONT)
    code, _, err = _finish(first)
    assert code == 0, err[-2000:]
    assert not lock_path(out).exists()
    assert _sweep.verify_store(store).clean
    with xr.open_dataset(out / "sweep.nc") as nc:
        _same(nc, uninterrupted)


def test_simulate_force_into_a_folder_another_run_holds(tmp_path, capsys):
    config = tmp_path / "quick.toml"
    config.write_text(QUICK)
    out = tmp_path / "out"
    out.mkdir()
    (out / "trajectory.csv").write_text("previous")
    first = _started(["simulate", str(config), "--out", str(out), "--force", "--quiet"], out)
    try:
        first.send_signal(signal.SIGSTOP)
        assert main(["simulate", str(config), "--out", str(out), "--force", "--quiet"]) == 2
        err = capsys.readouterr().err.strip()
        assert len(err.splitlines()) == 1, err
        assert err.startswith(f"mole-jax simulate: error: --out {out} is being written by")
        assert f"PID {first.pid} on host {socket.gethostname()} (mole-jax simulate" in err
        # Refused before any work: the folder is as the holder left it so far.
        assert [p.name for p in out.iterdir()] == ["trajectory.csv"]
        assert (out / "trajectory.csv").read_text() == "previous"
    finally:
        first.send_signal(signal.SIGCONT)
    code, _, err = _finish(first)
    assert code == 0, err[-2000:]
    assert (out / "trajectory.csv").read_text().startswith("t,x,y,")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["out", "quick.toml"]


def test_a_killed_run_s_lock_is_taken_over_and_reported(tmp_path, capsys):
    config = tmp_path / "quick.toml"
    config.write_text(QUICK)
    out = tmp_path / "out"
    first = _started(["simulate", str(config), "--out", str(out), "--quiet"], out)
    first.send_signal(signal.SIGKILL)
    _finish(first)
    assert lock_path(out).is_file()  # left behind: the kernel released the lock itself
    assert main(["simulate", str(config), "--out", str(out), "--quiet"]) == 0
    err = capsys.readouterr().err
    (line,) = [w for w in err.splitlines() if "stale lock" in w]
    assert line.startswith(f"mole-jax simulate: took over the stale lock {lock_path(out)}")
    assert f"PID {first.pid} on host {socket.gethostname()}" in line
    assert line.endswith("no longer running"), line
    assert (out / "summary.json").is_file()
    assert not lock_path(out).exists()


def test_lock_file_is_replaced_safely(tmp_path):
    """Within one process: a second hold of a held path is refused, a released lock
    deletes its file (and the folders it made), and the next hold is clean."""
    target = tmp_path / "a" / "b" / "out"
    with hold(target, "mole-jax test") as lock:
        assert lock.took_over is None and lock.file == tmp_path / "a" / "b" / "out.lock"
        with pytest.raises(LockedError, match=f"PID {os.getpid()} on host"):
            hold(target, "mole-jax other")
    assert not (tmp_path / "a").exists()
    with hold(target, "mole-jax test") as lock:
        assert lock.took_over is None


def test_a_default_folder_being_written_is_skipped(tmp_path, monkeypatch):
    """Two runs without ``--out`` in the same second: the second takes the next name."""
    from mole_jax._io import default_out_dir

    monkeypatch.chdir(tmp_path)
    first = default_out_dir("simulate")
    with hold(first, "mole-jax simulate"):
        second = default_out_dir("simulate")
        assert second != first  # in the same second: first's name with a suffix


def test_a_store_written_from_python_is_locked(tmp_path):
    """`Sweep.run(store=...)` locks the store too: a second writer is refused before any
    work (here the holder is another open lock of this process, which flock treats as
    another writer), and a store nobody holds runs and leaves no lock file."""
    from test_store import BASE, CHUNK, NUM_SAVE

    sw = _sweep.prepare(BASE, {"drive.thrust": [3.0, 4.0]}, num_save=NUM_SAVE, chunk_size=CHUNK)
    store = tmp_path / "sweep.zarr"
    with hold(store, "mole-jax test"):
        with pytest.raises(LockedError, match=f"the sweep store {store} is being written"):
            sw.run(store=store)
    assert not store.exists()
    assert sw.run(store=store).attrs["num_failed"] == 0
    assert sorted(p.name for p in tmp_path.iterdir()) == ["sweep.zarr"]
