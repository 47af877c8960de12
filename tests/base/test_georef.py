import math

import pytest
from pyproj import Geod

from decsmu_base.georef import Georef, GeorefError, georef_from_mapping, load_georef
from decsmu_base.headings import (
    HEADING_NAMES,
    HEADING_STEPS,
    compass_deg_to_heading,
    heading_of_step,
    heading_to_compass_deg,
    parse_heading,
)

OAHU = Georef(21.829324, -158.366117, 800.0, 120.0)


@pytest.mark.parametrize("col,row", [(0, 0), (99, 0), (99, 99), (0, 99), (50, 37), (-3, 105)])
def test_cell_centre_round_trips_to_the_same_cell(col, row):
    lat, lon = OAHU.cell_to_latlon(col, row)
    assert OAHU.latlon_to_cell(lat, lon) == (col, row)
    frac_col, frac_row = OAHU.latlon_to_cell_frac(lat, lon)
    assert frac_col == pytest.approx(col + 0.5, abs=1e-9)
    assert frac_row == pytest.approx(row + 0.5, abs=1e-9)


def test_rows_run_south_and_columns_east():
    lat0, lon0 = OAHU.cell_to_latlon(10, 10)
    lat_s, lon_s = OAHU.cell_to_latlon(10, 11)
    lat_e, lon_e = OAHU.cell_to_latlon(11, 10)
    assert lat_s < lat0 and lon_s == pytest.approx(lon0)
    assert lon_e > lon0 and lat_e == pytest.approx(lat0)


def test_adjacent_cells_are_one_cell_size_apart_on_the_ground():
    geod = Geod(ellps="WGS84")
    lat0, lon0 = OAHU.cell_to_latlon(40, 40)
    for col, row in ((41, 40), (40, 41)):
        lat1, lon1 = OAHU.cell_to_latlon(col, row)
        # the azimuthal equidistant frame on WGS84: 32-45 km from its centre, scale within 1e-5
        assert geod.inv(lon0, lat0, lon1, lat1)[2] == pytest.approx(800.0, rel=1e-5)
    # and the distance from the north-west corner (the frame's centre) is exact
    lat, lon = OAHU.xy_m_to_latlon(30_000.0, 40_000.0)
    assert geod.inv(OAHU.north_west_corner_lon_deg, OAHU.north_west_corner_lat_deg, lon, lat)[2] == pytest.approx(
        50_000.0, abs=1e-6
    )


def test_north_west_corner_is_the_corner_of_cell_zero():
    assert OAHU.latlon_to_cell(21.829324 - 1e-7, -158.366117 + 1e-7) == (0, 0)
    assert OAHU.latlon_to_cell(21.829324 + 1e-6, -158.366117 + 1e-7) == (0, -1)


@pytest.mark.parametrize(
    "heading,compass", [(0, 90.0), (1, 45.0), (2, 0.0), (3, 315.0), (4, 270.0), (5, 225.0), (6, 180.0), (7, 135.0)]
)
def test_grid_heading_compass_conversion(heading, compass):
    assert heading_to_compass_deg(heading) == compass
    assert compass_deg_to_heading(compass) == heading
    assert compass_deg_to_heading(compass + 20.0) == heading


def test_parse_heading_accepts_names_and_indices_only():
    assert [parse_heading(n) for n in HEADING_NAMES] == list(range(8))
    assert parse_heading(" ne ") == 1
    assert parse_heading(7) == 7
    for bad in ("NNE", 8, -1, True, 2.0):
        with pytest.raises(GeorefError, match="heading") as caught:
            parse_heading(bad)
        assert isinstance(caught.value, GeorefError) and isinstance(caught.value, ValueError)


@pytest.mark.parametrize(
    "kwargs",
    [
        dict(north_west_corner_lat_deg=90.0),
        dict(north_west_corner_lon_deg=181.0),
        dict(cell_size_m=0.0),
        dict(cell_size_m=-5.0),
        dict(cell_size_m=math.inf),
        dict(cell_size_m=math.nan),
        dict(north_west_corner_lat_deg=math.nan),
        dict(north_west_corner_lon_deg="20"),
        dict(altitude_m=math.inf),
        dict(altitude_m=None),
    ],
)
def test_georef_rejects_out_of_range_values_with_an_error_naming_the_field(kwargs):
    base = dict(north_west_corner_lat_deg=10.0, north_west_corner_lon_deg=20.0, cell_size_m=100.0)
    base.update(kwargs)
    (name,) = kwargs
    with pytest.raises(GeorefError, match=name) as caught:
        Georef(**base)
    assert isinstance(caught.value, GeorefError) and isinstance(caught.value, ValueError)


def test_load_georef_reads_the_island_map():
    georef = load_georef("maps/island.yaml")
    assert georef == Georef(21.829324, -158.366117, 800.0, 120.0)


@pytest.mark.parametrize(
    "content,fragment",
    [
        ("- 1\n- 2\n", "mapping"),
        ("north_west_corner_lat_deg: 1\n", "missing north_west_corner_lon_deg, cell_size_m"),
        ("zoom: 3\n", "missing north_west_corner_lat_deg"),
        ("north_west_corner_lat_deg: x\nnorth_west_corner_lon_deg: 1\ncell_size_m: 1\n", "lat_deg 'x' is not a finite"),
        ("north_west_corner_lat_deg: 95\nnorth_west_corner_lon_deg: 1\ncell_size_m: 1\n", "outside"),
        ("north_west_corner_lat_deg: [\n", "cannot read"),
    ],
)
def test_load_georef_errors(tmp_path, content, fragment):
    path = tmp_path / "g.yaml"
    path.write_text(content)
    with pytest.raises(GeorefError, match=fragment) as caught:
        load_georef(path)
    assert str(caught.value).startswith(str(path)) and "\n" not in str(caught.value)
    assert isinstance(caught.value, GeorefError)


def test_georef_from_mapping_scales_cells_and_names_what_is_wrong():
    meta = {"north_west_corner_lat_deg": 47, "north_west_corner_lon_deg": 8, "cell_size_m": 10, "starts": []}
    assert georef_from_mapping(meta, cell_scale=2.0) == Georef(47.0, 8.0, 20.0, 120.0)
    assert georef_from_mapping({"starts": []}) is None
    with pytest.raises(GeorefError, match="altitude_m given without"):
        georef_from_mapping({"altitude_m": 100})
    with pytest.raises(GeorefError, match=r"cell_size_m 10+\.\.\. is not a finite number"):
        georef_from_mapping({**meta, "cell_size_m": 10**400})
    with pytest.raises(GeorefError, match="north_west_corner_lon_deg True is not a finite number"):
        georef_from_mapping({**meta, "north_west_corner_lon_deg": True})


def test_heading_steps_and_angles_agree():
    for heading, (dcol, drow) in enumerate(HEADING_STEPS):
        assert heading_of_step(dcol, -drow) == heading
        compass = math.radians(heading_to_compass_deg(heading))
        assert (math.sin(compass), -math.cos(compass)) == pytest.approx(
            (dcol / math.hypot(dcol, drow), drow / math.hypot(dcol, drow))
        )
    assert heading_of_step(0, 0) == 0


# --- the pyproj frame: a projection centre, arrays, and how far it moved the islands --------------

CENTRED = Georef(46.95, 6.85, 200.0, 120.0, projection_centre_lat_deg=46.9, projection_centre_lon_deg=6.9)


@pytest.mark.parametrize("georef", [OAHU, CENTRED], ids=["nw-corner", "centred"])
def test_cells_round_trip_exactly_in_either_frame(georef):
    for col in range(-20, 140, 7):
        for row in range(-20, 140, 11):
            lat, lon = georef.cell_to_latlon(col, row)
            assert georef.latlon_to_cell(lat, lon) == (col, row)
    assert georef.latlon_to_xy_m(georef.north_west_corner_lat_deg, georef.north_west_corner_lon_deg) == pytest.approx(
        (0.0, 0.0), abs=1e-6
    )


def test_the_projection_centre_is_the_frame_s_and_comes_as_a_pair(tmp_path):
    geod = Geod(ellps="WGS84")
    # distances from the centre are exact in an azimuthal equidistant frame
    east, south = CENTRED.latlon_to_xy_m(46.9, 6.9)
    lat, lon = CENTRED.xy_m_to_latlon(east + 3000.0, south - 4000.0)
    assert geod.inv(6.9, 46.9, lon, lat)[2] == pytest.approx(5000.0, abs=1e-6)
    assert CENTRED.projection_centre == (46.9, 6.9) and OAHU.projection_centre == (21.829324, -158.366117)
    with pytest.raises(GeorefError, match="projection_centre_lat_deg given without projection_centre_lon_deg"):
        Georef(46.95, 6.85, 200.0, projection_centre_lat_deg=46.9)
    with pytest.raises(GeorefError, match="projection_centre_lon_deg 200.0 is outside"):
        Georef(46.95, 6.85, 200.0, projection_centre_lat_deg=46.9, projection_centre_lon_deg=200.0)
    with pytest.raises(GeorefError, match="projection_centre_lat_deg given without north_west"):
        georef_from_mapping({"projection_centre_lat_deg": 1.0})
    path = tmp_path / "g.yaml"
    path.write_text("".join(f"{k}: {v!r}\n" for k, v in CENTRED.to_mapping().items()))
    assert load_georef(path) == CENTRED
    assert set(OAHU.to_mapping()) == {
        "north_west_corner_lat_deg",
        "north_west_corner_lon_deg",
        "cell_size_m",
        "altitude_m",
    }


def test_conversions_take_arrays():
    import numpy as np

    lat, lon = OAHU.xy_m_to_latlon(np.array([0.0, 800.0]), np.array([0.0, 1600.0]))
    assert (lat[1], lon[1]) == pytest.approx(OAHU.cell_to_latlon(0.5, 1.5))


def _old_equirectangular(georef, east_m, south_m):
    m_per_deg_lat = 6_371_008.8 * math.pi / 180.0
    m_per_deg_lon = m_per_deg_lat * math.cos(math.radians(georef.north_west_corner_lat_deg))
    return (
        georef.north_west_corner_lat_deg - south_m / m_per_deg_lat,
        georef.north_west_corner_lon_deg + east_m / m_per_deg_lon,
    )


@pytest.mark.parametrize(("name", "far_corner_m"), [("island", (740, 760)), ("malta", (345, 360))])
def test_how_far_the_frame_moved_the_islands_far_corners(name, far_corner_m):
    """docs/maps.md, "Georeference": the pyproj frame against the old spherical equirectangular one."""
    georef = load_georef(f"maps/{name}.yaml")
    side = 100 * georef.cell_size_m
    old_lat, old_lon = _old_equirectangular(georef, side, side)
    lat, lon = georef.xy_m_to_latlon(side, side)
    shift = Geod(ellps="WGS84").inv(old_lon, old_lat, lon, lat)[2]
    assert far_corner_m[0] < shift < far_corner_m[1]


def test_conversions_from_many_threads_at_once_agree_with_one_thread():
    """A pyproj Transformer shared by threads returns wrong points; each thread gets its own."""
    import threading

    georef = Georef(21.829324, -158.366117, 800.0, 120.0)
    points = [(37.0 * i, 53.0 * i) for i in range(2000)]
    expected = [georef.xy_m_to_latlon(*p) for p in points]
    wrong: list[int] = []
    start = threading.Barrier(4)

    def convert() -> None:
        start.wait()
        for _ in range(5):
            got = [georef.xy_m_to_latlon(*p) for p in points]
            wrong.append(sum(g != e for g, e in zip(got, expected)))

    threads = [threading.Thread(target=convert) for _ in range(4)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert wrong == [0] * 20
