import pytest

from decsmu_base.georef import Georef
from mission_io.errors import MissionIoError
from mission_io.missions import (
    MissionFileError,
    MissionItem,
    items_to_cells,
    parse_wpl,
    path_to_items,
    read_wpl,
    wpl_text,
    write_wpl,
)

OAHU = Georef(21.829324, -158.366117, 800.0, 120.0)
PATH = [(10, 10), (11, 11), (12, 12), (13, 12), (14, 12), (15, 11), (16, 10)]


def test_path_to_items_is_one_nav_waypoint_per_cell_at_its_centre():
    items = path_to_items(PATH, OAHU)
    assert [it.seq for it in items] == list(range(7))
    for item, (col, row) in zip(items, PATH):
        lat, lon = OAHU.cell_to_latlon(col, row)
        assert (item.command, item.frame, item.autocontinue, item.mission_type) == (16, 6, 1, 0)
        assert item.x == round(lat * 1e7) and item.y == round(lon * 1e7)
        assert item.z == 120.0


def test_items_back_to_cells():
    assert items_to_cells(path_to_items(PATH, OAHU), OAHU) == PATH
    assert items_to_cells(path_to_items(PATH, OAHU, altitude_m=300.0), OAHU) == PATH


def test_numpy_rows_are_accepted_as_cells():
    np = pytest.importorskip("numpy")
    assert items_to_cells(path_to_items(np.array(PATH), OAHU), OAHU) == PATH


def test_empty_path_gives_an_empty_mission():
    assert path_to_items([], OAHU) == []


def test_wpl_round_trip_keeps_every_field(tmp_path):
    items = path_to_items(PATH, OAHU)
    items[0] = MissionItem(0, 0, 16, 1, 1, 1.5, 2.0, 0.0, 90.0, items[0].x, items[0].y, 35.25)
    path = tmp_path / "stage.waypoints"
    write_wpl(path, items)
    text = path.read_text()
    assert text.startswith("QGC WPL 110\n")
    assert text.splitlines()[1].split("\t")[:4] == ["0", "1", "0", "16"]
    back = read_wpl(path)
    assert back == items


def test_wpl_written_by_hand_as_mavproxy_saves_it():
    text = (
        "QGC WPL 110\n"
        "0\t1\t0\t16\t0\t0\t0\t0\t-35.363262\t149.165237\t584.090027\t1\n"
        "1 0 3 16 0.000000 0.000000 0.000000 0.000000 -35.361354 149.163033 100.000000 1\n"
    )
    items = parse_wpl(text)
    assert [(it.seq, it.frame, it.current) for it in items] == [(0, 0, 1), (1, 3, 0)]
    assert items[1].x == -353613540 and items[1].y == 1491630330
    assert parse_wpl(wpl_text(items)) == items


@pytest.mark.parametrize(
    "text,fragment",
    [
        ("", "line 1"),
        ("QGC WPL 100\n", "110"),
        ("QGC WPL 110\n0\t0\t6\t16\t0\t0\t0\n", "line 2 has 7 fields"),
        ("QGC WPL 110\n0\t0\t6\t16\t0\t0\t0\t0\tx\t1\t1\t1\n", "line 2"),
        ("QGC WPL 110\n0\t0\t6\t16\t0\t0\t0\t0\t91\t1\t1\t1\n", "out of range"),
        ("QGC WPL 110\n1\t0\t6\t16\t0\t0\t0\t0\t1\t1\t1\t1\n", "seq"),
    ],
)
def test_bad_wpl_is_one_error_naming_the_problem(text, fragment):
    with pytest.raises(MissionFileError, match=fragment) as info:
        parse_wpl(text, "bad.txt")
    assert isinstance(info.value, MissionIoError) and isinstance(info.value, ValueError)


def test_unreadable_wpl_file_is_a_mission_file_error(tmp_path):
    with pytest.raises(MissionFileError, match="cannot read"):
        read_wpl(tmp_path / "missing.txt")


def test_wpl_coordinates_survive_readers_that_truncate_and_readers_that_round():
    import random

    rng = random.Random(3)
    items = [MissionItem.waypoint(i, rng.uniform(-89, 89), rng.uniform(-180, 180), 100.0) for i in range(500)]
    for line, item in zip(wpl_text(items).splitlines()[1:], items):
        lat, lon = (float(f) for f in line.split("\t")[8:10])
        assert int(lat * 1e7) == item.x and int(lon * 1e7) == item.y  # MAVProxy
        assert round(lat * 1e7) == item.x and round(lon * 1e7) == item.y  # QGC, Mission Planner, us
