"""Stop signals that wait for a write to finish.

Python runs a signal's handler on the main thread between any two bytecodes, so a handler that
raises (Ctrl-C's KeyboardInterrupt, serve's SIGTERM stop) can cut a write in half: an MCAP record
whose length was never filled in, in a chunk that is then finished and closed as if whole.

A handler wrapped by `deferrable` runs at once, except inside `held()` on the main thread: there
it is kept, and runs (and raises) when the outermost `held()` ends, with the write complete.

    signal.signal(signal.SIGINT, deferrable(stop))
    ...
    with held():          # mission_io's recorder, around every write of its file
        writer.add_message(...)
"""

from __future__ import annotations

import functools
import threading
from collections.abc import Callable
from types import FrameType, TracebackType
from typing import Any

__all__ = ["deferrable", "held"]

Handler = Callable[[int, "FrameType | None"], Any]

_MAIN = threading.main_thread()
_depth = 0  # main thread only: how many held() are open
_pending: tuple[Handler, int, FrameType | None] | None = None  # the first stop signal held


class _Held:
    """The context of `held()`: re-entrant, nearly free (a counter), a no-op off the main thread."""

    __slots__ = ()

    def __enter__(self) -> None:
        global _depth
        if threading.current_thread() is _MAIN:
            _depth += 1

    def __exit__(
        self, exc_type: type[BaseException] | None, exc: BaseException | None, tb: TracebackType | None
    ) -> None:
        global _depth, _pending
        if threading.current_thread() is not _MAIN:
            return
        _depth -= 1
        if _depth == 0 and _pending is not None:
            handler, signum, frame = _pending
            _pending = None
            handler(signum, frame)


_HELD = _Held()


def held() -> _Held:
    """A block that a `deferrable` handler does not interrupt (it runs as the block ends)."""
    return _HELD


def deferrable(handler: Handler) -> Handler:
    """`handler`, made to wait while a `held()` block runs on the main thread."""

    @functools.wraps(handler)
    def run(signum: int, frame: FrameType | None) -> Any:
        global _pending
        if _depth:
            if _pending is None:  # one stop is enough: a second signal meanwhile asks the same
                _pending = (handler, signum, frame)
            return None
        return handler(signum, frame)

    return run
