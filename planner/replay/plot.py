"""Pictures in the paper's Fig. 8-10 style: flown paths on the map, and coverage over stages.

`planner run --plot` and `planner serve --plot` draw `plot_mission`; `planner replay --plot` draws
`plot_replay` (one log) or `plot_compare` (two logs side by side); `planner sweep --plot` draws
`plot_sweep` (the paper's Fig. 6a/6b: coverage or turns against H, a line per NU). Each ``*_figure`` function
builds the matplotlib Figure and writes nothing; each ``plot_*`` writes it as a PNG and returns it
(its legends, ticks and colours can be read back, as the tests do).

What a picture shows: the map's cells in three shades (searched, unsearched mission cells, outside
the mission), each UAV's path in its own colour (``uav_colours``: distinct for any number of UAVs)
from its start mark to its end star, both keyed in the legend below the map; the coverage curve
over integer stage ticks with the 95 % and 99 % lines; and the turns per UAV.
"""

from __future__ import annotations

import colorsys
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
from matplotlib import colormaps
from matplotlib.axes import Axes
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.colors import ListedColormap, to_rgba
from matplotlib.figure import Figure
from matplotlib.lines import Line2D
from matplotlib.patches import Patch
from matplotlib.ticker import MaxNLocator

from planner.errors import PlannerError

if TYPE_CHECKING:
    from planner.replay.analysis import ReplaySummary

__all__ = [
    "CELL_COLOURS",
    "COVERAGE_LINES",
    "DPI",
    "compare_figure",
    "mission_figure",
    "plot_compare",
    "plot_mission",
    "plot_replay",
    "plot_sweep",
    "replay_figure",
    "sweep_figure",
    "uav_colours",
]

# Outside the mission white, unsearched mission light blue (the paper's Fig. 7), searched black.
CELL_COLOURS = {"outside the mission": "#ffffff", "unsearched": "#9ecae1", "searched": "#252525"}
_CELLS = ListedColormap(list(CELL_COLOURS.values()))
# Reference lines on the coverage axis, in %: the paper's maps reach 95-99 % in 100 stages.
COVERAGE_LINES = (95.0, 99.0)
_START_MARKER = (6, 2, 0)  # an asterisk
_END_MARKER = "*"
_LEGEND_FONT = 8
_UAV_LEGEND_COLUMNS = 8
DPI = 110
_GOLDEN = (5**0.5 - 1) / 2


def uav_colours(n: int) -> list[tuple[float, float, float, float]]:
    """``n`` distinct RGBA colours, UAV1 first: matplotlib's tab10, then the light halves of tab20,
    then, each in turn, the hue and shade farthest from all taken so far (so no two are closer than
    two of tab20's own), and past those, hues a golden-ratio turn apart."""
    table = colormaps["tab20"].colors
    colours = [to_rgba(c) for c in table[0::2]] + [to_rgba(c) for c in table[1::2]]
    pool = np.array(
        [
            colorsys.hsv_to_rgb(h / 24, s, v)
            for s, v in ((0.9, 0.95), (0.8, 0.6), (0.45, 1.0), (1.0, 0.4))
            for h in range(24)
        ]
    )
    taken = np.array([c[:3] for c in colours])
    while len(colours) < n and len(pool):
        farthest = int(np.argmax(np.min(np.linalg.norm(pool[:, None, :] - taken[None, :, :], axis=2), axis=1)))
        colours.append((*map(float, pool[farthest]), 1.0))
        taken = np.vstack([taken, pool[farthest]])
        pool = np.delete(pool, farthest, axis=0)
    k = 0
    while len(colours) < n:
        colours.append((*colorsys.hsv_to_rgb((k * _GOLDEN) % 1.0, 0.85, (0.95, 0.65)[k % 2]), 1.0))
        k += 1
    return colours[:n]


def _figure(width_in: float, height_in: float) -> Figure:
    """A Figure on its own Agg canvas: no pyplot, no global figure list, no window."""
    fig = Figure(figsize=(width_in, height_in), layout="constrained")
    FigureCanvasAgg(fig)
    return fig


def _save(fig: Figure, out: str | Path) -> Figure:
    try:
        fig.savefig(out, dpi=DPI)
    except (OSError, ValueError) as exc:
        raise PlannerError(f"cannot write plot {out}: {getattr(exc, 'strerror', None) or exc}") from None
    return fig


def _map_panel(ax: Axes, mission: np.ndarray, covered: np.ndarray, paths: Sequence[np.ndarray], title: str) -> None:
    """The cells, each path from its start mark to its end star, and the legend below the map."""
    cells = np.where(mission, np.where(covered, 2, 1), 0)
    rows, cols = mission.shape
    ax.imshow(cells, cmap=_CELLS, vmin=0, vmax=2, extent=(0, cols, rows, 0), interpolation="nearest")
    colours = uav_colours(len(paths))
    for i, path in enumerate(paths):
        path = np.asarray(path, dtype=float).reshape(-1, 2) + 0.5
        if not len(path):
            continue
        colour = colours[i]
        ax.plot(path[:, 0], path[:, 1], "-", color=colour, linewidth=1.0, label=f"UAV{i + 1}")
        ax.plot(path[0, 0], path[0, 1], marker=_START_MARKER, color=colour, markersize=12, markeredgewidth=2)
        ax.plot(path[-1, 0], path[-1, 1], marker=_END_MARKER, color=colour, markersize=15, markeredgecolor="k")
    ax.set_xlim(-2, cols + 2)
    ax.set_ylim(rows + 2, -2)
    ax.set_aspect("equal")
    ax.set_xlabel("x (cells)")
    ax.set_ylabel("y (cells)")
    ax.set_title(title or "flown paths", fontsize=10)
    key = [Patch(facecolor=colour, edgecolor="0.4", label=name) for name, colour in reversed(CELL_COLOURS.items())]
    key += [
        Line2D(
            [], [], linestyle="", marker=_START_MARKER, color="0.3", markersize=9, markeredgewidth=1.5, label="start"
        ),
        Line2D([], [], linestyle="", marker=_END_MARKER, color="0.3", markersize=11, markeredgecolor="k", label="end"),
    ]
    uavs, _ = ax.get_legend_handles_labels()
    legend_style = {"fontsize": _LEGEND_FONT, "framealpha": 0.9, "handlelength": 1.5, "columnspacing": 1.0}
    ax.add_artist(ax.legend(handles=key, loc="upper center", bbox_to_anchor=(0.5, -0.1), ncol=len(key), **legend_style))
    if uavs:
        ax.legend(
            handles=uavs,
            loc="upper center",
            bbox_to_anchor=(0.5, -0.17),
            ncol=min(len(uavs), _UAV_LEGEND_COLUMNS),
            title="paths",
            title_fontsize=_LEGEND_FONT,
            **legend_style,
        )
        for line in ax.get_legend().get_lines():
            line.set_linewidth(2.5)


def _legend_below(ax: Axes) -> None:
    """The axes' legend in one row under its x label, where it hides no curve and no bar."""
    handles, _ = ax.get_legend_handles_labels()
    ax.legend(loc="upper center", bbox_to_anchor=(0.5, -0.13), ncol=len(handles), fontsize=_LEGEND_FONT, framealpha=0.9)


def _coverage_panel(ax: Axes, curves: Sequence[tuple[Sequence[int], Sequence[float], str]], title: str) -> None:
    """Coverage (%) over stages, one curve per (stages, coverage fractions, label); integer stage
    ticks; the COVERAGE_LINES as dashed, labelled references."""
    for stages, coverage, label in curves:
        ax.plot(stages, 100.0 * np.asarray(coverage, dtype=float), "-", label=label)
    for level, style in zip(COVERAGE_LINES, ("--", ":")):
        ax.axhline(level, color="0.35", linestyle=style, linewidth=1.0, label=f"{level:g} %")
    ax.xaxis.set_major_locator(MaxNLocator(integer=True))
    ax.set_xlabel("stage")
    ax.set_ylabel("coverage (%)")
    ax.set_ylim(0, 100)
    ax.grid(True, alpha=0.3)
    ax.set_title(title, fontsize=10)
    _legend_below(ax)


def _turns_panel(ax: Axes, turns: Sequence[int]) -> None:
    uavs = np.arange(1, len(turns) + 1)
    ax.bar(uavs, turns, color=uav_colours(len(turns)))
    ax.xaxis.set_major_locator(MaxNLocator(integer=True))
    ax.set_xlim(0.4, len(turns) + 0.6)
    ax.yaxis.set_major_locator(MaxNLocator(integer=True))
    ax.set_xlabel("UAV")
    ax.set_ylabel("turns")
    ax.set_title("turns per UAV", fontsize=10)


def mission_figure(
    mission: np.ndarray,
    covered: np.ndarray,
    paths: Sequence[np.ndarray],
    coverage_per_stage: Sequence[float],
    turns_per_uav: Sequence[int] | None = None,
    title: str = "",
    stages: Sequence[int] | None = None,
) -> Figure:
    """Left, each UAV's path (N x (k, 2) cells) over the searched area; middle, coverage per stage
    (at ``stages``, by default 1, 2 ...); right (when given), turns per UAV."""
    panels = 3 if turns_per_uav is not None else 2
    legend_rows = -(-len(paths) // _UAV_LEGEND_COLUMNS)
    fig = _figure(5.4 * panels, 6.0 + 0.2 * max(legend_rows - 1, 0))
    axes = fig.subplots(1, panels, gridspec_kw={"width_ratios": [1.4] + [1] * (panels - 1)})
    _map_panel(axes[0], mission, covered, paths, title)
    final = 100.0 * coverage_per_stage[-1] if len(coverage_per_stage) else 0.0
    stages = np.arange(1, len(coverage_per_stage) + 1) if stages is None else stages
    _coverage_panel(axes[1], [(stages, coverage_per_stage, "coverage")], f"coverage per stage (final {final:.2f} %)")
    if turns_per_uav is not None:
        _turns_panel(axes[2], turns_per_uav)
    return fig


def plot_mission(out_path: str | Path, *args: Any, **kwargs: Any) -> Figure:
    """Write ``mission_figure(*args, **kwargs)`` as a PNG at ``out_path``; return the Figure."""
    return _save(mission_figure(*args, **kwargs), out_path)


def replay_figure(s: ReplaySummary) -> Figure:
    """One replayed log: the tracks the vehicles reported, the coverage rebuilt, the turns."""
    if s.mission is None or s.georef is None:
        raise PlannerError(f"{s.path}: the log has no map to plot on")
    # mission_figure draws cell (c, r) at its centre c + 0.5; a fractional track is already there.
    return mission_figure(
        s.mission,
        s.covered,
        [t - 0.5 for t in s.tracks_cells()],
        s.coverage_per_stage,
        s.turns_per_uav,
        title=f"{s.map_name}: flown by the vehicles (replay of {Path(s.path).name})",
        stages=s.stage_numbers,
    )


def plot_replay(s: ReplaySummary, out: str | Path) -> Figure:
    """Write `replay_figure` as a PNG at ``out``; return the Figure."""
    return _save(replay_figure(s), out)


def compare_figure(a: ReplaySummary, b: ReplaySummary) -> Figure:
    """Two replayed logs: coverage per stage of both, and their turns per UAV side by side."""
    fig = _figure(11, 4.8)
    axes = fig.subplots(1, 2)
    _coverage_panel(
        axes[0],
        [(s.stage_numbers, s.coverage_per_stage, f"{label}: {Path(s.path).name}") for label, s in (("A", a), ("B", b))],
        "coverage per stage",
    )
    n = max(len(a.turns_per_uav), len(b.turns_per_uav))
    x = np.arange(1, n + 1)
    for offset, label, s in ((-0.2, "A", a), (0.2, "B", b)):
        axes[1].bar(x[: len(s.turns_per_uav)] + offset, s.turns_per_uav, width=0.4, label=label)
    axes[1].xaxis.set_major_locator(MaxNLocator(integer=True))
    axes[1].set(xlabel="UAV", ylabel="turns")
    axes[1].set_title("turns per UAV", fontsize=10)
    axes[1].yaxis.set_major_locator(MaxNLocator(integer=True))
    _legend_below(axes[1])
    return fig


def plot_compare(a: ReplaySummary, b: ReplaySummary, out: str | Path) -> Figure:
    """Write `compare_figure` as a PNG at ``out``; return the Figure."""
    return _save(compare_figure(a, b), out)


_SWEEP_METRICS = {
    "coverage_pct": ("coverage_std", "coverage (%)", "coverage against the plan steps H (Fig. 6a)"),
    "turns_per_uav": ("turns_std", "mean turns per UAV", "turns per UAV against the plan steps H (Fig. 6b)"),
}


def sweep_figure(summary: Mapping[tuple[int, int], Mapping[str, float]], metric: str, title: str = "") -> Figure:
    """Fig. 6a (``metric`` "coverage_pct") or 6b ("turns_per_uav"): the mean over seeds against H,
    one line per NU, with the std over seeds as error bars. ``summary``: (NU, H) -> figures, as
    planner.study.sweep.summarise gives them for one map."""
    if metric not in _SWEEP_METRICS:
        raise PlannerError(f"sweep plot: unknown metric {metric!r} (one of {', '.join(_SWEEP_METRICS)})")
    std_key, ylabel, what = _SWEEP_METRICS[metric]
    fig = _figure(6.4, 4.8)
    ax = fig.subplots()
    fleets = sorted({n for n, _ in summary})
    for colour, n in zip(uav_colours(len(fleets)), fleets):
        horizons = sorted(h for m, h in summary if m == n)
        means = [summary[(n, h)][metric] for h in horizons]
        stds = [summary[(n, h)].get(std_key, 0.0) for h in horizons]
        ax.errorbar(horizons, means, yerr=stds, marker="o", capsize=3, color=colour, label=f"NU = {n}")
    ax.set_xticks(sorted({h for _, h in summary}))  # the swept H, as the paper's Fig. 6
    ax.set_xlabel("plan steps H")
    ax.set_ylabel(ylabel)
    if metric == "coverage_pct":
        ax.set_ylim(top=100)
    ax.grid(True, alpha=0.3)
    ax.set_title(f"{title}\n{what}" if title else what, fontsize=10)
    _legend_below(ax)
    return fig


def plot_sweep(out: str | Path, *args: Any, **kwargs: Any) -> Figure:
    """Write ``sweep_figure(*args, **kwargs)`` as a PNG at ``out``; return the Figure."""
    return _save(sweep_figure(*args, **kwargs), out)
