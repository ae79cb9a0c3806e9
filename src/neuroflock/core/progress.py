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


class ControllerBars:
    """One progress bar per controller of an evaluation, the previous one closed when
    the next starts: ``bars = ControllerBars(steps)``, then ``simulate(cfg,
    progress=bars(label))`` per controller and ``bars.close()`` at the end.

    ``steps``: control steps per run (the bar's total); ``disable``: no bars at all.
    """

    def __init__(self, steps: int, *, disable: bool = False, prefix: str = "") -> None:
        self.steps = steps
        self.disable = disable
        self.prefix = prefix
        self._bar: tqdm | None = None

    def __call__(self, label: str, steps: int | None = None) -> Any:
        """The per-step callback (``update(k)``) of a new bar named ``label``."""
        self.close()
        self._bar = progress_bar(
            total=self.steps if steps is None else steps,
            desc=f"{self.prefix}{label}",
            unit="step",
            disable=self.disable,
        )
        return self._bar.update

    def close(self) -> None:
        """Close the open bar, if any."""
        if self._bar is not None:
            self._bar.close()
            self._bar = None
