"""Writing a zarr v3 array's chunk files directly, for the sweep store's writer.

A sweep chunk's ~50 variables go through zarr's asynchronous pipeline one array at a
time, with the Python of an encode and a store call for each; written here, each is one
file write of bytes the writer already holds (`benchmarks/RESULTS.md`, "The store's raw
chunk writer", gives the measured difference). The store's template makes every array
it writes chunk by chunk uncompressed (the ``bytes`` codec, little-endian; text with
``vlen-utf8`` alone), so a chunk file is the chunk's array bytes and nothing else.

This module decides from the array's ``zarr.json`` (the zarr v3 format, not zarr's
Python classes) whether an array is stored that way, and writes chunk files as zarr
does: the same key, the file written whole to a temporary name and renamed over it, an
all-fill chunk not stored. Reading stays zarr's. `RawArray.of` hands out a writer only
under a zarr release in `CHECKED_ZARR`, the releases whose own chunk files the writer's
were compared with byte for byte (``tests/test_store.py``); under any other the store
writes through zarr's public API, slower but as correct.
"""

import contextlib
import json
import os
import pathlib
import struct
import zlib
from importlib import metadata
from typing import NamedTuple

import numpy as np

#: zarr releases (major.minor) whose chunk files `RawArray` was checked to reproduce byte
#: for byte, and whose reading of them was checked (``tests/test_store.py``,
#: ``tests/test_store_faults.py``). To add one: run those tests under it, then list it.
CHECKED_ZARR = ("3.1",)

#: ``data_type`` of zarr v3 -> the NumPy dtype of its little-endian ``bytes`` encoding.
_DTYPES = {
    "bool": "|b1",
    "int8": "|i1",
    "int16": "<i2",
    "int32": "<i4",
    "int64": "<i8",
    "uint8": "|u1",
    "uint16": "<u2",
    "uint32": "<u4",
    "uint64": "<u8",
    "float32": "<f4",
    "float64": "<f8",
}
#: The fill values zarr v3 writes as text.
_SPECIAL_FILL = {"NaN": np.nan, "Infinity": np.inf, "-Infinity": -np.inf}


def zarr_version() -> str:
    """The installed zarr's version ("" if none)."""
    try:
        return metadata.version("zarr")
    except metadata.PackageNotFoundError:
        return ""


def checked(version: str | None = None) -> bool:
    """Whether zarr ``version`` (default: the installed one) is in `CHECKED_ZARR`."""
    version = zarr_version() if version is None else version
    return ".".join(version.split(".")[:2]) in CHECKED_ZARR


def array_metadata(folder: pathlib.Path) -> dict | None:
    """The ``zarr.json`` of the array stored in ``folder`` (None: none readable)."""
    try:
        meta = json.loads((pathlib.Path(folder) / "zarr.json").read_bytes())
    except (OSError, ValueError):
        return None
    return meta if isinstance(meta, dict) and meta.get("node_type") == "array" else None


def chunk_key(meta: dict, index: tuple[int, ...]) -> str:
    """The key (path in the array's folder, ``/``-separated) of chunk ``index`` of the
    array ``meta`` (its ``zarr.json``): zarr v3's ``default`` and ``v2`` encodings."""
    encoding = meta.get("chunk_key_encoding", {})
    name = encoding.get("name", "default")
    default_separator = "/" if name == "default" else "."
    separator = encoding.get("configuration", {}).get("separator", default_separator)
    parts = [str(i) for i in index]
    return separator.join(["c", *parts] if name == "default" else (parts or ["0"]))


def _plain(meta: dict) -> tuple[np.dtype | None, object, str] | None:
    """``(dtype, fill, separator)`` of an array stored as raw bytes (dtype None: text in
    ``vlen-utf8``), or None where it is stored otherwise."""
    codecs = meta.get("codecs") or []
    encoding = meta.get("chunk_key_encoding", {})
    separator = encoding.get("configuration", {}).get("separator", "/")
    grid = meta.get("chunk_grid", {})
    if (
        meta.get("zarr_format") != 3
        or len(codecs) != 1
        or meta.get("storage_transformers")
        or encoding.get("name") != "default"
        or separator not in ("/", ".")
        or grid.get("name") != "regular"
    ):
        return None
    codec, fill = codecs[0], meta.get("fill_value")
    if codec.get("name") == "vlen-utf8":
        ok = meta.get("data_type") == "string" and isinstance(fill, str)
        return (None, fill, separator) if ok and len(meta["shape"]) == 1 else None
    dtype = _DTYPES.get(meta.get("data_type"))
    endian = (codec.get("configuration") or {}).get("endian", "little")
    if codec.get("name") != "bytes" or dtype is None:
        return None
    dtype = np.dtype(dtype)
    if dtype.itemsize > 1 and endian != "little":
        return None
    fill = _SPECIAL_FILL.get(fill, fill) if isinstance(fill, str) else fill
    return dtype, np.asarray(fill, dtype=dtype), separator


class Written(NamedTuple):
    """A chunk file as written: its path, size and CRC-32 (size None: no file stored,
    the chunk being all fill)."""

    key: str
    size: int | None
    crc: int | None


class RawArray:
    """Writes whole chunks along the first axis of a zarr v3 array stored as raw bytes
    (see the module docstring), without zarr."""

    def __init__(
        self,
        folder: pathlib.Path,
        shape,
        chunks,
        dtype: np.dtype | None,
        fill,
        separator: str = "/",
    ):
        self.folder = folder
        self.shape = tuple(shape)
        self.chunks = tuple(chunks)
        self.dtype = dtype  # None: text (zarr's ``string``, ``vlen-utf8`` codec)
        self.fill = fill
        self.separator = separator
        self._folders: set[str] = set()  # made already

    @classmethod
    def of(cls, folder: pathlib.Path) -> "RawArray | None":
        """The writer of the array in ``folder``, or None where its chunks are not raw
        bytes (or the installed zarr is not one `checked`)."""
        meta = array_metadata(folder)
        plain = _plain(meta) if meta is not None and checked() else None
        if plain is None:
            return None
        dtype, fill, separator = plain
        chunks = meta["chunk_grid"]["configuration"]["chunk_shape"]
        return cls(pathlib.Path(folder), meta["shape"], chunks, dtype, fill, separator)

    def write(self, chunk: int, start: int, values) -> "Written | bool":
        """Store ``values`` (an array, or a list of row blocks written one after the
        other) as rows ``start, start + len(values)`` filling zarr chunk ``chunk`` along
        the first axis (the rest of the chunk: fill). Returns the `Written` file (its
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
            return Written(key, None, None)
        if text:
            blocks = [vlen_utf8(np.concatenate(blocks))]
        folder = os.path.dirname(key)
        if folder not in self._folders:
            os.makedirs(folder, exist_ok=True)
            self._folders.add(folder)
        return _replace(key, blocks, text)

    def _all_fill(self, v: np.ndarray) -> bool:
        """Whether every value of ``v`` is the fill value (decided by the first value for
        nearly every block of a trajectory: a full pass over every block would take the
        cores the solve runs on)."""
        if v.size == 0:
            return True
        if self.dtype is None:
            return all(x == self.fill for x in v.flat)
        nan_fill = self.dtype.kind == "f" and bool(np.isnan(self.fill))
        first = v.flat[0]
        if not (np.isnan(first) if nan_fill else first == self.fill):
            return False
        return bool(np.isnan(v).all() if nan_fill else (v == self.fill).all())


def _replace(key: str, blocks: list, text: bool) -> Written:
    """Write ``blocks`` (arrays, or one ``bytes`` where ``text``) to a temporary file and
    rename it over ``key``, so that a reader, or a process killed mid-write, never sees
    part of a chunk."""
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
    return Written(key, size, crc)


def written_file(key: str) -> Written:
    """The `Written` of a chunk file another writer (zarr) wrote, read back."""
    try:
        data = pathlib.Path(key).read_bytes()
    except FileNotFoundError:
        return Written(key, None, None)
    return Written(key, len(data), zlib.crc32(data))


def fsync(path: str) -> None:
    """Sync the file or folder ``path`` to disk."""
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def read_vlen_utf8(data: bytes) -> list[str]:
    """The items of a ``vlen-utf8`` chunk (`vlen_utf8`); `ValueError` if cut short."""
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


def vlen_utf8(items: np.ndarray) -> bytes:
    """A chunk of text in zarr's ``vlen-utf8`` encoding: the item count, then each item's
    length and UTF-8 bytes (little-endian uint32s)."""
    encoded = [str(x).encode("utf-8") for x in items]
    parts = [struct.pack("<I", len(encoded))]
    for b in encoded:
        parts += [struct.pack("<I", len(b)), b]
    return b"".join(parts)
