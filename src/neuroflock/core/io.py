"""Files: atomic writes, bounded JSON parsing and the trajectory store.

Every file is written under a temporary name in its target folder and renamed
into place, so a killed job never leaves a half-written file under the real name.
The temporary name is recognisable, ``.NAME.partial-HOST-PID-RANDOM.tmp`` beside
``NAME``, and the next writer of ``NAME`` removes the ones a dead writer left (see
:func:`atomic_path`), so a SIGKILL leaves no litter behind for long.

Trajectory files are ``.npz`` archives read with ``allow_pickle=False`` (loading
never executes code from the file) that carry their format tag, package version
and the run's config as JSON. Reading treats them as hostile: every array's header
(dtype, shape) is checked against the others and against the archive's stated
sizes before any data is read, so random bytes, a truncated file or a foreign
archive give a one-line :class:`~neuroflock.core.errors.FileFormatError`.
"""

from __future__ import annotations

import contextlib
import json
import math
import os
import re
import secrets
import socket
import time
import tokenize
import zipfile
import zlib
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np

from neuroflock.core.errors import FileFormatError
from neuroflock.core.trajectory import Trajectory
from neuroflock.core.version import __version__

TRAJECTORY_FORMAT = "neuroflock-trajectory-v1"
_ARRAYS = ("pos", "vel", "acc", "pred_pos", "pred_vel", "obstacles", "target")

TEMP_MARK = "partial"
"""Tag in the temporary names of :func:`atomic_path`: ``.NAME.partial-HOST-PID-RANDOM.tmp``."""
STALE_TEMP_SECONDS = 24 * 3600.0
"""Age after which any writer's temporary file counts as abandoned (other hosts too)."""
MAX_JSON_DEPTH = 32
"""Deepest nesting of lists/objects :func:`loads_json` accepts."""
MAX_TRAJECTORY_BYTES = 2**33
"""Largest total (uncompressed) array data :func:`load_trajectory` reads: 8 GiB."""
MAX_TRAJECTORY_META_BYTES = 16 * 2**20
"""Largest metadata string of a trajectory file (bytes of its UTF-32 array)."""
_ERRORS = (
    OSError,
    ValueError,
    KeyError,
    EOFError,
    zipfile.BadZipFile,
    zlib.error,
    NotImplementedError,  # an archive member in an unsupported compression
    RuntimeError,  # an encrypted archive member
    OverflowError,
    MemoryError,
    SyntaxError,  # a mangled .npy header (NumPy parses it as a Python literal)
    tokenize.TokenError,  # ... or cannot even tokenize it
)
"""What zipfile and NumPy's npy reader raise on damaged input."""


# --- atomic writes ---------------------------------------------------------------------


def _host() -> str:
    # No "-" (it separates the temp name's parts) and nothing a file name cannot hold.
    return re.sub(r"[^A-Za-z0-9_.]", "_", socket.gethostname() or "host")[:32]


def _pid_alive(pid: int) -> bool:
    """Whether process ``pid`` exists on this machine (True when unsure)."""
    if pid <= 0 or os.name != "posix":  # os.kill(0, ...) would signal our own group
        return True
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except OSError:  # PermissionError: it exists under another user
        return True
    return True


def stale_temps(path: str | Path) -> list[Path]:
    """Temporary files of :func:`atomic_path` for ``path`` whose writers are gone.

    A temp ``.NAME.partial-HOST-PID-RANDOM.tmp`` is stale when HOST is this machine
    and process PID no longer exists, or when it is older than
    :data:`STALE_TEMP_SECONDS` (a writer on another machine cannot be asked). Temps
    of older neuroflock versions (``.NAME.XXXXXXXX.tmp``, named by ``tempfile``)
    always are: no current writer makes them. Temps of live writers are never listed.
    """
    path = Path(path)
    name = re.escape(path.name)
    ours = re.compile(
        rf"^\.{name}\.{TEMP_MARK}-(?P<host>[A-Za-z0-9_.]+)-(?P<pid>\d+)-[0-9a-f]+\.tmp$"
    )
    legacy = re.compile(rf"^\.{name}\.[a-z0-9_]{{8}}\.tmp$")
    host, now, out = _host(), time.time(), []
    try:
        entries = list(os.scandir(path.parent))
    except OSError:
        return []
    for entry in entries:
        m = ours.match(entry.name)
        if not (m or legacy.match(entry.name)):
            continue
        try:
            if not entry.is_file(follow_symlinks=False):
                continue
            age = now - entry.stat(follow_symlinks=False).st_mtime
        except OSError:  # removed meanwhile
            continue
        if (
            m is None
            or age > STALE_TEMP_SECONDS
            or (m["host"] == host and not _pid_alive(int(m["pid"])))
        ):
            out.append(Path(entry.path))
    return out


@contextlib.contextmanager
def atomic_path(path: str | Path) -> Iterator[Path]:
    """Yield a temporary path beside ``path``; rename it to ``path`` on success.

    The temporary file is ``.NAME.partial-HOST-PID-RANDOM.tmp`` in ``path``'s folder
    (created), with the usual permissions under the umask. On an exception it is
    removed; a SIGKILL leaves it, so before writing, the writer removes the stale
    temps of the same target (:func:`stale_temps`: their process is gone, or they are
    a day old), never a live writer's.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    for old in stale_temps(path):
        with contextlib.suppress(OSError):  # best effort: another writer may race us
            old.unlink()
    while True:
        tmp_path = path.with_name(
            f".{path.name}.{TEMP_MARK}-{_host()}-{os.getpid()}-{secrets.token_hex(4)}.tmp"
        )
        try:
            # O_EXCL: never share a temp; mode 0o666 lets the umask decide as for open().
            fd = os.open(tmp_path, os.O_CREAT | os.O_EXCL | os.O_WRONLY, 0o666)
        except FileExistsError:
            continue
        os.close(fd)
        break
    try:
        yield tmp_path
        os.replace(tmp_path, path)
    finally:
        if tmp_path.exists():
            tmp_path.unlink()


def write_text(path: str | Path, text: str) -> None:
    """Write ``text`` to ``path`` atomically."""
    with atomic_path(path) as tmp:
        tmp.write_text(text)


def write_json(path: str | Path, data: Any) -> None:
    """Write ``data`` as indented JSON, atomically."""
    write_text(path, json.dumps(data, indent=2, sort_keys=False) + "\n")


# --- bounded JSON ------------------------------------------------------------------------


def json_depth_exceeds(value: Any, limit: int) -> bool:
    """Whether ``value`` nests lists/dicts deeper than ``limit`` (iterative: no recursion)."""
    stack = [(value, 1)]
    while stack:
        item, depth = stack.pop()
        if isinstance(item, dict):
            children: Any = item.values()
        elif isinstance(item, list):
            children = item
        else:
            continue
        if depth > limit:
            return True
        stack.extend((c, depth + 1) for c in children)
    return False


def loads_json(raw: bytes | str, where: str, max_depth: int = MAX_JSON_DEPTH) -> Any:
    """Parse untrusted JSON; FileFormatError (one line, naming ``where``) if it is not.

    Refuses invalid UTF-8 or JSON, integers beyond Python's digit limit and nesting
    deeper than ``max_depth`` (the C parser recurses per level: 100,000 ``[`` would
    be a RecursionError). NaN and Infinity parse as floats: callers check numbers.
    """
    deep = f"{where!r} is not readable JSON: nested deeper than {max_depth} levels"
    try:
        text = raw.decode("utf-8") if isinstance(raw, bytes) else raw
        doc = json.loads(text)
    except RecursionError:
        raise FileFormatError(deep) from None
    except (UnicodeDecodeError, ValueError) as exc:  # JSONDecodeError is a ValueError
        first = (str(exc).splitlines() or [type(exc).__name__])[0]
        raise FileFormatError(f"{where!r} is not readable JSON: {first:.200}") from None
    if json_depth_exceeds(doc, max_depth):
        raise FileFormatError(deep)
    return doc


# --- trajectories ------------------------------------------------------------------------


def save_trajectory(path: str | Path, traj: Trajectory, config: dict[str, Any]) -> None:
    """Store ``traj`` with its run ``config`` (a plain dict) in an ``.npz`` file.

    The metadata carries ``dt``, ``eta``, the config and ``nonfinite`` (``None``, or
    where the run stopped because its state went non-finite: see
    :class:`~neuroflock.core.trajectory.Trajectory`).
    """
    meta = {
        "format": TRAJECTORY_FORMAT,
        "version": __version__,
        "dt": float(traj.dt),
        "eta": int(traj.eta),
        "config": config,
        "nonfinite": traj.nonfinite,
    }
    arrays = {k: getattr(traj, k) for k in _ARRAYS}
    if traj.time_steps is not None:
        arrays["time_steps"] = np.asarray(traj.time_steps, np.int64)
    # Stored, not deflated: float32 states barely compress (9% smaller at 15x the
    # write time, 10,000 agents; benchmarks/trajectory_io.py). The reader takes both.
    with atomic_path(path) as tmp, open(tmp, "wb") as fh:
        np.savez(fh, meta=np.array(json.dumps(meta)), **arrays)


def _member_header(zf: zipfile.ZipFile, name: str) -> tuple[tuple[int, ...], np.dtype]:
    """Shape and dtype of the ``.npy`` member ``name``, from its header only."""
    info = zf.getinfo(f"{name}.npy")
    with zf.open(info) as fh:
        version = np.lib.format.read_magic(fh)
        if version == (1, 0):
            shape, _, dtype = np.lib.format.read_array_header_1_0(fh)
        elif version == (2, 0):
            shape, _, dtype = np.lib.format.read_array_header_2_0(fh)
        else:
            raise ValueError(f"npy version {version}")
        header_bytes = fh.tell()
    if dtype.hasobject or dtype.kind not in ("i" if name == "time_steps" else "fU"):
        raise ValueError(f"{name} has dtype {dtype}")
    # The declared data must fit in the member's stated size: a lying header cannot
    # make the reader allocate more than the archive says it holds.
    if header_bytes + math.prod(shape) * dtype.itemsize > info.file_size:
        raise ValueError(f"{name} declares more data than the archive holds")
    return tuple(shape), dtype


def _check_time_steps(steps: np.ndarray, states: int, acc: int, eta: int) -> str | None:
    """The first problem of a thinned record's ``time_steps``, or None (see Trajectory)."""
    if steps.ndim != 1 or len(steps) != states:
        return f"time_steps has shape {steps.shape}, expected ({states},), one per state"
    if steps[0] != 0 or np.any(np.diff(steps) <= 0) or steps[-1] % eta:
        return "time_steps must increase from 0 to a multiple of eta"
    if steps[-1] > 10**12:
        return f"time_steps reach {steps[-1]}, beyond any run"
    want = int(np.count_nonzero((steps % eta == 0) & (steps < steps[-1])))
    if acc != want:
        return f"acc has {acc} control steps, but time_steps keeps {want}"
    return None


def _check_shapes(
    shapes: dict[str, tuple[int, ...]], dtypes: dict[str, np.dtype], eta: int, thinned: bool
) -> str | None:
    """The first inconsistency of the arrays' headers, or None (see Trajectory)."""
    for k in _ARRAYS:
        if dtypes[k].kind != "f":
            return f"array {k} has dtype {dtypes[k]}, expected floating point"
    pos = shapes["pos"]
    if len(pos) != 4 or pos[1] < 1 or pos[3] not in (2, 3):
        return f"pos has shape {pos}, expected (B, K*eta+1, n, d) with d = 2 or 3"
    b, s1, n, d = pos
    k = shapes["acc"][1] if len(shapes["acc"]) == 4 else -1
    pred = shapes["pred_pos"]
    want = {
        "vel": pos,
        "acc": (b, k, n, d),
        "pred_pos": (b, s1, pred[2] if len(pred) == 4 else -1, d),
        "pred_vel": pred,
        "target": (b, d),
    }
    for key, shape in want.items():
        if shapes[key] != shape or -1 in shape:
            return f"array {key} has shape {shapes[key]}, inconsistent with pos {pos}"
    if not thinned and k * eta + 1 != s1:
        return f"pos has {s1} time steps, but acc has {k} control steps of eta = {eta}"
    obst = shapes["obstacles"]
    if len(obst) != 3 or obst[0] != b or obst[2] != 6:
        return f"array obstacles has shape {obst}, expected ({b}, M, 6)"
    return None


def _check_meta(meta: Any, batch: int, control_steps: int | None) -> str | None:
    """The first bad field of a trajectory file's metadata, or None."""
    if not isinstance(meta, dict):
        return "its metadata is not an object"

    def number(key: str) -> bool:
        v = meta.get(key)
        ok = isinstance(v, int | float) and not isinstance(v, bool)
        return ok and abs(v) < 1e300 and math.isfinite(float(v)) and v > 0

    if not number("dt"):
        return f"dt must be a finite number > 0, got {meta.get('dt')!r:.40}"
    eta = meta.get("eta")
    if not isinstance(eta, int) or isinstance(eta, bool) or not 1 <= eta <= 10**6:
        return f"eta must be an integer >= 1, got {eta!r:.40}"
    if not isinstance(meta.get("config"), dict):
        return "config must be an object"
    nf = meta.get("nonfinite")
    if nf is not None and control_steps is not None:
        step, flocks = (nf.get("step"), nf.get("flocks")) if isinstance(nf, dict) else (0, 0)
        ints = isinstance(flocks, list) and all(
            isinstance(f, int) and not isinstance(f, bool) for f in flocks
        )
        if not (
            isinstance(step, int)
            and not isinstance(step, bool)
            and step == control_steps
            and ints
            and flocks
            and flocks == sorted(set(flocks))
            and flocks[0] >= 0
            and flocks[-1] < batch
        ):
            return (
                "nonfinite must be {step: the number of control steps kept, flocks: "
                f"sorted flock indices}}, got {nf!r:.80}"
            )
    return None


def load_trajectory(path: str | Path) -> tuple[Trajectory, dict[str, Any]]:
    """Read a trajectory file written by :func:`save_trajectory`.

    Returns the trajectory and the run's config dict. Raises FileFormatError (one
    line) for a missing, corrupt, truncated, foreign or inconsistent file: arrays
    missing, not floating point, of shapes that do not fit together (pos and vel
    ``(B, K*eta+1, n, d)``, acc ``(B, K, n, d)``, predator ``(B, K*eta+1, P, d)``,
    obstacles ``(B, M, 6)``, target ``(B, d)``) or not finite; ``dt`` not a finite
    number > 0, ``eta`` not an integer >= 1, the config not an object.
    """
    path = Path(path)
    where = repr(str(path))
    if not path.is_file():
        raise FileFormatError(f"trajectory file {where} not found")
    unreadable = f"{where} is not a readable neuroflock trajectory file (corrupt or foreign)"
    invalid = f"{where} is not a valid neuroflock trajectory file"
    try:
        with zipfile.ZipFile(path) as zf:
            names = set(zf.namelist())
            missing = [k for k in ("meta", *_ARRAYS) if f"{k}.npy" not in names]
            if missing:
                raise FileFormatError(f"{unreadable}: no {', '.join(missing)}")
            thinned = "time_steps.npy" in names
            members = ("meta", *_ARRAYS, *(("time_steps",) if thinned else ()))
            headers = {k: _member_header(zf, k) for k in members}
            total = sum(zf.getinfo(f"{k}.npy").file_size for k in headers)
            if total > MAX_TRAJECTORY_BYTES:
                raise FileFormatError(
                    f"{invalid}: {total:,} bytes of arrays, more than {MAX_TRAJECTORY_BYTES:,}"
                )
            shapes = {k: h[0] for k, h in headers.items()}
            dtypes = {k: h[1] for k, h in headers.items()}
            if shapes["meta"] != () or dtypes["meta"].kind != "U":
                raise FileFormatError(f"{invalid}: its metadata is not a string")
            if dtypes["meta"].itemsize > MAX_TRAJECTORY_META_BYTES:
                raise FileFormatError(f"{invalid}: its metadata is larger than 16 MiB")
            with zf.open("meta.npy") as fh:
                text = str(np.lib.format.read_array(fh, allow_pickle=False))
            meta = loads_json(text, str(path))
            if not isinstance(meta, dict) or meta.get("format") != TRAJECTORY_FORMAT:
                got = meta.get("format") if isinstance(meta, dict) else None
                raise FileFormatError(
                    f"{where} has format {got!r:.60}, expected {TRAJECTORY_FORMAT!r}"
                )
            problem = _check_meta(meta, 0, None)
            if problem is None:
                problem = _check_shapes(shapes, dtypes, meta["eta"], thinned)
            steps = None
            control_steps = shapes["acc"][1] if problem is None else 0
            if problem is None and thinned:
                with zf.open("time_steps.npy") as fh:
                    steps = np.lib.format.read_array(fh, allow_pickle=False).astype(np.int64)
                problem = _check_time_steps(steps, shapes["pos"][1], shapes["acc"][1], meta["eta"])
                control_steps = int(steps[-1]) // meta["eta"] if problem is None else 0
            if problem is None:
                problem = _check_meta(meta, shapes["pos"][0], control_steps)
            if problem is not None:
                raise FileFormatError(f"{invalid}: {problem}")
            arrays = {}
            for k in _ARRAYS:
                with zf.open(f"{k}.npy") as fh:
                    arrays[k] = np.lib.format.read_array(fh, allow_pickle=False)
    except FileFormatError:
        raise
    except _ERRORS as exc:
        detail = (str(exc).splitlines() or [type(exc).__name__])[0]
        raise FileFormatError(f"{unreadable}: {detail:.200}") from None
    for k, a in arrays.items():
        if a.shape != shapes[k] or not np.all(np.isfinite(a)):
            raise FileFormatError(f"{invalid}: array {k} has non-finite values")
    traj = Trajectory(
        **arrays,
        dt=float(meta["dt"]),
        eta=int(meta["eta"]),
        nonfinite=meta.get("nonfinite"),
        time_steps=steps,
    )
    return traj, meta["config"]
