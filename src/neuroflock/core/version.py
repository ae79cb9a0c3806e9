"""The package version and, in a source checkout, its git commit."""

from __future__ import annotations

import subprocess
from pathlib import Path

__version__ = "0.1.0"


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
