"""What the sans-IO parts of `planner serve` (the scheduler, the lifecycles, the transfers) ask of the
I/O loop: an upload, a set-current, an event for the log, a line for the user."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

from mission_io.missions import MissionItem

__all__ = ["Action", "Record", "Say", "SetCurrent", "Upload"]


@dataclass(frozen=True)
class Upload:
    """Upload `items` to vehicle `index` (its stage `stage`); report the end with `upload_finished`."""

    index: int
    stage: int
    items: list[MissionItem]


@dataclass(frozen=True)
class SetCurrent:
    """Make item `seq` the vehicle's current one (it passed the ones before during the upload)."""

    index: int
    seq: int


@dataclass(frozen=True)
class Record:
    """An event for the log."""

    topic: str
    data: dict[str, Any]
    schema: str


@dataclass(frozen=True)
class Say:
    """A line for the user: warnings always, details with -v."""

    text: str
    detail: bool = False


Action = Upload | SetCurrent | Record | Say
