"""Pictures in the paper's Fig. 8-10 style: flown paths on the map, and coverage over stages.

`planner run --plot` and `planner serve --plot` draw `plot_mission`; `planner replay --plot` draws
`plot_replay` (one log) or `plot_compare` (two logs side by side).
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import TYPE_CHECKING

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from matplotlib.colors import ListedColormap  # noqa: E402

from planner.errors import PlannerError  # noqa: E402

if TYPE_CHECKING:
    from planner.replay import ReplaySummary

__all__ = ["plot_compare", "plot_mission", "plot_replay"]

# Non-mission white, unsearched mission light blue (the paper's Fig. 7), searched black.
_CELLS = ListedColormap(["#ffffff", "#9ecae1", "#252525"])


def plot_mission(
    out_path: str | Path,
    mission: np.ndarray,
    covered: np.ndarray,
    paths: Sequence[np.ndarray],
    coverage_per_stage: Sequence[float],
    turns_per_uav: Sequence[int] | None = None,
    title: str = "",
) -> Path:
    """Write a PNG: left, each UAV's path (N x (k, 2) cells) in its own colour with start '*' and
    end star over the searched area; right, coverage per stage (and turns per UAV when given)."""
    out_path = Path(out_path)
    panels = 3 if turns_per_uav is not None else 2
    fig, axes = plt.subplots(
        1, panels, figsize=(5.2 * panels, 5.0), gridspec_kw={"width_ratios": [1.4] + [1] * (panels - 1)}
    )
    ax = axes[0]
    cells = np.where(mission, np.where(covered, 2, 1), 0)
    rows, cols = mission.shape
    ax.imshow(cells, cmap=_CELLS, vmin=0, vmax=2, extent=(0, cols, rows, 0), interpolation="nearest")
    colours = plt.get_cmap("tab10")
    for i, path in enumerate(paths):
        path = np.asarray(path, dtype=float) + 0.5
        colour = colours(i % 10)
        ax.plot(path[:, 0], path[:, 1], "-", color=colour, linewidth=1.0, label=f"UAV{i + 1}")
        ax.plot(path[0, 0], path[0, 1], marker=(6, 2, 0), color=colour, markersize=12, markeredgewidth=2)
        ax.plot(path[-1, 0], path[-1, 1], marker="*", color=colour, markersize=15, markeredgecolor="k")
    ax.set_xlim(-2, cols + 2)
    ax.set_ylim(rows + 2, -2)
    ax.set_aspect("equal")
    ax.set_xlabel("x (cells)")
    ax.set_ylabel("y (cells)")
    ax.set_title(title or "flown paths ('*' start, star end), searched area black")
    ax.legend(loc="upper center", bbox_to_anchor=(0.5, -0.11), ncol=min(len(paths), 6), fontsize=7, frameon=False)
    ax = axes[1]
    stages = np.arange(1, len(coverage_per_stage) + 1)
    ax.plot(stages, 100.0 * np.asarray(coverage_per_stage), "-", color="tab:blue")
    ax.set_xlabel("stage")
    ax.set_ylabel("coverage (%)")
    ax.set_ylim(0, 100)
    ax.grid(True, alpha=0.3)
    final = 100.0 * coverage_per_stage[-1] if len(coverage_per_stage) else 0.0
    ax.set_title(f"coverage per stage (final {final:.2f} %)")
    if turns_per_uav is not None:
        ax = axes[2]
        ax.bar(
            [f"UAV{i + 1}" for i in range(len(turns_per_uav))],
            turns_per_uav,
            color=[colours(i % 10) for i in range(len(turns_per_uav))],
        )
        ax.set_ylabel("turns")
        ax.set_title("turns per UAV")
    fig.tight_layout()
    try:
        fig.savefig(out_path, dpi=110)
    except (OSError, ValueError) as exc:
        raise PlannerError(f"cannot write plot {out_path}: {getattr(exc, 'strerror', None) or exc}") from None
    finally:
        plt.close(fig)
    return out_path


def plot_replay(s: ReplaySummary, out: str | Path) -> Path:
    try:
        # plot_mission draws cell (c, r) at its centre c + 0.5; a fractional track is already there.
        return plot_mission(
            out,
            s.mission,
            s.covered,
            [t - 0.5 for t in s.tracks_cells()],
            s.coverage_per_stage,
            s.turns_per_uav,
            title=f"{s.map_name}: flown by the vehicles (replay of {Path(s.path).name})",
        )
    except OSError as error:
        raise PlannerError(f"cannot write {out}: {error.strerror or error}") from None


def plot_compare(a: ReplaySummary, b: ReplaySummary, out: str | Path) -> Path:
    fig, axes = plt.subplots(1, 2, figsize=(11, 4.5))
    for label, s in (("A", a), ("B", b)):
        axes[0].plot(s.stage_numbers, 100 * np.asarray(s.coverage_per_stage), label=f"{label}: {Path(s.path).name}")
    axes[0].set(xlabel="stage", ylabel="coverage (%)", ylim=(0, 100), title="coverage per stage")
    axes[0].grid(True, alpha=0.3)
    axes[0].legend(fontsize=8)
    n = max(len(a.turns_per_uav), len(b.turns_per_uav))
    x = np.arange(n)
    for offset, label, s in ((-0.2, "A", a), (0.2, "B", b)):
        axes[1].bar(x[: len(s.turns_per_uav)] + offset, s.turns_per_uav, width=0.4, label=label)
    axes[1].set(xticks=x, xticklabels=[f"UAV{i + 1}" for i in x], ylabel="turns", title="turns per UAV")
    axes[1].legend(fontsize=8)
    fig.tight_layout()
    try:
        fig.savefig(out, dpi=110)
    except OSError as error:
        raise PlannerError(f"cannot write {out}: {error.strerror or error}") from None
    finally:
        plt.close(fig)
    return Path(out)
