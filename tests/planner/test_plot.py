"""planner.replay.plot: real PNGs written and read back, and the Figures' legends, ticks and colours."""

import numpy as np
import pytest
from matplotlib.colors import to_rgba
from matplotlib.legend import Legend
from PIL import Image

from planner.errors import PlannerError
from planner.replay.plot import CELL_COLOURS, COVERAGE_LINES, DPI, plot_mission, uav_colours

KEY = ["searched", "unsearched", "outside the mission", "start", "end"]


def _mission(rows=40, cols=50):
    yy, xx = np.mgrid[:rows, :cols]
    mission = (xx - cols / 2) ** 2 + (yy - rows / 2) ** 2 < (min(rows, cols) / 2.2) ** 2
    covered = mission & (xx < cols / 2)
    return mission, covered


def _paths(n, steps=30, seed=1):
    rng = np.random.default_rng(seed)
    return [np.cumsum(rng.integers(-1, 2, size=(steps, 2)), axis=0) + rng.integers(5, 35, 2) for _ in range(n)]


def _legends(ax):
    return [a for a in ax.findobj(Legend)]


def _written(tmp_path, n_uavs, stages=7, turns=True):
    mission, covered = _mission()
    out = tmp_path / f"m{n_uavs}.png"
    coverage = list(np.linspace(0.2, 0.97, stages))
    fig = plot_mission(out, mission, covered, _paths(n_uavs), coverage, list(range(n_uavs)) if turns else None, "t")
    with Image.open(out) as image:
        image.load()
        assert image.format == "PNG"
        width, height = fig.get_size_inches() * DPI
        assert image.size == (round(width), round(height))
        assert image.size[0] > 1000 and image.size[1] > 500
        # a real picture: the three cell shades are in it
        pixels = {tuple(p[:3]) for p in np.asarray(image.convert("RGB")).reshape(-1, 3)[::7]}
    for colour in CELL_COLOURS.values():
        assert tuple(round(255 * c) for c in to_rgba(colour)[:3]) in pixels
    return fig


def test_map_legend_keys_the_cells_the_start_and_the_end_and_names_every_uav(tmp_path):
    fig = _written(tmp_path, 4)
    map_ax = fig.axes[0]
    texts = [[t.get_text() for t in legend.get_texts()] for legend in _legends(map_ax)]
    assert KEY in texts
    assert ["UAV1", "UAV2", "UAV3", "UAV4"] in texts
    for legend in _legends(map_ax):
        assert legend.get_texts()[0].get_fontsize() >= 8
        # below the map, not over it
        box = legend.get_window_extent(fig.canvas.get_renderer())
        assert box.y1 <= map_ax.get_window_extent(fig.canvas.get_renderer()).y0


def test_coverage_axis_has_integer_stage_ticks_and_the_95_and_99_lines(tmp_path):
    fig = _written(tmp_path, 3, stages=7)
    ax = fig.axes[1]
    ticks = [t for t in ax.get_xticks() if ax.get_xlim()[0] <= t <= ax.get_xlim()[1]]
    assert ticks and all(float(t).is_integer() for t in ticks)
    levels = sorted(line.get_ydata()[0] for line in ax.lines if len(set(line.get_ydata())) == 1)
    assert levels == list(COVERAGE_LINES) == [95.0, 99.0]
    labels = [t.get_text() for t in ax.get_legend().get_texts()]
    assert "95 %" in labels and "99 %" in labels
    turns_ticks = [t for t in fig.axes[2].get_xticks() if fig.axes[2].get_xlim()[0] <= t <= fig.axes[2].get_xlim()[1]]
    assert all(float(t).is_integer() for t in turns_ticks)


@pytest.mark.parametrize("n", [4, 12, 30])
def test_every_uav_has_its_own_colour(tmp_path, n):
    fig = _written(tmp_path, n)
    paths = [line for line in fig.axes[0].lines if line.get_label().startswith("UAV")]
    assert len(paths) == n
    colours = [to_rgba(line.get_color()) for line in paths]
    assert len(set(colours)) == n
    rgb = np.array([c[:3] for c in colours])
    gaps = np.linalg.norm(rgb[:, None] - rgb[None, :], axis=2) + np.eye(n) * 9
    assert gaps.min() > 0.09  # no two closer than two of tab20's own colours
    bars = [to_rgba(patch.get_facecolor()) for patch in fig.axes[2].patches]
    assert bars == colours


def test_uav_colours_start_with_tab10_and_stay_distinct_far_beyond():
    assert uav_colours(3) == uav_colours(30)[:3]
    assert uav_colours(1)[0] == to_rgba("#1f77b4")
    many = uav_colours(200)
    assert len(set(many)) == 200


def test_without_turns_two_panels_and_an_unwritable_plot_is_one_line(tmp_path):
    fig = _written(tmp_path, 2, turns=False)
    assert len(fig.axes) == 2
    mission, covered = _mission()
    with pytest.raises(PlannerError, match="cannot write plot") as caught:
        plot_mission(tmp_path / "missing" / "x.png", mission, covered, _paths(1), [0.5])
    assert "\n" not in str(caught.value)
