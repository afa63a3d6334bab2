"""A sweep store's faults, injected into a real finished store: a chunk file cut short, a
byte flipped in another, a third deleted, a flag left without its data. Verification
(`verify_store`, ``mole-jax sweep --verify``) finds each, ``--resume`` redoes exactly
those chunks, and the repaired result equals the uninterrupted one. A store of another
layout (format) is refused; each chunk's files and folders are synced before its flag.

The sweeps are `test_store`'s (one structure, chunks of two), so one compiled chunk
function serves them all.
"""

import json
import os
import re
import warnings

import numpy as np
import pytest
import xarray as xr
from test_store import BASE, CHUNK, GRID, NUM_SAVE, _file, _same, _Steps

from mole_jax import _sweep
from mole_jax._sweep import _store
from mole_jax.cli import main


def _prepared():
    return _sweep.prepare(BASE, GRID, num_save=NUM_SAVE, chunk_size=CHUNK)


def _files(path, chunk: int) -> list:
    """Every data file of chunk ``chunk`` in the store at ``path`` (``x/c.3.0``, ...)."""
    found = []
    for var in sorted(p for p in path.iterdir() if p.is_dir()):
        if var.name in ("chunk_done", _store.CHECKSUMS):
            continue
        found += [f for f in var.glob(f"c.{chunk}*") if f.name.split(".")[1] == str(chunk)]
    return found


def _inject(path) -> dict:
    """The four faults, in chunks 0-3 (of 5); returns the file each names."""
    cut = path / "x" / "c.0.0"
    cut.write_bytes(cut.read_bytes()[:-13])  # cut short mid-value
    flipped = path / "F_over_P" / "c.1.0"
    data = bytearray(flipped.read_bytes())
    data[len(data) // 2] ^= 0x10  # one bit of one byte: still a valid float
    flipped.write_bytes(bytes(data))
    deleted = path / "status" / "c.2"
    deleted.unlink()
    # A flag whose data never reached the disk: no file of chunk 3, nor its record.
    for f in _files(path, 3):
        f.unlink()
    (path / _store.CHECKSUMS / "c.3").unlink()
    assert (path / "chunk_done" / "c.3").is_file()
    return {0: "x/c.0.0", 1: "F_over_P/c.1.0", 2: "status/c.2", 3: f"{_store.CHECKSUMS}/c.3"}


def test_verify_finds_each_fault_and_resume_repairs_them(tmp_path):
    sw = _prepared()
    path = tmp_path / "sweep.zarr"
    uninterrupted = sw.run(store=path).load()
    clean = _sweep.verify_store(path)
    assert clean.clean and clean.verified == list(range(sw.num_chunks))
    named = _inject(path)

    check = _sweep.verify_store(path)
    assert not check.clean and check.missing == []
    assert sorted(check.corrupt) == [0, 1, 2, 3] and check.verified == [4]
    for i, name in named.items():
        assert name in check.corrupt[i], (i, check.corrupt[i])
    assert "bytes" in check.corrupt[0] and "CRC-32" in check.corrupt[1]
    assert "missing" in check.corrupt[2] and "no checksum record" in check.corrupt[3]
    np.testing.assert_array_equal(check.members([0]), sorted(sw.chunks()[0]))

    meter = _Steps()
    resumed = sw.run(meter, store=path, resume=True)
    assert meter.steps == [2, 3, 4, 5]  # chunks 0-3 ran again; chunk 4 was kept
    timing = json.loads(resumed.attrs["timing"])
    assert timing["redone_chunks"] == 4 and timing["verified_chunks"] == 1
    _same(resumed, uninterrupted)  # exactly (tol 0)
    assert _sweep.verify_store(path).clean


@pytest.mark.slow
def test_verify_and_resume_on_the_command_line(tmp_path, capsys):
    f = _file(tmp_path, GRID)
    out = tmp_path / "out"
    assert main(["sweep", f, "--out", str(out), "--quiet"]) == 0
    capsys.readouterr()
    with xr.open_dataset(out / "sweep.nc") as nc:
        uninterrupted = nc.load()
    csv = (out / "summary.csv").read_text()
    assert main(["sweep", "--verify", str(out)]) == 0
    report = capsys.readouterr().out
    assert "5 done and verified, 0 missing, 0 corrupt" in report, report

    named = _inject(out / _sweep.STORE_NAME)
    assert main(["sweep", "--verify", str(out / _sweep.STORE_NAME)]) == 1
    report = capsys.readouterr().out
    assert "1 done and verified, 0 missing, 4 corrupt" in report, report
    for i, name in named.items():
        assert f"corrupt: chunk {i} (members " in report and name in report, (i, report)
    assert "8 member(s) affected" in report and "--resume" in report

    assert main(["sweep", f, "--out", str(out), "--resume"]) == 0
    captured = capsys.readouterr()
    assert "4 chunk(s) failed verification and were run again" in captured.out
    assert "chunk 2 (2 members) is corrupt, redoing it: status/c.2: missing" in captured.err
    assert main(["sweep", "--verify", str(out)]) == 0
    with xr.open_dataset(out / "sweep.nc") as nc:
        _same(nc, uninterrupted)
    assert (out / "summary.csv").read_text() == csv

    # An unfinished store: chunks missing, not corrupt; and a folder with no store.
    (out / _sweep.STORE_NAME / "chunk_done" / "c.4").unlink()
    assert main(["sweep", "--verify", str(out)]) == 1
    report = capsys.readouterr().out
    assert "4 done and verified, 1 missing, 0 corrupt" in report
    assert "missing: chunk(s) 4 (members 8)" in report, report
    assert main(["sweep", "--verify", str(tmp_path)]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "holds no sweep store" in err, err


def test_a_store_of_another_format_is_refused(tmp_path):
    """A store whose recorded layout is not this mole_jax's (`FORMAT`) is neither verified
    nor resumed: one error naming the store and both formats."""
    import zarr

    sw = _prepared()
    path = tmp_path / "sweep.zarr"
    sw.run(store=path)
    g = zarr.open_group(path, mode="r+", use_consolidated=False)
    info = json.loads(g.attrs[_store._INFO])
    g.attrs[_store._INFO] = json.dumps({**info, "format": 1})
    with warnings.catch_warnings():  # zarr's note that consolidation is not in its spec
        warnings.simplefilter("ignore", zarr.errors.ZarrUserWarning)
        zarr.consolidate_metadata(path)
    refused = f"{path} is a sweep store of format 1; this mole_jax reads format 2"
    with pytest.raises(_sweep.StoreError, match=re.escape(refused)):
        _sweep.verify_store(path)
    with pytest.raises(_sweep.StoreError, match=re.escape(refused)):
        sw.run(store=path, resume=True)


def test_each_chunk_is_synced_before_its_flag(tmp_path, monkeypatch):
    """Every file of a chunk and its folders are synced before its flag is written, the
    flag after it (and the checksum record before it); with ``fsync=False``, none."""
    events = []
    sync, write = _store._fsync, _store._RawArray.write

    def fsync(p):
        sync(p)
        events.append(("sync", os.path.normpath(p)))  # once on disk

    def raw_write(self, chunk, start, values):
        done = write(self, chunk, start, values)
        if done:
            events.append(("write", os.path.normpath(done.key)))
        return done

    monkeypatch.setattr(_store, "_fsync", fsync)
    monkeypatch.setattr(_store._RawArray, "write", raw_write)
    sw = _prepared()
    path = tmp_path / "sweep.zarr"
    sw.run(store=path)

    def at(event, start=0) -> int:  # the first index of ``event`` from ``start`` on
        return events.index(event, start)

    first_flag = at(("write", str(path / "chunk_done" / "c.0")))
    for key in (path / "member" / "zarr.json", path / "zarr.json", path):
        assert at(("sync", str(key))) < first_flag, key  # the template, once
    for i in range(sw.num_chunks):
        flag = at(("write", str(path / "chunk_done" / f"c.{i}")))
        record = str(path / _store.CHECKSUMS / f"c.{i}")
        data = [str(f) for f in _files(path, i)]
        assert len(data) >= 10, data
        written = max(at(("write", f)) for f in data)
        synced = max(at(("sync", f)) for f in data)
        assert written < synced < at(("write", record)) < at(("sync", record)) < flag, i
        for folder in {os.path.dirname(f) for f in data}:
            # (Searched from this chunk's syncs on: the chunk before may still be syncing
            # its own when this one's files are written.)
            assert at(("sync", folder), synced) < at(("write", record)), (i, folder)
        assert at(("sync", os.path.dirname(record)), at(("sync", record))) < flag, i
        # The flag is synced too, and its folder.
        assert at(("sync", str(path / "chunk_done" / f"c.{i}")), flag) > flag
        assert at(("sync", str(path / "chunk_done")), flag) > flag
    events.clear()
    sw.run(store=tmp_path / "fast.zarr", fsync=False)
    assert not [e for e in events if e[0] == "sync"]
    assert _sweep.verify_store(tmp_path / "fast.zarr").clean  # checksums either way
