"""A sweep store's template: its layout, its identity and the empty arrays it is made of.

The template is everything a store holds before its first chunk: every variable of the
sweep's dataset (`mole_jax._sweep._dataset`) allocated with its shape, chunks, dtype and
attributes but no data, the coordinates, the dataset's attributes and the record of what
the store is (`INFO`: a hash of the sweep, its layout and the whole spec, which resuming
checks). Members are stored flat along one ``member`` dimension in the order they run
(`rows_of`); the zarr chunks along ``member`` are ``chunk_size`` long, so each sweep chunk
writes whole zarr chunks of its own.

The arrays written chunk by chunk are uncompressed, with flat chunk keys (``c.i.0``, one
folder per array), so that `mole_jax._sweep._zarr_raw` can write their chunk files
directly; everything here goes through zarr's public API.
"""

import asyncio
import concurrent.futures
import dataclasses
import hashlib
import json
import math
import os
import pathlib
import shutil
import threading
import uuid

import numpy as np

from ._dataset import (
    COLUMNS,
    SUMMARY_UNITS,
    TEXT_VARIABLES,
    coordinate,
    key_attrs,
    member_layout,
    sweep_attrs,
    variable_attrs,
)
from ._spec import SweepError, SweepSpec

#: The store's file name in a sweep's output folder.
STORE_NAME = "sweep.zarr"
#: Attribute of the store's group holding what `open_store` checks on resume.
INFO = "mole_jax_store"
#: The store's layout, recorded in it: each chunk's checksum record (`CHECKSUMS`) is
#: written, and every file synced, before its flag. A store of another format is refused.
FORMAT = 2
#: The array of per-chunk checksum records: JSON text, one zarr chunk per sweep chunk,
#: ``{"crc32": {file: [bytes, crc] or null}}`` for every file of the chunk (null: none
#: stored, the rows being all fill), written after the chunk's data, before its flag.
CHECKSUMS = "chunk_checksum"


class StoreError(SweepError):
    """A store that cannot be used as asked (none to resume, another sweep's).
    ``restart``: the sweep can still be run afresh into it (not resumed)."""

    def __init__(self, message: str, *, restart: bool = False):
        super().__init__(message)
        self.restart = restart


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


def rows_of(sw) -> np.ndarray:
    """``rows[r]``: the member stored in row ``r`` (-1 for none), chunk by chunk."""
    chunks = sw.chunks()
    c = sw.chunk_size
    length = max(i * c + len(index) for i, index in enumerate(chunks))
    rows = np.full(length, -1, dtype=np.int64)
    for i, index in enumerate(chunks):
        rows[i * c : i * c + len(index)] = index
    return rows


def dataset_bytes(sw, summaries_only: bool) -> int:
    """About how many bytes the sweep's dataset holds in memory (for choosing to write
    ``sweep.nc`` or to load the dataset)."""
    per_member = (len(SUMMARY_UNITS) + 2) * 8 + 64
    if not summaries_only:
        per_member += sw.num_save * len(COLUMNS) * 8
    return int(math.ceil(sw.size * per_member))


def _remove(paths: list[pathlib.Path]) -> None:
    for path in paths:
        shutil.rmtree(path, ignore_errors=True)


def _clear(path: pathlib.Path) -> threading.Thread | None:
    """Make ``path`` free for a new store: an old store there is renamed aside and
    removed in a thread (returned; None if there is nothing to remove), so that the new
    template is written meanwhile rather than after zarr's key-by-key clearing. Old
    stores a killed process left half removed are removed too."""
    trash = sorted(path.parent.glob(f".{path.name}.old-*"))
    if path.is_dir() and not path.is_symlink():
        trash.append(path.with_name(f".{path.name}.old-{uuid.uuid4().hex[:12]}"))
        os.replace(path, trash[-1])
    elif path.exists() or path.is_symlink():
        path.unlink()
    if not trash:
        return None
    # Not a daemon: the interpreter waits for it, so no old store is left behind.
    removing = threading.Thread(target=_remove, args=(trash,), name="old-store")
    removing.start()
    return removing


def _array_arguments(chunk_size, name, shape, dtype, fill, dims, attrs, chunks=None) -> dict:
    """``create_array``'s keyword arguments for a store array: chunked as the sweep's
    chunks along its first axis (``chunks``: otherwise), whole along the others."""
    chunks = chunks or ((min(chunk_size, shape[0]), *shape[1:]) if shape else ())
    return dict(
        name=name,
        shape=shape,
        chunks=chunks,
        dtype=dtype,
        fill_value=fill,
        dimension_names=dims,
        attributes=attrs,
    )


def _write_coordinates(group, sw, rows: np.ndarray) -> None:
    """The arrays the template fills: ``member`` (the rows), each swept key's values by
    row, and ``progress``."""

    def array(*args):
        return group.create_array(**_array_arguments(sw.chunk_size, *args))

    array("member", rows.shape, "int64", -1, ["member"], {"long_name": "member index"})[:] = rows
    columns = sw.spec.columns()
    for k in sw.spec.axes:
        v = coordinate(columns[k])
        text = v.dtype == object
        values = v[np.where(rows >= 0, rows, 0)]
        values[rows < 0] = "" if text else np.nan
        a = array(k, rows.shape, str if text else "float64", "" if text else np.nan, ["member"], {})
        a.attrs.update(key_attrs(k))
        a[:] = values
    progress = member_layout(sw)[2]["progress"]
    array("progress", (sw.num_save,), "float64", np.nan, ["progress"], progress[2])[:] = progress[1]


def _empty_arrays(sw, rows: np.ndarray, summaries_only: bool) -> list[dict]:
    """The arrays written chunk by chunk, as keyword arguments of ``create_array``: every
    one uncompressed, with flat chunk keys (see the module docstring)."""
    n = sw.num_save
    coordinates = " ".join(["member", *sw.spec.axes])
    flat = {"compressors": None, "chunk_key_encoding": {"name": "default", "separator": "."}}
    empty = []

    def later(*args, chunks=None):
        empty.append({**_array_arguments(sw.chunk_size, *args, chunks=chunks), **flat})

    for name in () if summaries_only else COLUMNS:
        attrs = {**variable_attrs(name), "coordinates": coordinates}
        # Uncompressed: zstd would halve the write speed for little saved on float64
        # states; an all-NaN chunk (a column undefined for open-loop runs) is not stored.
        later(name, (len(rows), n), "float64", np.nan, ["member", "progress"], attrs)
    for name in SUMMARY_UNITS:
        dtype, fill = ("int64", 0) if name == "num_steps" else ("float64", np.nan)
        later(name, rows.shape, dtype, fill, ["member"], {**variable_attrs(name)})
    for name in TEXT_VARIABLES:  # ``vlen-utf8`` alone: the raw writer writes them too
        later(name, rows.shape, str, "", ["member"], {**variable_attrs(name)})
    done = {"long_name": "chunk i's rows are written (set after its data)"}
    later("chunk_done", (sw.num_chunks,), "bool", False, ["chunk"], done, chunks=(1,))
    crc = {"long_name": "chunk i's files: size and CRC-32 of each (JSON, set before its flag)"}
    later(CHECKSUMS, (sw.num_chunks,), str, "", ["chunk"], crc, chunks=(1,))
    return empty


def create_arrays(path: pathlib.Path, arrays: list[dict]) -> dict:
    """Create the arrays ``arrays`` (keyword arguments of `zarr.AsyncGroup.create_array`)
    in the zarr group at ``path`` concurrently (one after another, each would wait on its
    own file write); returns each `zarr.Array` by name. In a thread of its own, so that it
    also runs where the caller's thread has an event loop running (a notebook)."""
    import zarr
    import zarr.api.asynchronous as za

    async def make_all():
        group = await za.open_group(store=str(path), mode="r+")
        return await asyncio.gather(*(group.create_array(**kw) for kw in arrays))

    with concurrent.futures.ThreadPoolExecutor(1, "store-template") as pool:
        made = pool.submit(asyncio.run, make_all()).result()
    return {kw["name"]: zarr.Array(a) for kw, a in zip(arrays, made, strict=True)}


def create_template(path: pathlib.Path, sw, summaries_only: bool):
    """Write the template of ``sw``'s store at ``path`` (replacing any there); returns
    the zarr group, the thread removing the store it replaced (or None) and the empty
    arrays it made, by name (kept for the writer, which would otherwise read each one's
    metadata back at its first write)."""
    import zarr

    removing = _clear(path)
    group = zarr.open_group(path, mode="w", zarr_format=3)
    rows = rows_of(sw)
    _write_coordinates(group, sw, rows)
    made = create_arrays(path, _empty_arrays(sw, rows, summaries_only))
    info = {
        "format": FORMAT,
        "hash": sweep_hash(sw),
        "summaries_only": summaries_only,
        "num_chunks": sw.num_chunks,
        "chunk_size": sw.chunk_size,
        "spec": spec_to_json(sw.spec),
    }
    group.attrs.update({**sweep_attrs(sw), INFO: json.dumps(info)})
    return group, removing, made
