"""Progress of a long command: a bar on a terminal, a line every few seconds otherwise.

Floor 5 (the application). With no terminal (CI, a log file) a bar prints
nothing until the end, so a 60 s run would look hung; lines do not.
"""

from __future__ import annotations

import sys
import time
from typing import TextIO

#: Seconds between two progress lines when the output is not a terminal.
LINE_EVERY_S = 5.0


class Progress:
    """Counts steps towards ``total``; shows them as a tqdm bar (terminal) or lines (anything else).

    Parameters
    ----------
    desc : str
        What is progressing, e.g. ``"run (real clock)"``.
    total : int or None
        Steps to go (it may be set later with :meth:`set_total`).
    stream : text file
        Where to write; default ``sys.stderr``.
    every_s : float
        Seconds between lines when ``stream`` is not a terminal.
    """

    def __init__(self, desc: str, total: int | None = None, stream: TextIO | None = None,
                 every_s: float = LINE_EVERY_S) -> None:
        self.desc, self.total, self.done = desc, total, 0
        self.stream = sys.stderr if stream is None else stream
        self.every_s = every_s
        self._start = self._last_line = time.monotonic()
        self._bar = None
        isatty = getattr(self.stream, "isatty", None)
        if isatty is not None and isatty():
            from tqdm import tqdm

            self._bar = tqdm(total=total, desc=desc, unit="step", file=self.stream)

    def set_total(self, total: int) -> None:
        self.total = total
        if self._bar is not None and self._bar.total != total:
            self._bar.total = total
            self._bar.refresh()

    def update(self, steps: int) -> None:
        """``steps`` more steps are done."""
        self.done += steps
        if self._bar is not None:
            self._bar.update(steps)
            return
        now = time.monotonic()
        if now - self._last_line >= self.every_s:
            self._last_line = now
            self.stream.write(self.line(now) + "\n")
            self.stream.flush()

    def line(self, now: float | None = None) -> str:
        elapsed = (time.monotonic() if now is None else now) - self._start
        if self.total:
            return (f"{self.desc}: step {self.done} of {self.total} "
                    f"({100.0 * self.done / self.total:.0f} %), {elapsed:.0f} s")
        return f"{self.desc}: step {self.done}, {elapsed:.0f} s"

    def close(self) -> None:
        if self._bar is not None:
            self._bar.close()
            self._bar = None

    def __enter__(self) -> Progress:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
