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
_FORMAT = 1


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

    def __init__(self, path: pathlib.Path, sweep, group, summaries_only: bool):
        self.path = path
        self.sweep = sweep
        self.summaries_only = summaries_only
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
        flags = self._array("chunk_done")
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

    def write_chunk(self, chunk_index: int, index: np.ndarray, result) -> None:
        """Write chunk ``chunk_index`` (members ``index``, its `ChunkResult` ``result``)
        into its rows, then flag it done."""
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
        rows = slice(a, b)
        for k, blocks in parts.items():
            raw = self._raw(k)
            if raw is None or not raw.write(chunk_index, a, blocks):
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
        flag = self._raw("chunk_done")
        if flag is None or not flag.write(chunk_index, chunk_index, np.ones(1, dtype=bool)):
            self._array("chunk_done")[chunk_index] = True
        for name, v in summaries.items():
            if name not in self._held:
                dtype = object if name in TEXT_VARIABLES else v.dtype
                self._held[name] = np.empty(len(self._rows), dtype=dtype)
            self._held[name][a:b] = v
        self._held_rows[a:b] = True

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

    def write(self, chunk: int, start: int, values) -> bool:
        """Store ``values`` (an array, or a list of row blocks written one after the
        other) as rows ``start, start + len(values)`` filling zarr chunk ``chunk`` along
        the first axis (the rest of the chunk: fill). False (nothing written) where those
        rows are not that whole chunk."""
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
            return True
        if text:
            blocks = [_vlen_utf8(np.concatenate(blocks))]
        folder = os.path.dirname(key)
        if folder not in self._folders:
            os.makedirs(folder, exist_ok=True)
            self._folders.add(folder)
        tmp = f"{key}.{os.urandom(8).hex()}.partial"  # unique to this writer
        try:
            with open(tmp, "wb") as f:
                for v in blocks:
                    f.write(v if text else v.data)
            os.replace(tmp, key)
        except BaseException:
            with contextlib.suppress(FileNotFoundError):
                os.unlink(tmp)
            raise
        return True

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


def _attach(path: pathlib.Path, sw, summaries_only: bool | None):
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
    store = SweepStore(path, sw, group, bool(info.get("summaries_only")))
    if not np.array_equal(store._rows, _rows(sw)):
        raise StoreError(
            f"--resume: {path} orders its members into chunks differently (made by "
            "another mole_jax version?); run without --resume (with --force) to start again"
        )
    return store


def open_store(
    path: str | pathlib.Path, sweep, *, resume: bool, summaries_only: bool | None = False
) -> SweepStore:
    """The zarr store of ``sweep`` at ``path`` (a ``.zarr`` folder).

    ``resume``: open the store an earlier run of this sweep made (`StoreError` if there is
    none, or it was made by another sweep: the hash of spec and resolved base differ);
    otherwise write a new template, replacing any store at ``path``. ``summaries_only``:
    per-member variables only, no trajectories (None, resuming: as the store was made).
    """
    path = pathlib.Path(path)
    if resume:
        return _attach(path, sweep, summaries_only)
    summaries_only = bool(summaries_only)
    group, removing, made = _create(path, sweep, summaries_only)
    store = SweepStore(path, sweep, group, summaries_only)
    store._arrays.update(made)
    store._removing = removing
    return store


#: ChunkRunners of this worker process, by sweep: compiled once per process.
_RUNNERS: dict = {}


def run_chunk_task(spec_json: str, options: dict, chunk_index: int, store_path: str) -> dict:
    """Run chunk ``chunk_index`` of the sweep ``spec_json`` (`spec_to_json`) and write it
    into the store at ``store_path``: the task a Dask worker runs. ``options`` go to
    `prepare` (``num_save``, ``chunk_size``: the store's). Returns ``num_steps`` (the
    chunk's member steps), ``members`` and ``seconds``."""
    from .._progress import QuietProgressMeter
    from ._batch import ChunkRunner
    from ._sweep import prepare

    start = time.perf_counter()
    key = (spec_json, json.dumps(options, sort_keys=True), str(store_path))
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
        store = _attach(pathlib.Path(store_path), sw, None)
        _RUNNERS[key] = (sw, runner, store)
    sw, runner, store = _RUNNERS[key]
    index = sw.chunks()[chunk_index]
    if chunk_index in store.done_chunks():  # a retried task whose first try finished
        return {"num_steps": 0, "members": 0, "seconds": time.perf_counter() - start}
    r = runner(index)
    store.write_chunk(chunk_index, index, r)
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
