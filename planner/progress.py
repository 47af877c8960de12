"""Progress on stderr for run, serve and bench: tqdm's bar on a terminal; elsewhere (a CI log, a
file, a pipe) a plain line every few seconds, e.g. ``stage 40/100 (12 s), coverage 77.10 %``,
and the last one at the end, with no carriage returns."""

from __future__ import annotations

import sys
import time
from typing import Any, TextIO

__all__ = ["PLAIN_INTERVAL_S", "PlainProgress", "progress"]

PLAIN_INTERVAL_S = 5.0


def progress(
    total: int,
    *,
    desc: str,
    unit: str,
    disable: bool = False,
    leave: bool = True,
    file: TextIO | None = None,
    interval_s: float = PLAIN_INTERVAL_S,
) -> Any:
    """A context manager with tqdm's ``update``, ``n``, ``set_postfix_str`` and ``write``: a tqdm
    bar when ``file`` (stderr) is a terminal or ``disable`` is set, else a :class:`PlainProgress`."""
    file = sys.stderr if file is None else file
    if disable or _isatty(file):
        from tqdm import tqdm

        return tqdm(total=total, desc=desc, unit=unit, file=file, disable=disable, leave=leave)
    return PlainProgress(total, desc=desc, unit=unit, file=file, interval_s=interval_s)


def _isatty(file: TextIO) -> bool:
    try:
        return file.isatty()
    except (AttributeError, ValueError):  # no isatty, or closed
        return False


class PlainProgress:
    """``desc: unit n/total (elapsed), postfix`` at most every ``interval_s`` (on an update), and at
    the end if anything changed since the last line. ``desc`` is left out when it is the unit."""

    def __init__(self, total: int, *, desc: str, unit: str, file: TextIO, interval_s: float = PLAIN_INTERVAL_S):
        self.total, self.desc, self.unit, self.file, self.interval_s = total, desc, unit, file, interval_s
        self.n = 0
        self._postfix = ""
        self._started = self._last = time.monotonic()
        self._printed: tuple[int, str] | None = None

    def update(self, n: int = 1) -> None:
        self.n += n
        if time.monotonic() - self._last >= self.interval_s:
            self._print()

    def set_postfix_str(self, s: str = "", refresh: bool = True) -> None:
        self._postfix = s

    def write(self, s: str, file: TextIO | None = None, end: str = "\n") -> None:
        """A message, on stdout like tqdm.write's."""
        print(s, file=file or sys.stdout, end=end, flush=True)

    def close(self) -> None:
        """The last line, if anything happened since the last one (nothing at all: no line)."""
        if self._printed != (self.n, self._postfix) and (self.n or self._postfix):
            self._print()

    def __enter__(self) -> PlainProgress:
        return self

    def __exit__(self, exc_type: object, *_: object) -> None:
        if exc_type is None:  # an error leaving the block is the user's one line: no progress after it
            self.close()

    def line(self) -> str:
        what = f"{self.desc}: {self.unit}" if self.desc and self.desc != self.unit else self.unit
        elapsed = time.monotonic() - self._started
        return f"{what} {self.n}/{self.total} ({elapsed:.0f} s)" + (f", {self._postfix}" if self._postfix else "")

    def _print(self) -> None:
        try:
            print(self.line(), file=self.file, flush=True)
        except (OSError, ValueError):  # stderr gone (a closed pipe): progress is not worth an error
            pass
        self._last = time.monotonic()
        self._printed = (self.n, self._postfix)
