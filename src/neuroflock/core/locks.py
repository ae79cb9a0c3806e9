"""An exclusive lock on an output folder, for jobs that write into it for a long time.

:func:`folder_lock` guards ``PATH`` with the lock file ``PARENT/.NAME.lock`` beside it
(beside, not inside: the folder may not exist yet, and a store's contents stay
exactly what its writer made). The file holds the holder's pid, host, start time and
job (JSON); a second writer gets a :class:`ConfigError` naming them.

How it works: the lock file is opened (created if needed) and locked with
``fcntl.flock(LOCK_EX | LOCK_NB)``. The kernel drops a flock when its process dies
however it dies (SIGKILL included), so a lock file left behind by a dead holder is
free to lock again: it is *stale*, and the next writer takes it over and says so.
A holder removes the file when it leaves. Because a stale file may be unlinked by a
releasing holder while another process opens it, the lock counts only once the
locked file descriptor is still the file at the lock's path (same device and inode).

Shared and network disks: Linux's NFS client maps ``flock`` onto NFS byte-range
locks, so on NFSv4 (or NFSv3 with a working lockd) the lock also excludes writers on
other hosts. Some mounts (NFS with ``nolock``, some FUSE or SMB set-ups) only lock
locally or refuse ``flock``. So a lock file that names another host is never taken
over automatically, even when ``flock`` succeeds: the error names its host and pid
and says to delete the file once that job is gone. Where ``flock`` is refused
(ENOLCK, EOPNOTSUPP, ...), the lock falls back to the file's existence and content
alone (created with ``O_CREAT | O_EXCL``; a same-host holder whose pid no longer
runs is stale); that fallback is best effort: two writers taking over one stale
lock in the same instant can both succeed.
"""

from __future__ import annotations

import contextlib
import dataclasses
import errno
import json
import os
import socket
import sys
import time
from collections.abc import Iterator
from datetime import datetime
from pathlib import Path
from typing import Any

from neuroflock.core.errors import ConfigError

try:  # POSIX only; without it every lock uses the O_EXCL fallback
    import fcntl
except ImportError:  # pragma: no cover - Windows
    fcntl = None  # type: ignore[assignment]

LOCK_SUFFIX = ".lock"
# flock refused by the file system (rather than held by someone): fall back.
_NO_FLOCK = {errno.ENOLCK, errno.EOPNOTSUPP, errno.ENOTSUP, errno.ENOSYS, errno.EINVAL}


@dataclasses.dataclass(frozen=True)
class LockHolder:
    """Who holds (or held) a lock: process id, host name, ISO start time, job."""

    pid: int
    host: str
    started: str
    what: str

    def describe(self) -> str:
        return f"pid {self.pid} on host {self.host}, started {self.started}"


def lock_path(path: str | Path) -> Path:
    """The lock file of folder ``path``: ``PARENT/.NAME.lock``.

    Symbolic links are resolved first, so two names of one folder share its lock.
    """
    path = Path(path).resolve()
    return path.parent / f".{path.name or 'root'}{LOCK_SUFFIX}"


def _this_holder(what: str) -> LockHolder:
    return LockHolder(
        pid=os.getpid(),
        host=socket.gethostname(),
        started=datetime.now().astimezone().isoformat(timespec="seconds"),
        what=what,
    )


def _read_holder(fd: int) -> LockHolder | None:
    """The holder recorded in the open lock file, or None if empty or unreadable."""
    try:
        data: Any = json.loads(os.pread(fd, 65536, 0).decode())
        return LockHolder(
            pid=int(data["pid"]),
            host=str(data["host"]),
            started=str(data["started"]),
            what=str(data.get("what", "job")),
        )
    except (OSError, ValueError, KeyError, TypeError):
        return None


def _await_holder(fd: int, seconds: float = 1.0) -> LockHolder | None:
    """The holder of a lock held elsewhere: its details are written just after its
    flock is taken, so a reader that came in between waits up to ``seconds`` for them
    (the error can then name the pid); None if they never come."""
    deadline = time.monotonic() + seconds
    while (holder := _read_holder(fd)) is None and time.monotonic() < deadline:
        time.sleep(0.02)
    return holder


def _alive(pid: int) -> bool:
    """Whether process ``pid`` runs on this host (signal 0 probes without signalling)."""
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # it exists, as another user's process
        return True
    return True


def _try_flock(fd: int) -> bool | None:
    """Lock ``fd`` exclusively without waiting: True, False (held elsewhere), None
    (the file system does not support flock)."""
    if fcntl is None:
        return None
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError:
        return False
    except OSError as exc:
        if exc.errno in _NO_FLOCK:
            return None
        raise
    return True


def _same_file(fd: int, path: Path) -> bool:
    """Whether ``fd`` is still the file at ``path`` (not unlinked or replaced)."""
    try:
        a, b = os.fstat(fd), os.stat(path)
    except FileNotFoundError:
        return False
    return (a.st_dev, a.st_ino) == (b.st_dev, b.st_ino)


def _held_error(folder: Path, lockfile: Path, holder: LockHolder | None, what: str) -> ConfigError:
    if holder is None:
        who = "another process (it has not written its details yet)"
    else:
        who = f"another neuroflock {holder.what} ({holder.describe()})"
    return ConfigError(
        f"{folder} is locked by {who}: wait for it to finish (or stop it) before running "
        f"{what} on it; if it is gone, delete {lockfile}"
    )


def _acquire(folder: Path, lockfile: Path, what: str) -> tuple[int, LockHolder | None]:
    """Take the lock: the open, locked descriptor and the stale holder taken over."""
    me = _this_holder(what)
    for _ in range(20):  # retries only when the file vanished or changed under us
        try:
            fd = os.open(lockfile, os.O_RDWR | os.O_CREAT | os.O_EXCL, 0o644)
            created = True
        except FileExistsError:
            try:
                fd = os.open(lockfile, os.O_RDWR)
            except FileNotFoundError:
                continue  # released between the two opens
            created = False
        try:
            locked = _try_flock(fd)
            if locked is False:
                raise _held_error(folder, lockfile, _await_holder(fd), what)
            if not _same_file(fd, lockfile):
                os.close(fd)  # unlinked by its holder meanwhile: try the new file
                continue
            stale = None if created else _read_holder(fd)
            if not created:
                if stale is None and locked is None:
                    # No flock and no details: its creator may be about to write them.
                    raise _held_error(folder, lockfile, None, what)
                if stale is not None and stale.host != me.host:
                    # flock may not reach across hosts on this disk: never guess.
                    raise _held_error(folder, lockfile, stale, what)
                if stale is not None and locked is None and _alive(stale.pid):
                    raise _held_error(folder, lockfile, stale, what)
                # Here the holder is gone: its flock was free (or its pid is dead).
            data = json.dumps(dataclasses.asdict(me)).encode()
            os.ftruncate(fd, 0)
            os.pwrite(fd, data, 0)
            os.fsync(fd)
            return fd, stale
        except BaseException:
            with contextlib.suppress(OSError):
                os.close(fd)
            raise
    raise ConfigError(f"cannot lock {folder}: {lockfile} keeps changing; try again")


def _release(fd: int, lockfile: Path) -> None:
    # Unlink before closing: while the flock is held nobody else can own this file, so
    # the name is removed only if it is still ours.
    with contextlib.suppress(OSError):
        if _same_file(fd, lockfile):
            os.unlink(lockfile)
    with contextlib.suppress(OSError):
        os.close(fd)  # drops the flock


@contextlib.contextmanager
def folder_lock(path: str | Path, what: str = "job", quiet: bool = False) -> Iterator[Path]:
    """Hold the exclusive lock of the folder ``path`` for the ``with`` block.

    Args:
      path: the folder to guard (it need not exist; its parent is created).
      what: the job's name, shown to a second writer (``generate``, ``train``...).
      quiet: do not print the note about a stale lock taken over.
    Yields:
      The lock file's path.
    Raises:
      ConfigError: another live process holds the lock (the message names its pid,
      host and start time), or a lock file names another host.
    """
    folder = Path(path).absolute()
    lockfile = lock_path(folder)
    try:
        lockfile.parent.mkdir(parents=True, exist_ok=True)
        fd, stale = _acquire(folder, lockfile, what)
    except OSError as exc:  # a read-only or foreign folder: the user's to fix
        raise ConfigError(
            f"cannot lock {folder}: cannot create {lockfile} ({exc.strerror or exc})"
        ) from None
    if stale is not None and not quiet:
        print(
            f"neuroflock: note: took over the stale lock of {folder} (its holder, "
            f"{stale.describe()}, is gone)",
            file=sys.stderr,
        )
    try:
        yield lockfile
    finally:
        _release(fd, lockfile)
