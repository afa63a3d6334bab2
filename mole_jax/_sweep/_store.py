"""Streaming a sweep into a zarr store as it runs: bounded memory, resumable.

`open_store` writes the store's **template** first: every variable of the sweep's dataset
(`mole_jax._sweep._dataset`), allocated with its shape, chunks, dtype and attributes but
no data, plus the dataset's attributes and a hash of the sweep. Members are stored flat
along one ``member`` dimension in the order they run (``Sweep.chunks``): chunk ``i`` of
``chunk_size`` members fills rows ``[i * chunk_size, i * chunk_size + len(chunk))``, and
the zarr chunks along ``member`` are ``chunk_size`` long, so each sweep chunk writes whole
zarr chunks of its own (no two writers ever share one, in one process or on Dask). The
int64 variable ``member`` says which member each row holds (-1: a row no chunk fills).

`SweepStore.write_chunk` writes a finished chunk's trajectories and per-member summaries
into its rows, then sets its flag in the bool array ``chunk_done`` (one zarr chunk per
flag). zarr writes each chunk file whole (a temporary file renamed over it), and the flag
is written after the data, so a process killed mid-chunk leaves that chunk unflagged and
`done_chunks` (hence ``--resume``) runs it again: no chunk is recorded half written.

**Durable, verifiable.** A killed process loses no written file, but a power loss or an
operating-system crash can lose what the kernel had not yet put on disk, in any order: a
flag could survive its data. So before the flag, the chunk's files and their folders are
synced (``fsync``, in threads: the file system then commits them together), and its
checksum record is written (`CHECKSUMS`: the size and CRC-32 of each file, computed from
the bytes as they are written, and which of its files were left unstored as all fill);
the flag is synced after it. The first chunk also syncs the template, which the data is
unreadable without. `verify_store` (``mole-jax sweep --verify``) checks every flagged
chunk's files against its record: a file cut short, altered, missing, or a flag without
its record; ``--resume`` (`SweepStore.repair`) clears the flags of those that fail, so
they run again. ``fsync=False`` (``--no-fsync``) skips the syncing, not the records. A
store of an older mole_jax (format 1) has no records: its chunks are only checked to be
readable and to hold a status for each member, so a flipped byte goes unseen there.

**Raw chunks.** Every variable is stored uncompressed: the numbers and the flags with
zarr's ``bytes`` codec (little-endian), so a chunk file is the chunk's array bytes and
nothing else, the two text variables with ``vlen-utf8`` alone (an item count, then each
item's length and UTF-8 bytes). `write_chunk` writes those files itself (`_RawArray`:
the same key, the same temporary file renamed over it, an all-fill chunk not stored).
The template gives these arrays zarr's flat chunk keys (``c.i.0``, one folder per
array) rather than nested ones (a folder per chunk and array), and a chunk's
trajectories are written from the devices' own row blocks (`_batch.Columns`), so the
writer copies each byte once, into the file. Through zarr's asynchronous pipeline the
~50 variables of a 256-member chunk cost about 75 ms of Python each (3 s for 10,000
members, in a thread that competes with the solve for the cores); written directly, a
few ms. A store whose arrays are encoded otherwise (an older template: compressed text
and flags, compressed summaries) is written through zarr as before.

**Closing.** `SweepStore.close` records the run's timing and memory once every chunk is
flagged, and consolidates the metadata; it needs no xarray, nor does
`SweepStore.write_summary_csv`, so the command line writes a large sweep's
``summary.csv`` without importing it (0.8-1.2 s with pandas and dask). The per-member
variables (a few numbers and two strings a member) of the chunks this process wrote are
also held in memory (`SweepStore.read`): the end of a run reads nothing back from the
chunk files. `SweepStore.dataset` returns the `xarray.Dataset` the in-memory sweep gives
(one dimension per swept key for a grid; variables, units and attributes alike), those
per-member variables in memory and the trajectories read lazily from the store (rows put
back in member order, and reshaped to the grid), so opening a store of a million members
reads no trajectory until asked. `SweepStore.finish` is `close`, then `dataset`.

**Replacing a store.** A new store's path is cleared by renaming the old store aside
(``.sweep.zarr.old-*``) and removing it in a thread while the new template is written;
``close`` waits for it, and the next store made there removes one a killed process left.
"""

import asyncio
import concurrent.futures
import contextlib
import dataclasses
import hashlib
import json
import math
import os
import pathlib
import shutil
import struct
import threading
import time
import uuid
import zlib
from typing import NamedTuple

import numpy as np

from ._dataset import (
    COLUMNS,
    SUMMARY_UNITS,
    TEXT_VARIABLES,
    chunk_summaries,
    coordinate,
    key_attrs,
    lockstep_efficiency,
    member_layout,
    result_attrs,
    summary_csv_sources,
    sweep_attrs,
    variable_attrs,
    write_summary_rows,
)
from ._spec import SweepError, SweepSpec

#: The store's file name in a sweep's output folder.
STORE_NAME = "sweep.zarr"
#: Attribute of the store's group holding what `open_store` checks on resume.
_INFO = "mole_jax_store"
#: 2: each chunk's checksum record (`CHECKSUMS`) is written, and every file synced, before
#: its flag; 1: neither (an older mole_jax), so such a store can be checked for
#: readability only.
_FORMAT = 2
#: The array of per-chunk checksum records: JSON text, one zarr chunk per sweep chunk,
#: ``{"crc32": {file: [bytes, crc] or null}}`` for every file of the chunk (null: none
#: stored, the rows being all fill), written after the chunk's data, before its flag.
CHECKSUMS = "chunk_checksum"


class StoreError(SweepError):
    """A store that cannot be used as asked (none to resume, another sweep's)."""


def spec_to_json(spec: SweepSpec) -> str:
    """The whole specification (base configuration, axes, options) as JSON. The axes are
    a list of ``[key, values]`` pairs: their order is the grid's (its dimensions, and which
    member is which), which ``sort_keys`` would lose."""
    return json.dumps(
        {
            "base": spec.base,
            "axes": [[k, v] for k, v in spec.axes.items()],
            "mode": spec.mode,
            "num_save": spec.num_save,
            "chunk_size": spec.chunk_size,
        },
        sort_keys=True,
    )


def spec_from_json(text: str) -> SweepSpec:
    """The `SweepSpec` of `spec_to_json` (extra keys ignored)."""
    raw = json.loads(text)
    raw["axes"] = dict(raw["axes"])
    names = {f.name for f in dataclasses.fields(SweepSpec)}
    return SweepSpec(**{k: v for k, v in raw.items() if k in names})


def sweep_hash(sw) -> str:
    """A hash of what decides a sweep's results and layout: the spec, the resolved base
    configuration, ``num_save`` and ``chunk_size`` (not the devices: a store may be
    resumed on another machine)."""
    text = json.dumps(
        [spec_to_json(sw.spec), sw.resolved_base, sw.num_save, sw.chunk_size],
        sort_keys=True,
        default=str,
    )
    return hashlib.sha256(text.encode()).hexdigest()


def _rows(sw) -> np.ndarray:
    """``rows[r]``: the member stored in row ``r`` (-1 for none), chunk by chunk."""
    chunks = sw.chunks()
    c = sw.chunk_size
    length = max(i * c + len(index) for i, index in enumerate(chunks))
    rows = np.full(length, -1, dtype=np.int64)
    for i, index in enumerate(chunks):
        rows[i * c : i * c + len(index)] = index
    return rows


class SweepStore:
    """A sweep's zarr store, open for writing chunks; make with `open_store`."""

    def __init__(self, path: pathlib.Path, sweep, group, summaries_only: bool,
                 fsync: bool = True):  # fmt: skip
        self.path = path
        self.sweep = sweep
        self.summaries_only = summaries_only
        #: Sync each chunk's files to disk before its flag (see `write_chunk`).
        self.fsync = fsync
        #: Whether the store records each chunk's checksums (stores of format 2 on).
        self.checksums = (path / CHECKSUMS / "zarr.json").is_file()
        self._synced_template = False
        self._syncer = None  # threads syncing a chunk's files (`_sync`)
        self._sealer = None  # the thread sealing written chunks (`_seal`)
        self._sealing: dict[int, concurrent.futures.Future] = {}
        self._group = group
        self._rows = np.asarray(group["member"][:], dtype=np.int64)
        self._arrays: dict = {}
        self._raws: dict = {}
        self._loop = None  # the event loop of `write_chunk`'s asynchronous writes
        # The per-member variables of the chunks this process wrote, by row (a few numbers
        # a member): the dataset and summary.csv at the end need them all, and reading
        # them back from the store's chunk files cost 0.6 s for 10,000 members.
        self._held: dict[str, np.ndarray] = {}
        self._held_rows = np.zeros(len(self._rows), dtype=bool)
        self._removing = None  # the thread removing the store this one replaced
        self.attrs: dict | None = None  # the dataset's attributes, once `close`d

    @property
    def rows(self) -> np.ndarray:
        """``rows[r]``: the member stored in row ``r`` of every variable (-1: none)."""
        return self._rows.copy()

    def _array(self, name: str):
        if name not in self._arrays:
            self._arrays[name] = self._group[name]
        return self._arrays[name]

    def _raw(self, name: str) -> "_RawArray | None":
        """`_RawArray` of ``name`` where its chunks are raw bytes, else None."""
        if name not in self._raws:
            self._raws[name] = _RawArray.of(self.path / name, self._array(name))
        return self._raws[name]

    @property
    def variables(self) -> tuple[str, ...]:
        """The member variables the store holds, in the dataset's order."""
        per_member = (*SUMMARY_UNITS, *TEXT_VARIABLES)
        return per_member if self.summaries_only else (*COLUMNS, *per_member)

    def done_chunks(self) -> set[int]:
        """The chunks whose results are in the store (flagged after their data)."""
        self.flush()
        return _flagged(self._array("chunk_done"))

    def write_chunk(self, chunk_index: int, index: np.ndarray, result) -> None:
        """Write chunk ``chunk_index`` (members ``index``, its `ChunkResult` ``result``)
        into its rows, then flag it done.

        The flag comes last: after the chunk's files are written (and, where `fsync`,
        synced to disk with their folders, in a thread: see `flush`) and after its
        checksum record, so that a flag read after a crash names a chunk whose data
        reached the disk, and `verify` can tell whether it still holds what was
        written."""
        c = self.sweep.chunk_size
        a = chunk_index * c
        b = a + len(index)
        if not np.array_equal(self._rows[a:b], index):
            raise StoreError(
                f"{self.path}: chunk {chunk_index} holds other members than the sweep's "
                f"chunk {chunk_index} (members {index[:3].tolist()}...)"
            )
        summaries = chunk_summaries(self.sweep, index, result)
        cols = result.columns
        # Trajectories as the devices' row blocks (`Columns`): written without joining.
        parts = {} if self.summaries_only else {k: cols.blocks(k) for k in cols}
        parts.update({k: [v] for k, v in summaries.items()})
        values = {}
        written: list[_Written] = []
        rows = slice(a, b)
        for k, blocks in parts.items():
            raw = self._raw(k)
            done = raw.write(chunk_index, a, blocks) if raw is not None else False
            if done:
                written.append(done)
            else:
                values[k] = blocks[0] if len(blocks) == 1 else np.concatenate(blocks)

        async def put():
            writes = (self._array(k).async_array.setitem(rows, v) for k, v in values.items())
            await asyncio.gather(*writes)

        if values:  # arrays encoded otherwise (an older template): through zarr
            # All of them at once: about half the time of one after another (each write
            # mostly waits on the file system).
            if self._loop is None:
                self._loop = asyncio.new_event_loop()
            self._loop.run_until_complete(put())
            written += [_written_file(self._chunk_file(k, chunk_index)) for k in values]
        for name, v in summaries.items():
            if name not in self._held:
                dtype = object if name in TEXT_VARIABLES else v.dtype
                self._held[name] = np.empty(len(self._rows), dtype=dtype)
            self._held[name][a:b] = v
        self._held_rows[a:b] = True
        if not self.fsync:
            self._seal(chunk_index, written)
            return
        # Sealed (synced, recorded, flagged) in a thread of its own, so that the writer
        # goes on to the next chunk while the disk commits this one: the flag still comes
        # after its data, and `flush` (hence `done_chunks` and `close`) waits for it.
        self._check_sealed()
        for name in ("chunk_done", CHECKSUMS):  # made here: the caches are the writer's
            if name != CHECKSUMS or self.checksums:
                self._raw(name)
        if self._sealer is None:
            self._sealer = concurrent.futures.ThreadPoolExecutor(1, "store-seal")
        self._sealing[chunk_index] = self._sealer.submit(self._seal, chunk_index, written)

    def _seal(self, chunk_index: int, written: list["_Written"]) -> None:
        """Sync chunk ``chunk_index``'s files ``written`` (where `fsync`), record their
        checksums, then flag the chunk done."""
        if self.fsync:
            self._sync(written)
        if self.checksums:
            files = {
                os.path.relpath(w.key, self.path).replace(os.sep, "/"): (
                    None if w.size is None else [w.size, f"{w.crc:08x}"]
                )
                for w in written
            }
            record = np.array([json.dumps({"crc32": files}, sort_keys=True)], dtype=object)
            self._write_one(CHECKSUMS, chunk_index, record)
        self._write_one("chunk_done", chunk_index, np.ones(1, dtype=bool))

    def _check_sealed(self, wait: bool = False) -> None:
        """Forget the chunks sealed; raise the first error of one that failed (naming
        it). ``wait``: wait for every chunk still being sealed first."""
        for i, future in sorted(self._sealing.items()):
            if not (wait or future.done()):
                continue
            del self._sealing[i]
            try:
                future.result()
            except Exception as e:
                raise StoreError(
                    f"{self.path}: chunk {i} could not be flagged done ({type(e).__name__}: {e})"
                ) from e

    def flush(self) -> None:
        """Wait until every chunk written is flagged done (synced: see `write_chunk`)."""
        self._check_sealed(wait=True)

    def _chunk_file(self, name: str, chunk: int) -> str:
        """The file of zarr chunk ``chunk`` (along the first axis) of array ``name``."""
        arr = self._array(name)
        key = arr.metadata.encode_chunk_key((chunk, *[0] * (len(arr.shape) - 1)))
        return os.path.join(self.path, name, *key.split("/"))

    def _write_one(self, name: str, chunk: int, value: np.ndarray) -> None:
        """Write the one-item chunk ``chunk`` of ``name`` (a flag, a checksum record),
        synced to disk where `fsync`."""
        raw = self._raw(name)
        done = raw.write(chunk, chunk, value) if raw is not None else False
        if not done:  # an older template's compressed flags: through zarr
            self._array(name)[chunk] = value[0]
            done = _written_file(self._chunk_file(name, chunk))
        if self.fsync:
            self._sync([done])

    def _sync(self, written: list["_Written"]) -> None:
        """Sync the files ``written`` (those stored) and their folders to disk: in
        threads, so that the file system commits them together rather than one by one.
        The first time, the store's template too (its metadata and coordinates), which
        the chunks' data is useless without."""
        if self._syncer is None:
            self._syncer = concurrent.futures.ThreadPoolExecutor(8, "store-sync")
        files = [w.key for w in written if w.size is not None]
        folders = {os.path.dirname(w.key) for w in written}
        if not self._synced_template:
            template, template_folders = _template_files(self.path, self._skip_in_template())
            files += template
            folders |= template_folders
            self._synced_template = True
        list(self._syncer.map(_fsync, files))
        list(self._syncer.map(_fsync, sorted(folders)))

    def _skip_in_template(self) -> set[str]:
        """The arrays written chunk by chunk (their files are synced with each chunk)."""
        return {*self.variables, "chunk_done", CHECKSUMS}

    def verify(self) -> "StoreCheck":
        """Check every chunk flagged done against its checksum record (`verify_store`)."""
        return _verify(self.path, self._group, self._rows, self.sweep.chunk_size,
                       self.sweep.num_chunks, self.variables, self.checksums,
                       self.done_chunks())  # fmt: skip

    def repair(self) -> "StoreCheck":
        """`verify`, then clear the flags of the chunks that fail it, so that a resumed
        run redoes them; returns what `verify` found."""
        check = self.verify()
        for i in sorted(check.corrupt):
            self._write_one("chunk_done", i, np.zeros(1, dtype=bool))
        return check

    def _member_order(self) -> np.ndarray:
        """``order[m]``: the row member ``m`` is stored in."""
        order = np.full(self.sweep.size, -1, dtype=np.int64)
        stored = self._rows >= 0
        order[self._rows[stored]] = np.flatnonzero(stored)
        return order

    def read(self, name: str, members: np.ndarray | slice = slice(None)) -> np.ndarray:
        """The values of per-member variable ``name`` for ``members``, in member order."""
        rows = self._member_order()[members]
        if name in self._held and self._held_rows[rows].all():
            return self._held[name][rows]
        return _read_rows(self._array(name), rows)

    def close(self, timing: dict, memory: dict) -> dict:
        """Record the run's timing and memory in the store, once every chunk is written;
        returns the dataset's attributes (also `attrs`). Needs no xarray: a command that
        writes only ``summary.csv`` from a large store never imports it."""
        sw = self.sweep
        missing = sw.num_chunks - len(self.done_chunks())
        if missing:
            raise StoreError(f"{self.path}: {missing} chunk(s) of {sw.num_chunks} not yet written")
        if self._loop is not None:
            self._loop.close()
            self._loop = None
        if self._removing is not None:  # long done: the old store is gone when we return
            self._removing.join()
            self._removing = None
        memory = {"bytes_per_member": sw.bytes_per_member, **memory}
        status = self.read("status")
        texts = self.read("warnings")
        attrs = sweep_attrs(sw)
        lockstep = lockstep_efficiency(self.read("num_steps"), sw.chunks(), sw.chunk_size)
        attrs.update(result_attrs(status, texts, memory, timing, lockstep))
        self._group.attrs.update(attrs)
        import warnings

        import zarr

        # One metadata document for readers (xr.open_zarr warns and is slower without it);
        # zarr's note that consolidation is not yet in the v3 specification is not for
        # our users.
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", zarr.errors.ZarrUserWarning)
            zarr.consolidate_metadata(self._group.store)
        if self.fsync:
            _fsync(os.path.join(self.path, "zarr.json"))
            _fsync(str(self.path))
        for pool in (self._sealer, self._syncer):
            if pool is not None:
                pool.shutdown()
        self._sealer = self._syncer = None
        self.attrs = attrs
        return attrs

    def dataset(self):
        """The closed store's `xarray.Dataset`: per-member variables in memory, the
        trajectories read from the store when indexed."""
        import xarray as xr

        if getattr(self, "attrs", None) is None:
            raise StoreError(f"{self.path}: the sweep has not been closed (`close`) yet")
        dims, shape, coords = member_layout(self.sweep)
        if self.summaries_only:
            del coords["progress"]
        order = self._member_order()
        data = {}
        for name in self.variables:
            arr = self._array(name)
            var_attrs = variable_attrs(name)
            if len(arr.shape) == 2:  # a trajectory: read when asked for
                lazy = _MemberArray(arr, order, shape)
                data[name] = xr.Variable([*dims, "progress"], _lazy(lazy), var_attrs)
            else:  # a few numbers a member: in memory
                data[name] = xr.Variable(dims, self.read(name).reshape(shape), var_attrs)
        return xr.Dataset(data, coords=coords, attrs=dict(self.attrs))

    def finish(self, timing: dict, memory: dict):
        """`close`, then the `dataset`."""
        self.close(timing, memory)
        return self.dataset()

    def write_summary_csv(self, path: pathlib.Path, block: int = 4096) -> None:
        """``summary.csv`` from the store's per-member variables (those this process
        wrote are in memory), without xarray: the rows of
        `mole_jax._sweep.write_summary_csv` of its dataset."""
        columns = self.sweep.spec.columns()
        keys = list(self.sweep.spec.axes)
        values = {k: coordinate(columns[k]) for k in keys}
        per = {name: self.read(name) for name in summary_csv_sources()}
        write_summary_rows(path, keys, values, per, block)


class _RawArray:
    """Writes whole chunks of a zarr v3 array stored as raw little-endian bytes (the
    ``bytes`` codec alone, zarr's default chunk keys: ``c.i.j`` as the store's template
    makes them, or ``c/i/j``) without zarr: see the module docstring. Reading stays
    zarr's."""

    def __init__(self, folder: pathlib.Path, shape, chunks, dtype: np.dtype | None, fill,
                 separator: str = "/"):  # fmt: skip
        self.folder = folder
        self.shape = tuple(shape)
        self.chunks = tuple(chunks)
        self.dtype = dtype  # None: text (zarr's ``string``, ``vlen-utf8`` codec)
        self.fill = fill
        self.separator = separator
        self._folders: set[str] = set()  # made already

    @classmethod
    def of(cls, folder: pathlib.Path, arr) -> "_RawArray | None":
        meta = arr.metadata
        try:
            from zarr.codecs import BytesCodec, VLenUTF8Codec
            from zarr.core.chunk_key_encodings import DefaultChunkKeyEncoding

            codecs = meta.codecs
            plain = (
                meta.zarr_format == 3
                and len(codecs) == 1
                and isinstance(codecs[0], BytesCodec | VLenUTF8Codec)
                and isinstance(meta.chunk_key_encoding, DefaultChunkKeyEncoding)
                and meta.chunk_key_encoding.separator in ("/", ".")
                and not meta.storage_transformers
            )
            text = plain and isinstance(codecs[0], VLenUTF8Codec)
            dtype = None if text else np.dtype(arr.dtype)
        except (AttributeError, ImportError, TypeError):
            return None
        if not plain or not folder.is_dir():
            return None
        separator = meta.chunk_key_encoding.separator
        if text:
            if len(arr.shape) != 1 or not isinstance(meta.fill_value, str):
                return None
            return cls(folder, arr.shape, arr.chunks, None, str(meta.fill_value), separator)
        if dtype.kind not in "fiub":
            return None
        endian = getattr(codecs[0].endian, "value", codecs[0].endian)
        if dtype.itemsize > 1 and endian != "little":
            return None
        fill = np.asarray(meta.fill_value, dtype=dtype)
        return cls(folder, arr.shape, arr.chunks, dtype.newbyteorder("<"), fill, separator)

    def write(self, chunk: int, start: int, values) -> "_Written | bool":
        """Store ``values`` (an array, or a list of row blocks written one after the
        other) as rows ``start, start + len(values)`` filling zarr chunk ``chunk`` along
        the first axis (the rest of the chunk: fill). Returns the `_Written` file (its
        size and CRC-32, for the chunk's checksum record), or False (nothing written)
        where those rows are not that whole chunk."""
        rows = self.chunks[0]
        blocks = values if isinstance(values, list) else [values]
        text = self.dtype is None
        dtype = object if text else self.dtype
        blocks = [np.ascontiguousarray(np.asarray(v, dtype=dtype)) for v in blocks]
        n = sum(v.shape[0] for v in blocks)
        whole = self.chunks[1:] == self.shape[1:] and all(
            v.shape[1:] == self.shape[1:] for v in blocks
        )
        last = min(start + rows, self.shape[0]) - start  # rows of this chunk in the array
        if not whole or start != chunk * rows or n != last:
            return False
        if n < rows:  # an edge chunk: stored at the full chunk shape
            blocks.append(np.full((rows - n, *self.chunks[1:]), self.fill, dtype=dtype))
        name = self.separator.join(["c", str(chunk), *["0"] * (len(self.shape) - 1)])
        key = os.path.join(self.folder, name)
        if all(self._all_fill(v) for v in blocks):  # as zarr: not stored
            with contextlib.suppress(FileNotFoundError):
                os.unlink(key)
            return _Written(key, None, None)
        if text:
            blocks = [_vlen_utf8(np.concatenate(blocks))]
        folder = os.path.dirname(key)
        if folder not in self._folders:
            os.makedirs(folder, exist_ok=True)
            self._folders.add(folder)
        tmp = f"{key}.{os.urandom(8).hex()}.partial"  # unique to this writer
        size, crc = 0, 0
        try:
            with open(tmp, "wb") as f:
                for v in blocks:
                    data = v if text else v.data
                    # The checksum of the bytes as they are written: no file is read back.
                    crc = zlib.crc32(data, crc)
                    size += f.write(data)
            os.replace(tmp, key)
        except BaseException:
            with contextlib.suppress(FileNotFoundError):
                os.unlink(tmp)
            raise
        return _Written(key, size, crc)

    def _all_fill(self, v: np.ndarray) -> bool:
        """Whether every value of ``v`` is the fill value (decided by the first value for
        nearly every block of a trajectory: a full pass over 500 MB of a 10,000-member
        sweep cost 0.1-0.2 s of the cores the solve runs on)."""
        if v.size == 0:
            return True
        if self.dtype is None:
            return all(x == self.fill for x in v.flat)
        nan_fill = self.dtype.kind == "f" and bool(np.isnan(self.fill))
        first = v.flat[0]
        if not (np.isnan(first) if nan_fill else first == self.fill):
            return False
        return bool(np.isnan(v).all() if nan_fill else (v == self.fill).all())


class _Written(NamedTuple):
    """A chunk file as written: its path, size and CRC-32 (size None: no file stored,
    the chunk being all fill)."""

    key: str
    size: int | None
    crc: int | None


def _written_file(key: str) -> _Written:
    """The `_Written` of a chunk file another writer (zarr) wrote, read back."""
    try:
        data = pathlib.Path(key).read_bytes()
    except FileNotFoundError:
        return _Written(key, None, None)
    return _Written(key, len(data), zlib.crc32(data))


def _fsync(path: str) -> None:
    """Sync the file or folder ``path`` to disk."""
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def _template_files(path: pathlib.Path, skip: set[str]) -> tuple[list[str], set[str]]:
    """The files and folders of the store at ``path`` written with its template: every
    array's metadata, and the chunk files of the arrays not in ``skip``."""
    files = [str(path / "zarr.json")]
    folders = {str(path), str(path.parent)}
    for entry in os.scandir(path):
        if not entry.is_dir():
            continue
        folders.add(entry.path)
        if entry.name in skip:
            if os.path.isfile(meta := os.path.join(entry.path, "zarr.json")):
                files.append(meta)
            continue
        for root, _dirs, names in os.walk(entry.path):
            folders.add(root)
            files += [os.path.join(root, n) for n in names if not n.endswith(".partial")]
    return files, folders


def _flagged(flags) -> set[int]:
    """The chunks whose flag in the array ``flags`` is set (an unreadable flag: not)."""
    try:
        return {int(i) for i in np.flatnonzero(flags[:])}
    except Exception:  # noqa: BLE001  (a flag file cut short: read them one by one)
        done = set()
        for i in range(flags.shape[0]):
            try:
                if bool(flags[i]):
                    done.add(i)
            except Exception:  # noqa: BLE001  (an unreadable flag: not done)
                pass
        return done


@dataclasses.dataclass
class StoreCheck:
    """What `verify_store` found in a store: each chunk verified (flagged done, and its
    files as written), missing (not flagged: not yet run, or killed) or corrupt (flagged,
    but a file is missing, cut short or altered; or, in a store without checksums, not
    readable); ``corrupt`` maps each such chunk to why, naming its files."""

    path: pathlib.Path
    num_chunks: int
    chunk_size: int
    rows: np.ndarray
    verified: list[int]
    missing: list[int]
    corrupt: dict[int, str]
    #: False: a store of an older mole_jax, without checksum records: the chunks flagged
    #: done were only checked to be readable, and to hold each member's status.
    checksums: bool

    @property
    def clean(self) -> bool:
        return not self.missing and not self.corrupt

    def members(self, chunks) -> np.ndarray:
        """The members held by ``chunks``, sorted."""
        c = self.chunk_size
        parts = [self.rows[i * c : (i + 1) * c] for i in chunks]
        m = np.concatenate(parts) if parts else np.zeros(0, dtype=np.int64)
        return np.sort(m[m >= 0])


def _verify(path, group, rows, chunk_size, num_chunks, names, checksums, done) -> StoreCheck:
    """`StoreCheck` of the store at ``path`` (its zarr ``group``, ``rows``, layout and
    member variables ``names``): the chunks ``done`` checked one by one."""
    corrupt = {}
    for i in sorted(done):
        if checksums:
            why = _check_record(path, i)
        else:
            why = _check_readable(group, names, i, chunk_size, rows)
        if why:
            corrupt[i] = why
    return StoreCheck(
        path=pathlib.Path(path),
        num_chunks=num_chunks,
        chunk_size=chunk_size,
        rows=rows,
        verified=sorted(set(done) - set(corrupt)),
        missing=sorted(set(range(num_chunks)) - set(done)),
        corrupt=corrupt,
        checksums=checksums,
    )


def _check_record(path: pathlib.Path, chunk: int) -> str | None:
    """Why chunk ``chunk``'s files differ from its checksum record (None: they do not)."""
    name = f"{CHECKSUMS}/c.{chunk}"
    try:
        record = json.loads(_read_vlen_utf8((path / name).read_bytes())[0])
        files = record["crc32"]
        if not isinstance(files, dict):
            raise TypeError(type(files))
    except FileNotFoundError:
        return f"{name}: no checksum record (a flag without the chunk's data)"
    except (ValueError, KeyError, IndexError, TypeError, struct.error):
        return f"{name}: checksum record unreadable"
    bad = []
    for key, entry in sorted(files.items()):
        parts = pathlib.PurePosixPath(key).parts
        if not parts or key.startswith("/") or ".." in parts:  # not a file of this store
            return f"{name}: checksum record unreadable (it names {key!r})"
        file = path / key
        if entry is None:  # all fill: none was stored
            if file.exists():
                bad.append(f"{key}: a file where none was written")
            continue
        try:
            data = file.read_bytes()
        except FileNotFoundError:
            bad.append(f"{key}: missing")
            continue
        size, crc = entry
        if len(data) != size:
            bad.append(f"{key}: {len(data)} bytes, {size} written (cut short or altered)")
        elif f"{zlib.crc32(data):08x}" != crc:
            bad.append(f"{key}: CRC-32 {zlib.crc32(data):08x}, {crc} written (altered)")
    return "; ".join(bad) or None


def _check_readable(group, names, chunk: int, chunk_size: int, rows) -> str | None:
    """Why chunk ``chunk`` of a store without checksums cannot be read back (None: it
    can, and each of its members has a status)."""
    a, b = chunk * chunk_size, min((chunk + 1) * chunk_size, len(rows))
    bad = []
    for name in names:
        try:
            arr = group[name]
        except KeyError:
            continue
        try:
            values = np.asarray(arr[a:b])
        except Exception as e:  # noqa: BLE001  (any decoding error: not readable)
            bad.append(f"{name}, chunk {chunk}: unreadable ({type(e).__name__}: {e})")
            continue
        # Every member has a status ("ok" or why it failed): an empty one is a missing file.
        if name == "status" and any(not str(v) for v in values[rows[a:b] >= 0]):
            bad.append(f"{name}, chunk {chunk}: no status (its file is missing)")
    return "; ".join(bad) or None


def verify_store(path: str | pathlib.Path) -> StoreCheck:
    """Check the sweep store at ``path`` (a ``.zarr`` folder) without its sweep file:
    every chunk flagged done against its checksum record (or, in a store of an older
    mole_jax, for readability); `StoreError` if ``path`` is no sweep store."""
    import zarr

    path = pathlib.Path(path)
    if not (path / "zarr.json").is_file():
        raise StoreError(f"{path} is no zarr store (no {path / 'zarr.json'})")
    try:
        group = zarr.open_group(path, mode="r")
        info = json.loads(group.attrs[_INFO])
        num_chunks, chunk_size = int(info["num_chunks"]), int(info["chunk_size"])
    except Exception:  # noqa: BLE001  (any reason it cannot be read as ours)
        raise StoreError(f"{path} is not a mole_jax sweep store") from None
    try:
        rows = np.asarray(group["member"][:], dtype=np.int64)
        done = _flagged(group["chunk_done"])
    except Exception as e:  # noqa: BLE001
        raise StoreError(f"{path}: its template is unreadable ({type(e).__name__}: {e})") from None
    per_member = (*SUMMARY_UNITS, *TEXT_VARIABLES)
    names = per_member if info.get("summaries_only") else (*COLUMNS, *per_member)
    checksums = (path / CHECKSUMS / "zarr.json").is_file()
    return _verify(path, group, rows, chunk_size, num_chunks, names, checksums, done)


def _read_vlen_utf8(data: bytes) -> list[str]:
    """The items of a ``vlen-utf8`` chunk (`_vlen_utf8`); `ValueError` if cut short."""
    (count,) = struct.unpack_from("<I", data, 0)
    items, at = [], 4
    for _ in range(count):
        (n,) = struct.unpack_from("<I", data, at)
        at += 4
        if at + n > len(data):
            raise ValueError("vlen-utf8 chunk cut short")
        items.append(data[at : at + n].decode("utf-8"))
        at += n
    return items


def _vlen_utf8(items: np.ndarray) -> bytes:
    """A chunk of text in zarr's ``vlen-utf8`` encoding: the item count, then each item's
    length and UTF-8 bytes (little-endian uint32s)."""
    encoded = [str(x).encode("utf-8") for x in items]
    parts = [struct.pack("<I", len(encoded))]
    for b in encoded:
        parts += [struct.pack("<I", len(b)), b]
    return b"".join(parts)


def _read_rows(arr, rows: np.ndarray, rest: tuple = ()) -> np.ndarray:
    """``arr[rows, *rest]`` for any 1-D int ``rows`` (one contiguous read where they are
    a range, as for chunks in member order)."""
    rows = np.asarray(rows, dtype=np.int64)
    if rows.size == 0:
        out = np.asarray(arr[(slice(0, 0), *rest)])
    elif rows.size == rows[-1] - rows[0] + 1 and np.all(np.diff(rows) == 1):
        out = np.asarray(arr[(slice(int(rows[0]), int(rows[-1]) + 1), *rest)])
    else:
        lo, hi = int(rows.min()), int(rows.max()) + 1
        if rows.size * 4 >= hi - lo:  # most of a span (members of cost-ordered chunks)
            out = np.asarray(arr[(slice(lo, hi), *rest)])[rows - lo]
        else:
            uniq, inverse = np.unique(rows, return_inverse=True)
            out = np.asarray(arr.oindex[(uniq, *rest)])[inverse]
    return out.astype(object) if out.dtype.kind in "TUO" else out


class _MemberArray:
    """A numeric store variable seen in member order and shape: ``(*member_shape, *rest)``."""

    def __init__(self, arr, order: np.ndarray, member_shape: tuple[int, ...]):
        self.arr = arr
        self.order = order
        self.member_shape = tuple(member_shape)
        self.shape = (*self.member_shape, *arr.shape[1:])
        self.dtype = np.dtype(arr.dtype)

    def raw(self, key: tuple) -> np.ndarray:
        nm = len(self.member_shape)
        picks, squeeze = [], []
        for k, n in zip(key[:nm], self.member_shape, strict=True):
            if isinstance(k, int | np.integer):
                picks.append(np.asarray([k]))
                squeeze.append(0)
            else:
                picks.append(np.arange(n)[k])
                squeeze.append(slice(None))
        members = np.ravel_multi_index(np.ix_(*picks), self.member_shape)
        out = _read_rows(self.arr, self.order[members.ravel()], tuple(key[nm:]))
        out = out.reshape(*members.shape, *out.shape[1:])
        return out[tuple(squeeze)]


def _lazy(member_array: _MemberArray):
    """``member_array`` as lazily indexed data of an `xarray.Variable` (read on access)."""
    from xarray.backends import BackendArray
    from xarray.core import indexing

    class Backed(BackendArray):
        def __init__(self, m):
            self.m = m
            self.shape = m.shape
            self.dtype = m.dtype

        def __getitem__(self, key):
            return indexing.explicit_indexing_adapter(
                key, self.shape, indexing.IndexingSupport.OUTER, self.m.raw
            )

    return indexing.LazilyIndexedArray(Backed(member_array))


def _remove(paths: list[pathlib.Path]) -> None:
    for path in paths:
        shutil.rmtree(path, ignore_errors=True)


def _create(path: pathlib.Path, sw, summaries_only: bool):
    """Write the template of ``sw``'s store at ``path`` (replacing any there); returns
    the zarr group, the thread removing the store it replaced (or None) and the empty
    arrays it made, by name."""
    import zarr

    # An old store is renamed aside and its files removed in a thread (0.2-0.3 s for a
    # 10,000-member store: 3,600 files, 700 MB) while the new one is made; zarr's own
    # clearing (``mode="w"``: one asynchronous delete per key) took 3.2 s.
    # (Old stores a killed process left half removed are removed too.)
    trash = sorted(path.parent.glob(f".{path.name}.old-*"))
    if path.is_dir() and not path.is_symlink():
        trash.append(path.with_name(f".{path.name}.old-{uuid.uuid4().hex[:12]}"))
        os.replace(path, trash[-1])
    elif path.exists() or path.is_symlink():
        path.unlink()
    removing = None
    if trash:
        # Not a daemon: the interpreter waits for it, so no old store is left behind.
        removing = threading.Thread(target=_remove, args=(trash,), name="old-store")
        removing.start()
    group = zarr.open_group(path, mode="w", zarr_format=3)
    rows = _rows(sw)
    c, n = sw.chunk_size, sw.num_save
    keys = list(sw.spec.axes)
    coordinates = " ".join(["member", *keys])

    def array(name, shape, dtype, fill, dims, attrs, compressors="auto"):
        chunks = (min(c, shape[0]), *shape[1:]) if shape else ()
        return group.create_array(
            name,
            shape=shape,
            chunks=chunks,
            dtype=dtype,
            fill_value=fill,
            dimension_names=dims,
            attributes=attrs,
            compressors=compressors,
        )

    array("member", rows.shape, "int64", -1, ["member"], {"long_name": "member index"})[:] = rows
    columns = sw.spec.columns()
    for k in keys:
        v = coordinate(columns[k])
        text = v.dtype == object
        stored = np.where(rows >= 0, rows, 0)
        values = v[stored]
        values[rows < 0] = "" if text else np.nan
        a = array(k, rows.shape, str if text else "float64", "" if text else np.nan, ["member"], {})
        a.attrs.update(key_attrs(k))
        a[:] = values
    progress = member_layout(sw)[2]["progress"]
    array("progress", (n,), "float64", np.nan, ["progress"], progress[2])[:] = progress[1]
    # The ~50 empty arrays (metadata only) are made concurrently: one after another,
    # each waits on its own file write (0.3-0.6 s for the 10,000-member benchmark).
    empty = []

    def later(name, shape, dtype, fill, dims, attrs, compressors="auto", chunks=None):
        chunks = chunks or ((min(c, shape[0]), *shape[1:]) if shape else ())
        kw = dict(name=name, shape=shape, chunks=chunks, dtype=dtype, fill_value=fill,
                  dimension_names=dims, attributes=attrs, compressors=compressors)  # fmt: skip
        if compressors is None:
            # Written by `_RawArray`: keys ``c.i.0`` in the array's own folder, where
            # ``c/i/0`` made a folder per chunk and array (1,240 of them, 0.14 s of the
            # writer's time for the 10,000-member benchmark).
            kw["chunk_key_encoding"] = {"name": "default", "separator": "."}
        empty.append(kw)

    for name in () if summaries_only else COLUMNS:
        attrs = {**variable_attrs(name), "coordinates": coordinates}
        # Uncompressed: zstd halves the write speed and saves ~5 % on float64 states; an
        # all-NaN chunk (a column undefined for open-loop runs) is not written at all.
        later(name, (len(rows), n), "float64", np.nan, ["member", "progress"], attrs, None)
    for name in SUMMARY_UNITS:
        dtype, fill = ("int64", 0) if name == "num_steps" else ("float64", np.nan)
        # Uncompressed too, so that `_RawArray` writes them (2 kB a chunk).
        later(name, rows.shape, dtype, fill, ["member"], {**variable_attrs(name)}, None)
    for name in TEXT_VARIABLES:
        # Uncompressed (``vlen-utf8`` alone), so that `_RawArray` writes them too: through
        # zarr's pipeline, the two text variables and the flag were a third of the
        # writer's time.
        later(name, rows.shape, str, "", ["member"], {**variable_attrs(name)}, None)
    done = {"long_name": "chunk i's rows are written (set after its data)"}
    later("chunk_done", (sw.num_chunks,), "bool", False, ["chunk"], done, None, chunks=(1,))
    crc = {"long_name": "chunk i's files: size and CRC-32 of each (JSON, set before its flag)"}
    later(CHECKSUMS, (sw.num_chunks,), str, "", ["chunk"], crc, None, chunks=(1,))

    async def make_all():
        return await asyncio.gather(*(group._async_group.create_array(**kw) for kw in empty))

    from zarr.core.sync import sync

    # Kept for the writer, which would otherwise read each array's metadata back at its
    # first write (0.15 s of the first chunk's).
    made = {kw["name"]: zarr.Array(a) for kw, a in zip(empty, sync(make_all()), strict=True)}
    info = {
        "format": _FORMAT,
        "hash": sweep_hash(sw),
        "summaries_only": summaries_only,
        "num_chunks": sw.num_chunks,
        "chunk_size": c,
        "spec": spec_to_json(sw.spec),
    }
    group.attrs.update({**sweep_attrs(sw), _INFO: json.dumps(info)})
    return group, removing, made


def _attach(path: pathlib.Path, sw, summaries_only: bool | None, fsync: bool = True):
    """Open the existing store at ``path`` for ``sw``; raise `StoreError` if it is not
    this sweep's. ``summaries_only`` None: as the store was made."""
    import zarr

    if not (path / "zarr.json").is_file():
        raise StoreError(
            f"--resume: {path.parent} has no sweep store ({path.name}) to resume; run "
            "without --resume to start the sweep"
        )
    group = zarr.open_group(path, mode="r+")
    try:
        info = json.loads(group.attrs[_INFO])
    except (KeyError, TypeError, ValueError):
        raise StoreError(f"--resume: {path} is not a mole_jax sweep store") from None
    if info.get("hash") != sweep_hash(sw):
        raise StoreError(
            f"--resume: {path} holds another sweep (the sweep file or its base "
            "configuration differ from the run that made it); run without --resume "
            "(with --force) to start again, or give the original sweep file"
        )
    if summaries_only is not None and bool(info.get("summaries_only")) != summaries_only:
        made = "with" if info.get("summaries_only") else "without"
        raise StoreError(
            f"--resume: {path} was made {made} --summaries-only; resume it the same way"
        )
    store = SweepStore(path, sw, group, bool(info.get("summaries_only")), fsync)
    if not np.array_equal(store._rows, _rows(sw)):
        raise StoreError(
            f"--resume: {path} orders its members into chunks differently (made by "
            "another mole_jax version?); run without --resume (with --force) to start again"
        )
    return store


def open_store(
    path: str | pathlib.Path,
    sweep,
    *,
    resume: bool,
    summaries_only: bool | None = False,
    fsync: bool = True,
) -> SweepStore:
    """The zarr store of ``sweep`` at ``path`` (a ``.zarr`` folder).

    ``resume``: open the store an earlier run of this sweep made (`StoreError` if there is
    none, or it was made by another sweep: the hash of spec and resolved base differ);
    otherwise write a new template, replacing any store at ``path``. ``summaries_only``:
    per-member variables only, no trajectories (None, resuming: as the store was made).
    ``fsync``: sync each chunk's files to disk before its flag (default); False trades
    that for speed: after a power loss or an operating-system crash (not a killed
    process), ``--resume`` may then find chunks flagged whose data is lost, which its
    verification redoes.
    """
    path = pathlib.Path(path)
    if resume:
        return _attach(path, sweep, summaries_only, fsync)
    summaries_only = bool(summaries_only)
    group, removing, made = _create(path, sweep, summaries_only)
    store = SweepStore(path, sweep, group, summaries_only, fsync)
    store._arrays.update(made)
    store._removing = removing
    return store


#: ChunkRunners of this worker process, by sweep: compiled once per process.
_RUNNERS: dict = {}


def run_chunk_task(spec_json: str, options: dict, chunk_index: int, store_path: str) -> dict:
    """Run chunk ``chunk_index`` of the sweep ``spec_json`` (`spec_to_json`) and write it
    into the store at ``store_path``: the task a Dask worker runs. ``options`` go to
    `prepare` (``num_save``, ``chunk_size``: the store's), but ``fsync``, the store's
    (`open_store`). Returns ``num_steps`` (the chunk's member steps), ``members`` and
    ``seconds``."""
    from .._progress import QuietProgressMeter
    from ._batch import ChunkRunner
    from ._sweep import prepare

    start = time.perf_counter()
    key = (spec_json, json.dumps(options, sort_keys=True), str(store_path))
    options = dict(options)
    fsync = bool(options.pop("fsync", True))
    if key not in _RUNNERS:
        import jax

        spec = spec_from_json(spec_json)
        # As many of this process's devices as divide the client's chunk size (`prepare`
        # rounds it up to a multiple of the devices), and the client's spec (``options``
        # only fill in its defaults): so the chunks and the store's hash are the client's.
        devices = jax.devices()
        if options.get("chunk_size"):
            c = options["chunk_size"]
            devices = devices[: max(d for d in range(1, len(devices) + 1) if c % d == 0)]
        sw = dataclasses.replace(prepare(spec, devices=devices, **options), spec=spec)
        runner = ChunkRunner(sw)
        runner.compile(QuietProgressMeter())
        store = _attach(pathlib.Path(store_path), sw, None, fsync)
        _RUNNERS[key] = (sw, runner, store)
    sw, runner, store = _RUNNERS[key]
    index = sw.chunks()[chunk_index]
    if chunk_index in store.done_chunks():  # a retried task whose first try finished
        return {"num_steps": 0, "members": 0, "seconds": time.perf_counter() - start}
    r = runner(index)
    store.write_chunk(chunk_index, index, r)
    store.flush()  # the client takes a finished task for a chunk flagged done
    return {
        "num_steps": int(np.sum(r.num_steps)),
        "members": len(index),
        "seconds": time.perf_counter() - start,
    }


def dataset_bytes(sw, summaries_only: bool) -> int:
    """About how many bytes the sweep's dataset holds in memory (for choosing to write
    ``sweep.nc`` or to load the dataset)."""
    per_member = (len(SUMMARY_UNITS) + 2) * 8 + 64
    if not summaries_only:
        per_member += sw.num_save * len(COLUMNS) * 8
    return int(math.ceil(sw.size * per_member))
