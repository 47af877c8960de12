"""Output files the commands write (--json, --plot, --out ...): checked before the work, written safely."""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Any

from planner.errors import PlannerError

__all__ = ["check_output_path", "write_json"]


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
