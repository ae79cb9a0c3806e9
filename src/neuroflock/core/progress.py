"""Progress bars that suit both a terminal and a log file.

On a terminal a bar redraws up to ten times a second; written to a file (a pipe, a
batch job's log) each redraw is a new chunk of text, and a long job's log fills with
them. :func:`progress_bar` is tqdm with the redraw interval raised to
:data:`LOG_INTERVAL` seconds when its stream is not a terminal.
"""

from __future__ import annotations

import sys
from typing import Any

from tqdm import tqdm

LOG_INTERVAL = 30.0
"""Seconds between redraws of a bar whose stream is not a terminal."""


def progress_bar(**kwargs: Any) -> tqdm:
    """``tqdm(**kwargs)`` on stderr by default, redrawn at most every
    :data:`LOG_INTERVAL` seconds unless the stream is a terminal."""
    stream = kwargs.setdefault("file", sys.stderr)
    isatty = getattr(stream, "isatty", None)
    if not (callable(isatty) and isatty()):
        kwargs.setdefault("mininterval", LOG_INTERVAL)
        kwargs.setdefault("maxinterval", 10 * LOG_INTERVAL)
    return tqdm(**kwargs)
