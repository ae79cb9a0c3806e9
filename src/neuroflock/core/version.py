"""The package version, in a source checkout its git commit, and the stamp of the
machine a result came from (:func:`run_stamp`)."""

from __future__ import annotations

import os
import platform
import socket
import subprocess
from pathlib import Path

__version__ = "0.1.0"

STAMP_FILE = "stamp.json"
"""In a results folder (a reproduce run, a sweep): :func:`run_stamp` and its profile."""


def git_commit() -> str | None:
    """``git rev-parse HEAD`` of the source checkout this package runs from, else None.

    Only a source checkout counts (the folder three levels above this file holds
    ``.git`` and ``pyproject.toml``), so an installed copy never reports the commit
    of an unrelated repository around it.
    """
    here = Path(__file__).resolve()
    # src/neuroflock/core/version.py in a checkout; an installed copy may sit fewer
    # than four folders deep, or in site-packages with no .git/src beside it.
    root = here.parents[3] if len(here.parents) > 3 else here.parent
    if not (
        (root / ".git").exists()
        and (root / "pyproject.toml").is_file()
        and (root / "src" / "neuroflock" / here.parent.name / here.name).is_file()
    ):
        return None
    try:
        out = subprocess.run(
            ["git", "rev-parse", "HEAD"],
            cwd=root,
            capture_output=True,
            text=True,
            timeout=10,
            check=False,
        )
    except (OSError, subprocess.SubprocessError):
        return None
    commit = out.stdout.strip()
    return commit if out.returncode == 0 and len(commit) == 40 else None


def run_stamp() -> dict[str, str | int | None]:
    """Where a result comes from: the package version, the git commit (None outside a
    checkout), the host name, and the machine in words (CPU model, core count, OS), as
    the results pages print it beside every table."""
    return {
        "version": __version__,
        "git_commit": git_commit(),
        "host": socket.gethostname(),
        "machine": f"{_cpu_model()}, {os.cpu_count()} cores, {platform.system()} "
        f"{platform.machine()}",
        "cores": os.cpu_count(),
    }


def _cpu_model() -> str:
    try:  # Linux names the CPU here; elsewhere platform.processor() may be empty
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or "unknown CPU"
