"""The canonical maps: the circle, rectangle and non-convex shapes of the paper's Table 1 and the
islands, by name (`planner run --map circle` is maps/circle.yaml), from a source checkout or a wheel."""

from __future__ import annotations

from pathlib import Path

from planner.errors import PlannerError

__all__ = ["DEFAULT_MAPS", "MAPS_DIR", "MAPS_PACKAGE", "maps_dir", "resolve_map"]

# The canonical maps live in the top-level maps/ of a source checkout; a wheel carries the same files
# as the package planner.canonical_maps (pyproject: package-dir maps it onto maps/).
_SOURCE_MAPS_DIR = Path(__file__).resolve().parent.parent / "maps"
MAPS_PACKAGE = "planner.canonical_maps"


def maps_dir() -> Path:
    """The folder of the canonical maps: the source tree's maps/ when this is a checkout, else the
    installed package data (importlib.resources)."""
    if (_SOURCE_MAPS_DIR / "circle.yaml").is_file():
        return _SOURCE_MAPS_DIR
    from importlib.resources import files

    try:
        return Path(str(files(MAPS_PACKAGE)))
    except ModuleNotFoundError:  # neither a checkout nor an installed package: the error names the folder
        return _SOURCE_MAPS_DIR


MAPS_DIR = maps_dir()
DEFAULT_MAPS = ("circle", "rectangle", "nonconvex", "island", "malta")


def resolve_map(name: str) -> Path:
    """A name of maps/ ('circle', 'island') or a path."""
    path = Path(name)
    if path.exists():
        return path
    for suffix in (".png", ".yaml"):  # a PNG's georeference sidecar is a .yaml of the same stem
        candidate = MAPS_DIR / f"{name}{suffix}"
        if candidate.exists():
            return candidate
    raise PlannerError(f"map {name!r}: not a file and not a map in {MAPS_DIR}")

