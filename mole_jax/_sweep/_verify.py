"""Checking a sweep store's chunks: each chunk flagged done against its checksum record.

Before a chunk's flag, the store writes its checksum record (`CHECKSUMS`: the size and
CRC-32 of each of its files, computed from the bytes as they were written, and which of
them were left unstored as all fill). `verify_store` (``mole-jax sweep --verify``) checks
every flagged chunk's files against it: a file cut short, altered, missing, or a flag
without its record; ``--resume`` (`SweepStore.repair`) clears the flags of the chunks that
fail, so that they run again. A store of another format (`FORMAT`) is refused.
"""

import dataclasses
import json
import pathlib
import struct
import zlib

import numpy as np

from ._template import CHECKSUMS, FORMAT, INFO, StoreError
from ._zarr_raw import read_vlen_utf8


def check_format(path, info: dict) -> None:
    """Refuse a store whose layout (its ``info``'s ``format``) is not `FORMAT`."""
    if info.get("format") != FORMAT:
        raise StoreError(
            f"{path} is a sweep store of format {info.get('format')!r}; this mole_jax reads "
            f"format {FORMAT}"
        )


def flagged(flags) -> set[int]:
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
    but a file is missing, cut short or altered); ``corrupt`` maps each such chunk to
    why, naming its files."""

    path: pathlib.Path
    num_chunks: int
    chunk_size: int
    rows: np.ndarray
    verified: list[int]
    missing: list[int]
    corrupt: dict[int, str]

    @property
    def clean(self) -> bool:
        return not self.missing and not self.corrupt

    def members(self, chunks) -> np.ndarray:
        """The members held by ``chunks``, sorted."""
        c = self.chunk_size
        parts = [self.rows[i * c : (i + 1) * c] for i in chunks]
        m = np.concatenate(parts) if parts else np.zeros(0, dtype=np.int64)
        return np.sort(m[m >= 0])


def check_chunks(path, rows, chunk_size, num_chunks, done) -> StoreCheck:
    """`StoreCheck` of the store at ``path`` (its ``rows`` and layout): the chunks
    ``done`` checked one by one against their checksum records."""
    corrupt = {}
    for i in sorted(done):
        if why := _check_record(path, i):
            corrupt[i] = why
    return StoreCheck(
        path=pathlib.Path(path),
        num_chunks=num_chunks,
        chunk_size=chunk_size,
        rows=rows,
        verified=sorted(set(done) - set(corrupt)),
        missing=sorted(set(range(num_chunks)) - set(done)),
        corrupt=corrupt,
    )


def _check_record(path: pathlib.Path, chunk: int) -> str | None:
    """Why chunk ``chunk``'s files differ from its checksum record (None: they do not)."""
    name = f"{CHECKSUMS}/c.{chunk}"
    try:
        record = json.loads(read_vlen_utf8((path / name).read_bytes())[0])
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


def verify_store(path: str | pathlib.Path) -> StoreCheck:
    """Check the sweep store at ``path`` (a ``.zarr`` folder) without its sweep file:
    every chunk flagged done against its checksum record; `StoreError` if ``path`` is no
    sweep store (of this format)."""
    import zarr

    path = pathlib.Path(path)
    if not (path / "zarr.json").is_file():
        raise StoreError(f"{path} is no zarr store (no {path / 'zarr.json'})")
    try:
        group = zarr.open_group(path, mode="r")
        info = json.loads(group.attrs[INFO])
        num_chunks, chunk_size = int(info["num_chunks"]), int(info["chunk_size"])
    except Exception:  # noqa: BLE001  (any reason it cannot be read as ours)
        raise StoreError(f"{path} is not a mole_jax sweep store") from None
    check_format(path, info)
    try:
        rows = np.asarray(group["member"][:], dtype=np.int64)
        done = flagged(group["chunk_done"])
    except Exception as e:  # noqa: BLE001
        raise StoreError(f"{path}: its template is unreadable ({type(e).__name__}: {e})") from None
    return check_chunks(path, rows, chunk_size, num_chunks, done)
