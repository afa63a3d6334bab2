"""The zarr store of a sweep: streamed results equal the in-memory dataset, a sweep killed
mid-run (SIGKILL, a real subprocess) resumes to the uninterrupted result, unmarked chunks
are redone, another sweep's store is refused, summaries-only keeps the summaries.

Every sweep here has one structure (open loop, ``NUM_SAVE`` saved states, chunks of
``CHUNK``), so this process compiles one chunk function for all of them.
"""

import json
import os
import signal
import subprocess
import sys
import textwrap
import time

import numpy as np
import pytest
import xarray as xr

import mole_jax
from mole_jax import _sweep
from mole_jax.cli import main

NUM_SAVE = 7
CHUNK = 2
BASE = {"drive": {"thrust": 5.0, "duration": 1.0}, "solver": {"rtol": 1e-4}}
GRID = {"drive.thrust": [3.0, 4.0, 5.0], "drive.duration": [0.5, 1.0, 2.0]}
ZIP = {"drive.thrust": [3.0, 4.0, 6.0], "drive.duration": [2.0, 0.5, 1.0]}
#: Attributes that differ from run to run.
_RUN_ATTRS = ("timing", "memory")


def _sweep_of(axes, mode="grid", **kw):
    return mole_jax.sweep(BASE, axes, mode=mode, num_save=NUM_SAVE, chunk_size=CHUNK, **kw)


def _same(a: xr.Dataset, b: xr.Dataset, *, tol: float = 0.0) -> None:
    """Same variables, dimensions, coordinates, attributes and values (to ``tol``)."""
    a, b = a.load(), b.load()
    assert sorted(a.variables) == sorted(b.variables)
    assert dict(a.sizes) == dict(b.sizes)
    for k in a.attrs.keys() | b.attrs.keys():
        if k not in _RUN_ATTRS:
            assert a.attrs.get(k) == b.attrs.get(k), k
    for name in a.variables:
        va, vb = a[name], b[name]
        assert va.dims == vb.dims and va.attrs == vb.attrs, name
        if va.dtype.kind in "fc":
            np.testing.assert_allclose(va.values, vb.values, rtol=tol, atol=tol, err_msg=name)
        else:  # text: object arrays, or fixed-width ones from a netCDF file
            assert va.dtype == vb.dtype or {va.dtype.kind, vb.dtype.kind} == {"O", "U"}, name
            np.testing.assert_array_equal(va.values, vb.values, err_msg=name)


@pytest.fixture(scope="module")
def grid():
    return _sweep_of(GRID)


@pytest.mark.slow
def test_streamed_grid_equals_in_memory(grid, tmp_path):
    streamed = _sweep_of(GRID, store=tmp_path / "sweep.zarr")
    assert streamed["x"].dims == ("drive.thrust", "drive.duration", "progress")
    # Lazy: a selection reads only its members' rows, in member order.
    one = streamed["x"].isel({"drive.thrust": 2, "drive.duration": slice(None, None, -1)})
    np.testing.assert_array_equal(
        one.values, grid["x"].isel({"drive.thrust": 2, "drive.duration": slice(None, None, -1)})
    )
    _same(streamed, grid)
    assert list(streamed.variables) == list(grid.variables)
    assert streamed.attrs["lockstep_efficiency"] == grid.attrs["lockstep_efficiency"]
    # Run again over it: the old store is renamed aside and removed in a thread, as is
    # one a killed process left half removed; none is left once the run has returned.
    stale = tmp_path / ".sweep.zarr.old-killed"
    (stale / "x" / "c").mkdir(parents=True)
    (stale / "x" / "c" / "0").write_bytes(b"old")
    again = _sweep_of(GRID, store=tmp_path / "sweep.zarr")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["sweep.zarr"]
    _same(again, grid)


def test_raw_chunk_files_are_zarrs_own(grid, tmp_path):
    """The numeric variables' chunks are written without zarr (`_zarr_raw.RawArray`): each
    file holds exactly the bytes zarr itself writes for the same rows (a full chunk, the
    padded edge chunk, an int summary), an all-NaN chunk is not stored, as in zarr, and
    an array zarr compresses is left to zarr."""
    import zarr

    from mole_jax._sweep._zarr_raw import RawArray

    path = tmp_path / "sweep.zarr"
    _sweep_of(GRID, store=path)
    g = zarr.open_group(path, mode="r")
    twin = zarr.open_group(tmp_path / "twin.zarr", mode="w", zarr_format=3)
    compared = 0
    for name in ("x", "num_steps", "final_x", "e_axial"):
        a = g[name]
        assert RawArray.of(path / name) is not None, name
        sep = a.metadata.chunk_key_encoding.separator
        assert sep == "."  # flat keys: no folder per chunk
        b = twin.create_array(name, shape=a.shape, chunks=a.chunks, dtype=a.dtype,
                              fill_value=a.metadata.fill_value, compressors=None,
                              chunk_key_encoding={"name": "default", "separator": sep})  # fmt: skip
        b[:] = a[:]
        for chunk in range(-(-a.shape[0] // a.chunks[0])):  # the last one is an edge chunk
            key = sep.join(["c", str(chunk), *["0"] * (a.ndim - 1)])
            ours, theirs = path / name / key, tmp_path / "twin.zarr" / name / key
            assert ours.exists() == theirs.exists(), (name, key)
            if ours.exists():
                assert ours.read_bytes() == theirs.read_bytes(), (name, key)
                compared += 1
    assert not list((path / "e_axial").glob("c*"))  # open loop: no tracking error, no file
    assert compared == 3 * 5  # x, num_steps, final_x: 5 chunks each
    # The text variables (``vlen-utf8``) and the chunk flags are written raw too.
    for name in ("status", "warnings", "chunk_done"):
        a = g[name]
        assert RawArray.of(path / name) is not None, name
        b = twin.create_array(name, shape=a.shape, chunks=a.chunks, dtype=a.dtype,
                              fill_value=a.metadata.fill_value, compressors=None,
                              chunk_key_encoding={"name": "default", "separator": "."})  # fmt: skip
        b[:] = a[:]
        mine = sorted(f.name for f in (path / name).glob("c*"))
        assert mine == sorted(f.name for f in (tmp_path / "twin.zarr" / name).glob("c*"))
        for key in mine:
            assert (path / name / key).read_bytes() == (
                tmp_path / "twin.zarr" / name / key
            ).read_bytes()
    assert len(list((path / "status").glob("c*"))) == 5  # "ok": every chunk stored
    assert not list((path / "warnings").glob("c*"))  # no warnings: all fill, none stored
    assert set(g["status"][:]) == {"ok"} and g["chunk_done"][:].all()
    # Text of every kind, an edge chunk and an all-fill one, against zarr's own files.
    texts = np.array(["ok", "héllo, ünïcode ✓", "x" * 300, "", "", "", "last"], dtype=object)
    for store in ("ours.zarr", "zarrs.zarr"):
        t = zarr.open_group(tmp_path / store, mode="w", zarr_format=3).create_array(
            "t", shape=(7,), chunks=(3,), dtype=str, fill_value="", compressors=None,
            chunk_key_encoding={"name": "default", "separator": "."})  # fmt: skip
        if store == "zarrs.zarr":
            t[:] = texts
            continue
        raw = RawArray.of(tmp_path / store / "t")
        assert raw is not None
        for chunk in range(3):
            assert raw.write(chunk, 3 * chunk, texts[3 * chunk : 3 * chunk + 3])
        assert not raw.write(0, 1, texts[1:4])  # not a whole chunk: left to zarr
        np.testing.assert_array_equal(np.asarray(t[:], dtype=object), texts)
    assert not (tmp_path / "zarrs.zarr" / "t" / "c.1").exists()  # all fill: not stored
    assert not (tmp_path / "ours.zarr" / "t" / "c.1").exists()
    for key in ("c.0", "c.2"):  # c.2: the edge chunk, padded with fill
        assert (tmp_path / "ours.zarr" / "t" / key).read_bytes() == (
            tmp_path / "zarrs.zarr" / "t" / key
        ).read_bytes(), key
    # A store made with zarr's ``c/i/j`` keys (an older template) is written as zarr
    # would, in row blocks (as the devices hold them) or whole.
    x = np.asarray(g["x"][: g["x"].chunks[0]])
    for blocks in ([x], [x[:1], x[1:]]):
        nested = zarr.open_group(tmp_path / "nested.zarr", mode="w", zarr_format=3)
        c = nested.create_array("x", shape=g["x"].shape, chunks=g["x"].chunks, dtype="float64",
                                fill_value=np.nan, compressors=None)  # fmt: skip
        raw = RawArray.of(tmp_path / "nested.zarr" / "x")
        assert raw is not None and raw.write(0, 0, blocks)
        written = (tmp_path / "nested.zarr" / "x" / "c" / "0" / "0").read_bytes()
        assert written == (tmp_path / "twin.zarr" / "x" / "c.0.0").read_bytes()
        np.testing.assert_array_equal(c[: len(x)], x)
    twin.create_array("packed", shape=(4,), chunks=(2,), dtype="float64")
    assert RawArray.of(tmp_path / "twin.zarr" / "packed") is None  # zstd: zarr's


def test_streamed_zip_and_summary_csv_equal_in_memory(tmp_path):
    mem = _sweep_of(ZIP, mode="zip")
    sw = _sweep.prepare(BASE, ZIP, mode="zip", num_save=NUM_SAVE, chunk_size=CHUNK)
    streamed = sw.run(store=tmp_path / "sweep.zarr")
    assert streamed["x"].dims == ("member", "progress")
    _same(streamed, mem)
    _sweep.write_summary_csv(mem, tmp_path / "mem.csv")
    _sweep.write_summary_csv(streamed, tmp_path / "store.csv", block=2)
    assert (tmp_path / "store.csv").read_text() == (tmp_path / "mem.csv").read_text()
    # From the store without xarray (what the command line writes for large sweeps).
    store = sw.run_to_store(tmp_path / "again.zarr")
    store.write_summary_csv(tmp_path / "store2.csv", block=2)
    assert (tmp_path / "store2.csv").read_text() == (tmp_path / "mem.csv").read_text()
    # Read back from the store alone (as a resumed run whose chunks another process
    # wrote), not from what this process held: the same dataset.
    reopened = _sweep.open_store(tmp_path / "sweep.zarr", sw, resume=True)
    assert not reopened._held_rows.any()
    _same(reopened.finish(json.loads(streamed.attrs["timing"]), {}), mem)


NO_XARRAY = """
import json, sys
import mole_jax
from mole_jax import _sweep
mole_jax.setup()
sw = _sweep.prepare(json.loads(sys.argv[1]), json.loads(sys.argv[2]), mode="zip", num_save=7,
                    chunk_size=2)
store = sw.run_to_store(sys.argv[3])
store.write_summary_csv(sys.argv[4])
print(json.dumps({"xarray": "xarray" in sys.modules, "failed": store.attrs["num_failed"]}))
"""


def test_a_store_and_its_summary_csv_without_xarray(tmp_path):
    """`Sweep.run_to_store` and `SweepStore.write_summary_csv` never import xarray (0.8-1.2
    s of a large sweep's command line, which writes no dataset file); a real subprocess,
    as a fresh command line starts."""
    env = {**os.environ, "JAX_ENABLE_X64": "1"}
    args = [json.dumps(BASE), json.dumps(ZIP), str(tmp_path / "s.zarr"), str(tmp_path / "s.csv")]
    done = subprocess.run([sys.executable, "-c", NO_XARRAY, *args], env=env,
                          capture_output=True, text=True, timeout=300)  # fmt: skip
    assert done.returncode == 0, done.stderr[-2000:]
    assert json.loads(done.stdout.strip().splitlines()[-1]) == {"xarray": False, "failed": 0}
    _sweep.write_summary_csv(_sweep_of(ZIP, mode="zip"), tmp_path / "mem.csv")
    assert (tmp_path / "s.csv").read_text() == (tmp_path / "mem.csv").read_text()


def test_raw_writer_is_checked_against_this_zarr():
    """The store writes chunk files itself (`_zarr_raw`) only under a zarr release whose
    own files it was checked to reproduce; under another it writes through zarr's API.
    This fails on a zarr release not yet checked, so that it is checked, not skipped."""
    from mole_jax._sweep import _zarr_raw

    version = _zarr_raw.zarr_version()
    assert _zarr_raw.checked(version), (
        f"zarr {version} is not in mole_jax._sweep._zarr_raw.CHECKED_ZARR "
        f"{_zarr_raw.CHECKED_ZARR}: sweep stores are written through zarr's API (correct, "
        "slower). Run tests/test_store.py and tests/test_store_faults.py under it; if they "
        "pass (test_raw_chunk_files_are_zarrs_own compares the raw writer's files with "
        "zarr's own), add its major.minor to CHECKED_ZARR, else fix _zarr_raw.py"
    )
    assert not _zarr_raw.checked("2.18.3") and not _zarr_raw.checked("99.0.0")


def test_unchecked_zarr_writes_through_its_api(grid, tmp_path, monkeypatch):
    """Under a zarr release the raw writer was not checked against, every chunk goes
    through zarr's public API: the same dataset, and a store that checks clean."""
    from mole_jax._sweep import _zarr_raw

    monkeypatch.setattr(_zarr_raw, "checked", lambda version=None: False)
    path = tmp_path / "sweep.zarr"
    _same(_sweep_of(GRID, store=path), grid)
    assert _zarr_raw.RawArray.of(path / "x") is None
    assert _sweep.verify_store(path).clean


def test_sweep_metrics_equal_run_metrics():
    """A sweep's per-member metrics (a block of members at once) equal, to the bit, those
    `summary.json` reports for each member run alone (None where a sweep has NaN)."""
    from mole_jax._run import OPTIONAL_METRICS, batch_metrics, metrics

    rng = np.random.default_rng(0)
    cols = {c: rng.normal(size=(5, 9)) for c in _sweep.COLUMNS}
    cols["tracking_error"][0] = np.nan  # an open-loop member
    cols["Rc_over_R"][0] = np.nan
    cols["F_over_P"][1, 3] = np.inf
    cols["F"][2] = np.nan
    block = batch_metrics(cols)
    undefined = set()
    for i in range(5):
        one = metrics({c: v[i] for c, v in cols.items()})
        assert list(one) == list(block)
        for k, v in one.items():
            if v is None:
                assert k in OPTIONAL_METRICS and np.isnan(block[k][i]), (i, k)
                undefined.add(k)
            else:
                assert isinstance(v, float) and v == block[k][i], (i, k)
    assert {"max_Rc_over_R", "rms_error", "max_F"} <= undefined  # the cases were exercised


def test_summaries_only(grid, tmp_path):
    mem = _sweep_of(GRID, summaries_only=True)
    streamed = _sweep_of(GRID, summaries_only=True, store=tmp_path / "sweep.zarr")
    for ds in (mem, streamed):
        assert not set(_sweep.COLUMNS) & set(ds.variables)
        assert "progress" not in ds["final_x"].dims
        _same(ds, grid[[v for v in ds.data_vars]])
    assert not (tmp_path / "sweep.zarr" / "x").exists()


def test_unmarked_chunk_is_redone(grid, tmp_path):
    path = tmp_path / "sweep.zarr"
    sw = _sweep.prepare(BASE, GRID, num_save=NUM_SAVE, chunk_size=CHUNK)
    sw.run(store=path)
    # A chunk killed mid-write: garbage in its rows, its done flag never set.
    import zarr

    g = zarr.open_group(path, mode="r+")
    g["x"][2:4] = 1e300
    g["status"][2:4] = "garbage"
    g["chunk_done"][1] = False
    store = _sweep.open_store(path, sw, resume=True)
    assert store.done_chunks() == set(range(sw.num_chunks)) - {1}
    meter = _Steps()
    resumed = sw.run(meter, store=path, resume=True)
    assert meter.steps == [sw.num_chunks]  # only chunk 1 ran
    assert json.loads(resumed.attrs["timing"])["resumed_chunks"] == sw.num_chunks - 1
    _same(resumed, grid)


class _Steps(mole_jax.AbstractProgressMeter):
    def __init__(self):
        self.steps = []

    def init(self, label, total=None, unit=""):
        pass

    def step(self, done, info=""):
        self.steps.append(done)

    def close(self, info=""):
        pass

    def message(self, text):
        pass


def _file(tmp_path, axes: dict, name="sweep.toml") -> str:
    lines = [f'"{k}" = {json.dumps(v)}' for k, v in axes.items()]
    text = (
        textwrap.dedent(f"""\
        [drive]
        thrust = 5.0
        duration = 1.0
        [solver]
        rtol = 1e-4
        [sweep]
        num_save = {NUM_SAVE}
        chunk_size = {CHUNK}
        """)
        + "\n".join(lines)
        + "\n"
    )
    path = tmp_path / name
    path.write_text(text)
    return str(path)


def test_resume_refuses_another_sweep_and_a_missing_store(tmp_path, capsys):
    out = tmp_path / "out"
    sw = _sweep.prepare(_sweep.load_sweep(_file(tmp_path, GRID)))
    sw.run(store=out / _sweep.STORE_NAME)
    other = _file(tmp_path, {**GRID, "drive.thrust": [3.0, 4.5, 5.0]}, name="other.toml")
    assert main(["sweep", other, "--out", str(out), "--resume", "--quiet"]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "holds another sweep" in err, err
    assert main(["sweep", other, "--out", str(tmp_path / "none"), "--resume"]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "no sweep store" in err, err
    # Without --resume a folder holding a store is like any non-empty folder.
    assert main(["sweep", other, "--out", str(out), "--quiet"]) == 2
    assert "not empty" in capsys.readouterr().err


@pytest.mark.slow
def test_killed_sweep_resumes_to_the_uninterrupted_result(tmp_path):
    """SIGKILL a real ``mole-jax sweep`` once its first chunk is marked done, then
    ``--resume``: the result equals an uninterrupted sweep, every member once."""
    axes = {"drive.thrust": list(np.linspace(3.0, 6.0, 8)), "drive.duration": [0.5, 1.0, 2.0]}
    f = _file(tmp_path, axes)
    out = tmp_path / "out"
    cmd = [sys.executable, "-m", "mole_jax", "sweep", f, "--out", str(out), "--quiet"]
    env = {**os.environ, "PYTHONUNBUFFERED": "1"}
    proc = subprocess.Popen(cmd, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    flags = out / _sweep.STORE_NAME / "chunk_done"

    def flagged() -> bool:  # a chunk's flag file, renamed into place (not a partial one)
        return flags.is_dir() and any(not p.name.endswith(".partial") for p in flags.glob("c.*"))

    deadline = time.monotonic() + 120
    while not flagged():
        assert proc.poll() is None, proc.communicate()[1].decode()[-2000:]
        assert time.monotonic() < deadline, "no chunk was marked done"
        time.sleep(0.002)
    proc.send_signal(signal.SIGKILL)
    proc.communicate()  # waits, and closes the pipes
    sw = _sweep.prepare(_sweep.load_sweep(f))
    done = _sweep.open_store(out / _sweep.STORE_NAME, sw, resume=True).done_chunks()
    assert 1 <= len(done) < sw.num_chunks, done
    assert not (out / "summary.csv").exists()

    resumed = subprocess.run(
        [*cmd, "--resume"], env=env, capture_output=True, text=True, timeout=300
    )
    assert resumed.returncode == 0, resumed.stderr[-2000:]
    assert "already in the store" in resumed.stdout
    reference = sw.run()
    store = _sweep.open_store(out / _sweep.STORE_NAME, sw, resume=True)
    assert sorted(store.rows.tolist()) == list(range(sw.size))  # every member once
    with xr.open_dataset(out / "sweep.nc") as nc:
        _same(nc, reference, tol=1e-12)
    _sweep.write_summary_csv(reference, tmp_path / "reference.csv")
    assert (out / "summary.csv").read_text() == (tmp_path / "reference.csv").read_text()
