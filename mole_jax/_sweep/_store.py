"""Streaming a sweep into a zarr store as it runs: bounded memory, resumable.

`open_store` writes the store's template first (`mole_jax._sweep._template`: every
variable allocated, no data; members stored flat along ``member`` in the order they run,
each sweep chunk filling whole zarr chunks of its own, so no two writers ever share one,
in one process or on Dask). The int64 variable ``member`` says which member each row
holds (-1: a row no chunk fills).

`SweepStore.write_chunk` writes a finished chunk's trajectories and per-member summaries
into its rows, then sets its flag in the bool array ``chunk_done`` (one zarr chunk per
flag). Each chunk file is written whole (a temporary file renamed over it), and the flag
is written after the data, so a process killed mid-chunk leaves that chunk unflagged and
`done_chunks` (hence ``--resume``) runs it again: no chunk is recorded half written. The
chunk files are written directly where the store's arrays are raw bytes and the zarr
release is one the writer was checked against (`mole_jax._sweep._zarr_raw`, from the
devices' own row blocks, so the writer copies each byte once, into the file), and through
zarr's public API otherwise (under a zarr release the writer was not checked against).

**Durable, verifiable.** A killed process loses no written file, but a power loss or an
operating-system crash can lose what the kernel had not yet put on disk, in any order: a
flag could survive its data. So before the flag, the chunk's files and their folders are
synced (``fsync``, in threads: the file system then commits them together), and its
checksum record is written (`mole_jax._sweep._verify`); the flag is synced after it. The
first chunk also syncs the template, which the data is unreadable without.
``fsync=False`` (``--no-fsync``) skips the syncing, not the records.

**Closing.** `SweepStore.close` records the run's timing and memory once every chunk is
flagged, and consolidates the metadata; it needs no xarray, nor does
`SweepStore.write_summary_csv`, so the command line writes a large sweep's
``summary.csv`` without importing it. The per-member variables (a few numbers and two
strings a member) of the chunks this process wrote are also held in memory
(`SweepStore.read`): the end of a run reads nothing back from the chunk files.
`SweepStore.dataset` returns the `xarray.Dataset` the in-memory sweep gives (one
dimension per swept key for a grid; variables, units and attributes alike), those
per-member variables in memory and the trajectories read lazily from the store (rows put
back in member order, and reshaped to the grid), so opening a store of a million members
reads no trajectory until asked. `SweepStore.finish` is `close`, then `dataset`.

**Replacing a store.** A new store's path is cleared by renaming the old store aside
(``.sweep.zarr.old-*``) and removing it in a thread while the new template is written;
``close`` waits for it, and the next store made there removes one a killed process left.
"""

import asyncio
import concurrent.futures
import json
import os
import pathlib

import numpy as np

from ._dataset import (
    COLUMNS,
    SUMMARY_UNITS,
    TEXT_VARIABLES,
    chunk_summaries,
    coordinate,
    lockstep_efficiency,
    member_layout,
    result_attrs,
    summary_csv_sources,
    sweep_attrs,
    variable_attrs,
    write_summary_rows,
)
from ._template import (
    CHECKSUMS,
    INFO as _INFO,
    STORE_NAME as STORE_NAME,
    StoreError,
    create_template,
    rows_of,
    sweep_hash,
)
from ._verify import StoreCheck, check_chunks, check_format, flagged
from ._zarr_raw import (
    RawArray as _RawArray,
    Written,
    array_metadata,
    chunk_key,
    fsync as _fsync,
    written_file,
)


class SweepStore:
    """A sweep's zarr store, open for writing chunks; make with `open_store`."""

    def __init__(self, path: pathlib.Path, sweep, group, summaries_only: bool, fsync: bool = True):
        self.path = path
        self.sweep = sweep
        self.summaries_only = summaries_only
        #: Sync each chunk's files to disk before its flag (see `write_chunk`).
        self.fsync = fsync
        self._synced_template = False
        self._syncer = None  # threads syncing a chunk's files (`_sync`)
        self._sealer = None  # the thread sealing written chunks (`_seal`)
        self._sealing: dict[int, concurrent.futures.Future] = {}
        self._group = group
        self._rows = np.asarray(group["member"][:], dtype=np.int64)
        self._arrays: dict = {}
        self._raws: dict = {}
        #: Write chunk files directly where an array allows (`mole_jax._sweep._zarr_raw`);
        #: False: every write through zarr's API.
        self.raw_writes = True
        self._loop = None  # the event loop of `write_chunk`'s asynchronous writes
        # The per-member variables of the chunks this process wrote, by row (a few numbers
        # a member): the dataset and summary.csv at the end need them all, which would
        # otherwise be read back from every chunk file.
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
            self._raws[name] = _RawArray.of(self.path / name) if self.raw_writes else None
        return self._raws[name]

    @property
    def variables(self) -> tuple[str, ...]:
        """The member variables the store holds, in the dataset's order."""
        per_member = (*SUMMARY_UNITS, *TEXT_VARIABLES)
        return per_member if self.summaries_only else (*COLUMNS, *per_member)

    def done_chunks(self) -> set[int]:
        """The chunks whose results are in the store (flagged after their data)."""
        self.flush()
        return flagged(self._array("chunk_done"))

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
        written: list[Written] = []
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

        if values:  # arrays the raw writer does not take: through zarr's public API
            # All of them at once: each write mostly waits on the file system.
            if self._loop is None:
                self._loop = asyncio.new_event_loop()
            self._loop.run_until_complete(put())
            written += [written_file(self._chunk_file(k, chunk_index)) for k in values]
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
            self._raw(name)
        if self._sealer is None:
            self._sealer = concurrent.futures.ThreadPoolExecutor(1, "store-seal")
        self._sealing[chunk_index] = self._sealer.submit(self._seal, chunk_index, written)

    def _seal(self, chunk_index: int, written: list[Written]) -> None:
        """Sync chunk ``chunk_index``'s files ``written`` (where `fsync`), record their
        checksums, then flag the chunk done."""
        if self.fsync:
            self._sync(written)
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
        meta = array_metadata(self.path / name)
        key = chunk_key(meta, (chunk, *[0] * (len(meta["shape"]) - 1)))
        return os.path.join(self.path, name, *key.split("/"))

    def _write_one(self, name: str, chunk: int, value: np.ndarray) -> None:
        """Write the one-item chunk ``chunk`` of ``name`` (a flag, a checksum record),
        synced to disk where `fsync`."""
        raw = self._raw(name)
        done = raw.write(chunk, chunk, value) if raw is not None else False
        if not done:  # flags the raw writer does not take: through zarr
            self._array(name)[chunk] = value[0]
            done = written_file(self._chunk_file(name, chunk))
        if self.fsync:
            self._sync([done])

    def _sync(self, written: list[Written]) -> None:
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

    def verify(self) -> StoreCheck:
        """Check every chunk flagged done against its checksum record (`verify_store`)."""
        return check_chunks(
            self.path, self._rows, self.sweep.chunk_size, self.sweep.num_chunks, self.done_chunks()
        )

    def repair(self) -> StoreCheck:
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


def _attach(path: pathlib.Path, sw, summaries_only: bool | None, fsync: bool = True):
    """Open the existing store at ``path`` for ``sw``; raise `StoreError` if it is not
    this sweep's. ``summaries_only`` None: as the store was made."""
    import zarr

    if not (path / "zarr.json").is_file():
        raise StoreError(
            f"{path.parent} has no sweep store ({path.name}) to resume; run the sweep "
            "without resuming to start it"
        )
    group = zarr.open_group(path, mode="r+")
    try:
        info = json.loads(group.attrs[_INFO])
    except (KeyError, TypeError, ValueError):
        raise StoreError(f"{path} is not a mole_jax sweep store") from None
    check_format(path, info)
    if info.get("hash") != sweep_hash(sw):
        raise StoreError(
            f"{path} holds another sweep (the sweep file or its base configuration differ "
            "from the run that made it); give the original sweep file",
            restart=True,
        )
    if summaries_only is not None and bool(info.get("summaries_only")) != summaries_only:
        made = "with" if info.get("summaries_only") else "without"
        raise StoreError(
            f"{path} was made {made} summaries only (no trajectories); resume it the same way"
        )
    store = SweepStore(path, sw, group, bool(info.get("summaries_only")), fsync)
    if not np.array_equal(store._rows, rows_of(sw)):
        raise StoreError(
            f"{path} orders its members into chunks differently (made by another mole_jax "
            "version?)",
            restart=True,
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
    group, removing, made = create_template(path, sweep, summaries_only)
    store = SweepStore(path, sweep, group, summaries_only, fsync)
    store._arrays.update(made)
    store._removing = removing
    return store
