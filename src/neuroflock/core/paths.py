"""Output paths checked before any work starts.

A command that computes for minutes and then finds its ``--out`` unusable (a regular
file where a folder should be, a folder it may not write, a full disk) loses the
results with a traceback. :func:`check_output_dir` and :func:`check_output_file` are
called by every command before its work: they create the folder, write and remove a
probe file in it, and compare the free space with an estimate of the output's size.
Each failure is a :class:`~neuroflock.core.errors.ConfigError` with one line naming
the path.
"""

from __future__ import annotations

import contextlib
import os
import shutil
import socket
import tempfile
from os import fsencode, pathconf
from pathlib import Path

from neuroflock.core.budget import fmt_bytes
from neuroflock.core.errors import ConfigError

PROBE_BYTES = 4096
"""Size of the probe file: one block, so a full disk fails the probe itself."""
FILE_ROOM = 40
"""Characters a written file's name gains while it is written: it is written as
``.NAME.partial-HOST-PID-RANDOM.tmp`` and renamed (HOST counted apart)."""
FOLDER_ROOM = 6
"""Characters an output folder's name gains in its lock file ``.NAME.lock`` beside it."""
PATH_ROOM = 128
"""Characters kept free below the path-length limit for the files written inside."""


def _limits(p: Path) -> tuple[int, int]:
    """NAME_MAX and PATH_MAX of the file system of ``p``'s nearest existing folder."""
    probe = p
    while probe.parent != probe:
        try:
            if probe.is_dir():
                break
        except OSError:
            pass
        probe = probe.parent
    try:
        return pathconf(probe, "PC_NAME_MAX"), pathconf(probe, "PC_PATH_MAX")
    except (OSError, ValueError):
        return 255, 4096


def _check_lengths(p: Path, what: str, room: int) -> None:
    """A path whose names (or whole) exceed what the file system takes fails here, in
    one line, rather than as ``OSError: File name too long`` after the work. The last
    name needs ``room`` characters more (its temporary or lock name)."""
    full = p.absolute()
    name_max, path_max = _limits(full)
    parts = full.parts[1:]
    for i, part in enumerate(parts):
        need = room if i == len(parts) - 1 else 0
        if len(fsencode(part)) + need > name_max:
            extra = f", and neuroflock needs {need} more for its temporary or lock name"
            raise ConfigError(
                f"{what} {str(p)[:60]!r}... has a name of {len(part)} characters: this file "
                f"system takes {name_max}{extra if need else ''}"
            )
    if len(fsencode(str(full))) + PATH_ROOM > path_max:
        raise ConfigError(
            f"{what} is a path of {len(str(full))} characters: this file system takes "
            f"{path_max}, less {PATH_ROOM} for the files written inside"
        )


def _reason(exc: OSError) -> str:
    return exc.strerror or str(exc)


def _make_folder(path: Path, label: str) -> list[Path]:
    """Create ``path`` and missing parents; return the folders created (deepest last)."""
    missing = []
    probe = path
    while not probe.exists():
        missing.append(probe)
        if probe.parent == probe:
            break
        probe = probe.parent
    if probe.exists() and not probe.is_dir():
        raise ConfigError(f"cannot create {label} {str(path)!r}: {str(probe)!r} is not a folder")
    created = []
    try:
        for folder in reversed(missing):
            folder.mkdir()
            created.append(folder)
    except FileExistsError:
        # Another process made it meanwhile: fine as long as it is a folder.
        if not path.is_dir():
            _remove(created)
            raise ConfigError(f"cannot create {label} {str(path)!r}: it is not a folder") from None
    except OSError as exc:
        _remove(created)
        raise ConfigError(f"cannot create {label} {str(path)!r}: {_reason(exc)}") from None
    return created


def _remove(created: list[Path]) -> None:
    # Leave nothing behind on failure: only the (empty) folders made here.
    for folder in reversed(created):
        with contextlib.suppress(OSError):
            folder.rmdir()


def free_bytes(path: str | Path) -> int:
    """Free bytes (for an unprivileged user) on the file system of ``path``'s nearest
    existing folder."""
    p = Path(path).absolute()
    while not p.exists() and p.parent != p:
        p = p.parent
    return shutil.disk_usage(p).free


def check_output_dir(path: str | Path, estimate_bytes: int = 0, *, what: str = "--out") -> Path:
    """Make sure the folder ``path`` can hold the output, before any work.

    Creates it (and its parents), writes and removes a probe file of
    :data:`PROBE_BYTES`, and checks that its file system has ``estimate_bytes`` free.
    An existing folder is fine (commands resume or overwrite inside it). On failure
    the folders created here are removed again and a ConfigError names ``what`` and
    the path.

    Returns:
      ``path`` as a :class:`~pathlib.Path`.
    """
    p = Path(path).expanduser()
    _check_lengths(p, what, FOLDER_ROOM)
    if p.exists() and not p.is_dir():
        raise ConfigError(f"{what} {str(p)!r} exists and is not a folder")
    _check_folder(p, estimate_bytes, f"{what} folder")
    return p


def check_output_file(path: str | Path, estimate_bytes: int = 0, *, what: str = "--out") -> Path:
    """Make sure the file ``path`` can be written, before any work.

    ``path`` must not be a folder; its folder is checked (created, probed, free space)
    as by :func:`check_output_dir`. The file itself is not created: outputs are
    written under a temporary name beside it and renamed into place
    (:func:`neuroflock.core.io.atomic_path`), so only the folder's permissions count.
    """
    p = Path(path).expanduser()
    _check_lengths(p, what, FILE_ROOM + len(socket.gethostname()))
    if p.is_dir():
        raise ConfigError(f"{what} {str(p)!r} is a folder, not a file")
    if not p.name or p.name in (".", ".."):
        raise ConfigError(f"{what} {str(path)!r} names no file")
    _check_folder(p.parent, estimate_bytes, f"the folder of {what}")
    return p


def _check_folder(p: Path, estimate_bytes: int, label: str) -> None:
    created = _make_folder(p, label)
    try:
        _probe(p, label)
        free = shutil.disk_usage(p).free
        if estimate_bytes > free:
            raise ConfigError(
                f"not enough free space in {label} {str(p)!r}: the output needs about "
                f"{fmt_bytes(estimate_bytes)}, {fmt_bytes(free)} are free"
            )
    except ConfigError:
        _remove(created)
        raise


def _probe(folder: Path, label: str) -> None:
    try:
        fd, name = tempfile.mkstemp(prefix=".neuroflock-probe-", dir=folder)
    except OSError as exc:
        raise ConfigError(f"cannot write in {label} {str(folder)!r}: {_reason(exc)}") from None
    try:
        # Written and synced: a full disk fails here rather than after the work.
        os.write(fd, b"\0" * PROBE_BYTES)
        os.fsync(fd)
    except OSError as exc:
        raise ConfigError(f"cannot write in {label} {str(folder)!r}: {_reason(exc)}") from None
    finally:
        os.close(fd)
        with contextlib.suppress(OSError):
            os.unlink(name)
