"""A store's integrity records: where each chunk's files are and how they are checked.

A done chunk's record holds the size and blake2b-256 digest of every array file of
the chunk; :class:`ChunkFiles` reads files as raw bytes and checks them against it
before zarr decodes anything, and :class:`Damage` names what it finds.
"""

from __future__ import annotations

import contextlib
import dataclasses
import hashlib
import os
import sys
from pathlib import Path
from typing import Any

import numpy as np

from neuroflock.workflows.dataset.layout import (
    ABSENT,
    ARRAYS,
    BLOSC_HEADER,
    DIGEST,
    ENTRY,
    INTEGRITY,
    MARKER,
    REPAIR,
    layout_from_meta,
)


@dataclasses.dataclass(frozen=True)
class Damage:
    """One damaged chunk file: the array, the chunk, its runs (store rows, inclusive)."""

    array: str
    chunk: int
    runs: tuple[int, int]
    reason: str

    def describe(self) -> str:
        a, b = self.runs
        return f"{self.array} chunk {self.chunk} (runs {a}..{b}): {self.reason}"


def _digest(data: bytes) -> bytes:
    return hashlib.blake2b(data, digest_size=DIGEST).digest()


def _blosc_problem(size: int, head: bytes) -> str | None:
    """Why a blosc frame of ``size`` bytes starting with ``head`` cannot be whole.

    A c-blosc frame's header records its total size; the decompressor trusts it, so a
    truncated file must be refused before it is decoded.
    """
    if size < BLOSC_HEADER:
        return f"is {'empty' if size == 0 else 'truncated'} ({size} bytes)"
    total = int.from_bytes(head[12:16], "little")
    if head[0] not in (1, 2) or total != size:
        return f"is truncated or corrupted ({size} bytes, its header says {total})"
    return None


class ChunkFiles:
    """Where a store keeps each chunk's files, and their checks against the records."""

    def __init__(self, root: Path, group: Any, meta: dict[str, Any]) -> None:
        self.root = root
        self.layout = layout_from_meta(meta)
        self.checksums = bool(meta.get("integrity"))
        self._meta = {name: group[name].metadata for name in (*ARRAYS, MARKER)}
        if self.checksums:
            self._meta[INTEGRITY] = group[INTEGRITY].metadata
        # An array with a zero-sized axis (no predator, no obstacles) stores no chunks.
        self._stored = {name: all(group[name].cdata_shape[1:]) for name in ARRAYS}

    @classmethod
    def of(cls, group: Any) -> ChunkFiles:
        return cls(Path(group.store.root) / group.path, group, dict(group.attrs))

    def runs(self, chunk: int) -> tuple[int, int]:
        rows = range(self.layout.runs)[self.layout.chunk_slice(chunk)]
        return rows[0], rows[-1]

    def key(self, name: str, chunk: int) -> str | None:
        """The store-relative path of ``name``'s file of ``chunk`` (None: it has none)."""
        if name in ARRAYS and not self._stored[name]:
            return None
        ndim = {MARKER: 1, INTEGRITY: 3}.get(name) or len(self.layout.shapes()[name])
        return f"{name}/{self._meta[name].encode_chunk_key((chunk, *([0] * (ndim - 1))))}"

    def path(self, name: str, chunk: int) -> Path | None:
        key = self.key(name, chunk)
        return None if key is None else self.root / key

    def done(self, chunk: int) -> bool:
        """Chunk ``chunk``'s marker, read as raw bytes (uncompressed: one byte, 1)."""
        try:
            return self.path(MARKER, chunk).read_bytes() == b"\x01"  # type: ignore[union-attr]
        except OSError:
            return False  # missing (not done) or unreadable (redone)

    def entry(self, name: str, chunk: int) -> bytes:
        """The record entry of ``name``'s file of ``chunk`` as it is on disk now."""
        path = self.path(name, chunk)
        try:
            data = path.read_bytes() if path is not None else None
        except FileNotFoundError:
            data = None
        if data is None:
            return ABSENT.to_bytes(8, "little") + bytes(DIGEST)
        return len(data).to_bytes(8, "little") + _digest(data)

    def record(self, chunk: int) -> dict[str, tuple[int, bytes]] | str:
        """Chunk ``chunk``'s recorded ``{array: (size, digest)}``, or why it is unusable."""
        try:
            raw = self.path(INTEGRITY, chunk).read_bytes()  # type: ignore[union-attr]
        except FileNotFoundError:
            return "its integrity record is missing"
        except OSError as exc:
            return f"its integrity record cannot be read ({exc.strerror})"
        if len(raw) != len(ARRAYS) * ENTRY:
            return f"its integrity record is damaged ({len(raw)} bytes)"
        out = {}
        for i, name in enumerate(ARRAYS):
            e = raw[i * ENTRY : (i + 1) * ENTRY]
            out[name] = (int.from_bytes(e[:8], "little"), e[8:])
        return out

    def check(
        self,
        name: str,
        chunk: int,
        *,
        done: bool,
        full: bool = True,
        record: dict[str, tuple[int, bytes]] | str | None = None,
    ) -> str | None:
        """Why ``name``'s file of ``chunk`` must not be decoded, or None if it may.

        A done chunk of a store with records is checked against them (``full``: size
        and checksum; else the size only). Other chunks (unfinished ones, or a store
        without records) get the checks that need no record: a done chunk's file
        exists, and a present file is a whole blosc frame.
        """
        path = self.path(name, chunk)
        key = self.key(name, chunk)
        if done and self.checksums:
            rec = self.record(chunk) if record is None else record
            if isinstance(rec, str):
                return rec
            size, digest = rec[name]
            try:
                if full:
                    data = path.read_bytes() if path is not None else None
                    now = None if data is None else len(data)
                else:
                    now = path.stat().st_size if path is not None else None
            except FileNotFoundError:
                now = None
            if size == ABSENT:
                return None if now is None else f"file {key} exists but none was recorded"
            if now is None:
                return f"file {key} is missing"
            if now != size:
                what = "is empty" if now == 0 else f"has {now} bytes"
                return f"file {key} {what}, {size} recorded (truncated or replaced)"
            if full and _digest(data) != digest:
                return f"file {key} does not match its checksum (altered)"
            return None
        if path is None:
            return None
        try:
            with open(path, "rb") as fh:
                size = os.fstat(fh.fileno()).st_size
                head = fh.read(BLOSC_HEADER)
        except FileNotFoundError:
            # zarr would read the fill value (NaN) for the runs of a done chunk.
            return f"file {key} is missing" if done else None
        problem = _blosc_problem(size, head)
        return None if problem is None else f"file {key} {problem}"

    def damage(self, chunks: list[int], *, full: bool = True) -> list[Damage]:
        """Every damaged file of the done chunks ``chunks``, one Damage per file."""
        found = []
        for c in chunks:
            rec = self.record(c) if self.checksums else None
            if isinstance(rec, str):  # no usable record: the whole chunk is suspect
                found.append(Damage("integrity", c, self.runs(c), rec))
                continue
            for name in ARRAYS:
                why = self.check(name, c, done=True, full=full, record=rec)
                if why is not None:
                    found.append(Damage(name, c, self.runs(c), why))
        return found

    def reset(self, chunks: list[int]) -> None:
        """Make ``chunks`` unfinished and empty: marker first, then record and data.

        Rewriting a short last chunk makes zarr read the old file to merge into it;
        deleting the files first means a damaged one is never decoded.
        """
        for c in chunks:
            for name in (MARKER, INTEGRITY, *ARRAYS):
                path = self.path(name, c) if name != INTEGRITY or self.checksums else None
                if path is not None:
                    with contextlib.suppress(FileNotFoundError):
                        path.unlink()


def damage_message(path: str | Path, damaged: list[Damage], chunks: int | None = None) -> str:
    """One line: the store, its damaged chunks (the first few), and how to repair them."""
    head = "; ".join(d.describe() for d in damaged[:3])
    more = f"; and {len(damaged) - 3} more" if len(damaged) > 3 else ""
    bad = len({d.chunk for d in damaged})
    count = f"{bad} chunk" if chunks is None else f"{bad} of {chunks} chunk"
    plural = "s" if (bad if chunks is None else chunks) != 1 else ""
    return f"dataset {str(path)!r} is damaged ({count}{plural}): {head}{more}; {REPAIR}"


def chunks_done(group: Any) -> np.ndarray:
    files = ChunkFiles.of(group)
    return np.array([files.done(c) for c in range(files.layout.chunks)], dtype=bool)


def write_record(group: Any, chunk: int) -> None:
    """Record the size and checksum of every file of ``chunk``, as read back from disk."""
    files = ChunkFiles.of(group)
    row = b"".join(files.entry(name, chunk) for name in ARRAYS)
    group[INTEGRITY][chunk] = np.frombuffer(row, np.uint8).reshape(len(ARRAYS), ENTRY)


_WARNED: set[str] = set()


def warn_no_records(path: Path) -> None:
    """Say once per process and store that it has no integrity records."""
    if str(path) in _WARNED:
        return
    _WARNED.add(str(path))
    print(
        f"neuroflock: warning: {path} has no integrity records (written before they "
        "existed): missing or truncated chunk files are found, altered bytes are not; "
        "for a checked store, run the same generate command with a new --out",
        file=sys.stderr,
    )
