"""Output files the commands write (--json, --plot, --out ...): checked before the work, written safely."""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Any

from planner.errors import PlannerError

__all__ = ["check_not_input", "check_output_path", "same_file", "write_json"]


def check_output_path(path: str | Path | None, *, option: str, suffix: str | None = None) -> None:
    """Fail now, not after a long run, if `path` cannot be written: its folder must exist and be
    writable, and it must have `suffix` when one is required (a plot is a .png)."""
    if path is None:
        return
    path = Path(path)
    if suffix is not None and path.suffix.lower() != suffix:
        raise PlannerError(f"{option} {path}: must end in {suffix}")
    folder = path.parent if str(path.parent) else Path(".")
    if path.is_dir():
        raise PlannerError(f"{option} {path}: is a directory")
    if not folder.is_dir():
        raise PlannerError(f"{option} {path}: folder {folder} does not exist")
    if not os.access(folder, os.W_OK):
        raise PlannerError(f"{option} {path}: folder {folder} is not writable")


def write_json(path: str | Path, data: Any) -> None:
    try:
        Path(path).write_text(json.dumps(data, indent=1) + "\n", encoding="utf-8")
    except OSError as exc:
        raise PlannerError(f"cannot write {path}: {exc.strerror or exc}") from None


def same_file(a: str | Path, b: str | Path) -> bool:
    """`a` and `b` name one file: the same path once resolved, or (both there) the same inode."""
    if Path(a).resolve() == Path(b).resolve():
        return True
    try:
        return os.path.samefile(a, b)
    except OSError:
        return False


def check_not_input(path: str | Path | None, inputs: list[str | Path], *, option: str) -> None:
    """A file a command reads is never opened for writing by it: `path` (an output) must not be
    one of `inputs`, by another spelling or through a link either."""
    if path is None:
        return
    for source in inputs:
        if same_file(path, source):
            raise PlannerError(f"{option} {path}: is {source}, which this command reads; give another path")
