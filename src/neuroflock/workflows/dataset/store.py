"""Creating, opening and writing a store: the zarr side of a dataset.

A chunk is committed in the order that makes resuming exact: its arrays, then its
integrity record, then its ``done`` marker (:func:`write_chunk`).
"""

from __future__ import annotations

import contextlib
import os
import shutil
import uuid
from pathlib import Path
from typing import Any

import numpy as np

from neuroflock.core.errors import FileFormatError
from neuroflock.workflows.dataset.integrity import write_record
from neuroflock.workflows.dataset.layout import (
    ABSENT,
    ARRAYS,
    DIMS,
    ENTRY,
    FORMAT,
    HASH,
    INTEGRITY,
    MARKER,
    Layout,
    layout_from_meta,
)


def open_group(path: Path, mode: str = "r") -> Any:
    """The store's zarr group and metadata; FileFormatError if it is not a dataset."""
    import zarr

    if not path.exists():
        raise FileFormatError(f"dataset {str(path)!r} not found")
    try:
        group = zarr.open_group(str(path), mode=mode, zarr_format=3)
        meta = dict(group.attrs)
    except Exception:  # zarr raises many types for a foreign or damaged folder
        raise FileFormatError(
            f"{str(path)!r} is not a readable neuroflock dataset (corrupt or foreign)"
        ) from None
    if meta.get("format") != FORMAT:
        raise FileFormatError(
            f"{str(path)!r} is not a neuroflock dataset (format {meta.get('format')!r}, "
            f"expected {FORMAT!r})"
        )
    try:
        layout = layout_from_meta(meta)
        shapes = {
            **layout.shapes(),
            MARKER: (layout.chunks,),
            INTEGRITY: (layout.chunks, len(ARRAYS), ENTRY),
        }
        names = (*ARRAYS, MARKER, *((INTEGRITY,) if meta.get("integrity") else ()))
        for name in names:
            if tuple(group[name].shape) != shapes[name]:
                raise ValueError(name)
    except Exception:
        raise FileFormatError(
            f"{str(path)!r} is a damaged neuroflock dataset (missing or misshapen arrays)"
        ) from None
    return group, meta


def create_store(path: Path, meta: dict[str, Any]) -> None:
    """Create every array of the store with its final shape, then rename it to ``path``.

    Only under the output folder's lock (another run's temporary folder is not
    created beside it meanwhile).
    """
    import zarr
    from zarr.codecs import BloscCodec, BloscShuffle

    layout = layout_from_meta(meta)
    tmp = path.parent / f".{path.name}.creating-{uuid.uuid4().hex}"
    # Byte shuffling groups the float32s' exponent bytes: several times smaller than
    # plain zstd on trajectories. Deterministic, so equal data gives equal files.
    compressors = [BloscCodec(cname="zstd", clevel=5, shuffle=BloscShuffle.shuffle)]
    try:
        group = zarr.open_group(str(tmp), mode="w", zarr_format=3)
        for name, shape in layout.shapes().items():
            chunks = (layout.chunk_runs, *(max(s, 1) for s in shape[1:]))
            group.create_array(
                name,
                shape=shape,
                chunks=chunks,
                dtype="float32",
                fill_value=np.nan,
                compressors=compressors,
                dimension_names=DIMS[name],
            )
        group.create_array(
            MARKER,
            shape=(layout.chunks,),
            chunks=(1,),
            dtype="uint8",
            fill_value=0,
            compressors=None,
            dimension_names=("chunk",),
        )
        # One chunk (one file) per chunk of runs: workers write their own rows only.
        group.create_array(
            INTEGRITY,
            shape=(layout.chunks, len(ARRAYS), ENTRY),
            chunks=(1, len(ARRAYS), ENTRY),
            dtype="uint8",
            fill_value=0,
            compressors=None,
            dimension_names=("chunk", "array", "byte"),
            attributes={
                "hash": HASH,
                "arrays": list(ARRAYS),
                "entry": "uint64 little-endian size of the array's chunk file, then its "
                f"{HASH} digest; size {ABSENT} if zarr stored no file",
            },
        )
        group.attrs.update(meta)
        if path.is_dir():
            path.rmdir()  # an empty folder (checked by the caller) is replaced
        os.rename(tmp, path)
    finally:
        if tmp.exists():
            shutil.rmtree(tmp, ignore_errors=True)


def remove_partial_files(path: Path) -> None:
    """Delete zarr's temporary ``*.partial`` files left by a killed writer.

    Every file of the store (arrays, markers, integrity records) is written by zarr
    under such a name and renamed into place, so this covers all of them.
    """
    for root, _dirs, files in os.walk(path):
        for f in files:
            if f.endswith(".partial"):
                with contextlib.suppress(OSError):
                    os.unlink(os.path.join(root, f))


def mark_done(group: Any, chunk: int) -> None:
    """Set chunk ``chunk``'s marker: only after all its arrays and its record are written."""
    group[MARKER][chunk] = 1


def write_chunk(group: Any, layout: Layout, chunk: int, arrays: dict[str, np.ndarray]) -> None:
    """Write a computed chunk's arrays, its record, then its marker (the order makes
    resuming exact: a chunk counts as done only once all of it is on disk)."""
    rows = layout.chunk_slice(chunk)
    for name in ARRAYS:
        group[name][rows] = arrays[name]
    if group.attrs.get("integrity"):  # a store from before records gets none
        write_record(group, chunk)
    mark_done(group, chunk)
