"""Geofence items (mission_type 1): the builders, MissionServer(fence=True), the client transfers,
and ArduPilot's item-0-is-home conventions, sans-IO through real MAVLink 2 bytes (Wire)."""

import pytest

from decsmu_base.georef import Georef
from mission_io.client import ClearTransfer, DownloadTransfer, TransferSettings, UploadTransfer
from mission_io.errors import MissionIoError
from mission_io.link import mavlink2
from mission_io.missions import (
    MissionItem,
    fence_circle_items,
    fence_circles,
    fence_polygon_items,
    fence_polygons,
    fence_problem,
    home_item,
    path_to_items,
    renumbered,
    same_mission,
)
from mission_io.server import MissionServer
from testing.wire import Wire

M = mavlink2
GEO = Georef(21.829324, -158.366117, 800.0, 120.0)
MISSION = path_to_items([(1, 1), (2, 2), (3, 3)], GEO)
SQUARE = [(21.80, -158.40), (21.80, -158.30), (21.90, -158.30), (21.90, -158.40)]
TRIANGLE = [(21.84, -158.37), (21.84, -158.36), (21.85, -158.365)]
SETTINGS = TransferSettings(255, 190, 1, 1)
UP = Wire(255, 190, 1, 1)
DOWN = Wire(1, 1, 255, 190)


def run(transfer, server, *, tamper=None):
    """Drive a client transfer against the server to its end (no clock needed: nothing is lost)."""
    out = UP(transfer.start(0.0))
    for _ in range(1000):
        if transfer.done:
            return transfer
        replies = []
        for msg in out:
            replies.extend(server.handle(msg, 0.0))
        out = []
        for msg in DOWN(replies):
            out.extend(UP(transfer.handle(msg, 0.0)))
        if not out and not transfer.done:
            raise AssertionError("stalled")
    raise AssertionError("no end")


def fenced_server(**kw):
    server = MissionServer(1, 1, fence=True, **kw)
    run(UploadTransfer(MISSION, SETTINGS), server)
    return server


def test_polygon_and_circle_items_follow_the_fence_commands():
    items = fence_polygon_items(SQUARE, inclusion=True) + fence_polygon_items(TRIANGLE, inclusion=False, seq0=4)
    assert [i.command for i in items] == [5001] * 4 + [5002] * 3
    assert [i.param1 for i in items] == [4.0] * 4 + [3.0] * 3
    assert [i.seq for i in items] == list(range(7))
    assert {(i.frame, i.mission_type) for i in items} == {(0, 1)}
    assert (items[0].x, items[0].y) == (218000000, -1584000000)
    assert fence_polygons(items) == [(True, SQUARE), (False, TRIANGLE)]
    [circle] = fence_circle_items(21.85, -158.35, 500.0, inclusion=False, seq0=7)
    assert (circle.command, circle.param1, circle.seq, circle.mission_type) == (5004, 500.0, 7, 1)
    assert fence_circles(items + [circle]) == [(False, 21.85, -158.35, 500.0)]
    assert fence_polygons(items + [circle]) == [(True, SQUARE), (False, TRIANGLE)]
    with pytest.raises(MissionIoError):
        fence_polygon_items(SQUARE[:2])


def test_a_wrong_vertex_count_is_a_problem():
    items = fence_polygon_items(SQUARE)
    assert fence_problem(items) is None
    assert "consecutive" in fence_problem(items[:3])
    assert "integer >= 3" in fence_problem([MissionItem(**{**items[0].__dict__, "param1": 2.0})])
    with pytest.raises(MissionIoError):
        fence_polygons(items[:3])


def test_fence_round_trip_leaves_the_mission_untouched():
    server = fenced_server()
    version, current = server.version, server.current_seq
    fence = fence_polygon_items(SQUARE) + fence_circle_items(21.85, -158.35, 300.0, seq0=4)
    upload = run(UploadTransfer(fence, SETTINGS), server)
    assert upload.error is None and upload.mission_type == 1
    assert same_mission(server.fence, fence) and server.fence_version == 1
    assert same_mission(server.items, MISSION) and server.version == version and server.current_seq == current
    download = run(DownloadTransfer(SETTINGS, mission_type=1), server)
    assert download.error is None and same_mission(download.items, fence)
    mission = run(DownloadTransfer(SETTINGS), server)
    assert same_mission(mission.items, MISSION)
    clear = run(ClearTransfer(SETTINGS, mission_type=1), server)
    assert clear.error is None and server.fence == () and same_mission(server.items, MISSION)


def test_every_fence_message_carries_mission_type_1():
    server = fenced_server()
    seen = []
    t = UploadTransfer(fence_polygon_items(TRIANGLE), SETTINGS)
    out = UP(t.start(0.0))
    while not t.done:
        seen.extend(out)
        replies = DOWN([r for m in out for r in server.handle(m, 0.0)])
        seen.extend(replies)
        out = UP([o for m in replies for o in t.handle(m, 0.0)])
    assert [m.get_type() for m in seen] == ["MISSION_COUNT"] + ["MISSION_REQUEST_INT", "MISSION_ITEM_INT"] * 3 + [
        "MISSION_ACK"
    ]
    assert {m.mission_type for m in seen} == {1}


def test_a_polygon_with_a_wrong_vertex_count_is_invalid_and_keeps_the_old_fence():
    server = fenced_server()
    good = fence_polygon_items(TRIANGLE)
    run(UploadTransfer(good, SETTINGS), server)
    bad = fence_polygon_items(SQUARE)[:3]  # says 4 vertices, has 3
    upload = run(UploadTransfer(bad, SETTINGS), server)
    assert upload.error is not None and upload.error.result == M.MAV_MISSION_INVALID
    assert same_mission(server.fence, good) and not server.receiving
    circle = [MissionItem(**{**fence_circle_items(21.8, -158.3, 10.0)[0].__dict__, "param1": 0.0})]
    assert run(UploadTransfer(circle, SETTINGS), server).error.result == M.MAV_MISSION_INVALID_PARAM1


def test_rally_stays_unsupported_and_the_default_server_refuses_fences():
    server = fenced_server()
    [ack] = DOWN(server.handle(UP([M.MAVLink_mission_count_message(1, 1, 2, 2)])[0], 0.0))
    assert (ack.type, ack.mission_type) == (M.MAV_MISSION_UNSUPPORTED, 2)
    plain = MissionServer(1, 1)
    upload = run(UploadTransfer(fence_polygon_items(SQUARE), SETTINGS), plain)
    assert upload.error.result == M.MAV_MISSION_UNSUPPORTED


def test_clear_all_of_type_all_clears_both():
    server = fenced_server()
    run(UploadTransfer(fence_polygon_items(SQUARE), SETTINGS), server)
    assert run(ClearTransfer(SETTINGS, mission_type=M.MAV_MISSION_TYPE_ALL), server).error is None
    assert server.items == () and server.fence == ()


def test_an_upload_takes_its_items_type_and_refuses_a_mix():
    with pytest.raises(MissionIoError):
        UploadTransfer(MISSION + fence_polygon_items(SQUARE, seq0=3), SETTINGS)
    assert UploadTransfer([], SETTINGS, mission_type=1).mission_type == 1
    assert UploadTransfer([], SETTINGS).mission_type == 0
    server = fenced_server()
    run(UploadTransfer(fence_polygon_items(SQUARE), SETTINGS), server)
    assert run(UploadTransfer([], SETTINGS, mission_type=1), server).error is None
    assert server.fence == () and same_mission(server.items, MISSION)


def test_a_fence_download_ignores_mission_messages():
    t = DownloadTransfer(SETTINGS, mission_type=1)
    [rl] = UP(t.start(0.0))
    assert (rl.get_type(), rl.mission_type) == ("MISSION_REQUEST_LIST", 1)
    assert t.handle(DOWN([M.MAVLink_mission_count_message(255, 190, 3, 0)])[0], 0.0) == []
    [req] = UP(t.handle(DOWN([M.MAVLink_mission_count_message(255, 190, 3, 1)])[0], 0.0))
    assert (req.seq, req.mission_type) == (0, 1)


def test_ardupilot_conventions_item_0_is_home_and_the_current_item_is_kept():
    home = home_item(21.5, -158.0)
    server = MissionServer(1, 1, home_item=lambda: home, keep_current=True)
    uploaded = [MissionItem.waypoint(0, 1.0, 2.0, 3.0), *path_to_items([(1, 1), (2, 2), (3, 3)], GEO)[:3]]
    run(UploadTransfer(uploaded, SETTINGS), server)
    assert server.items[0] == home and same_mission(server.items, renumbered([home, *uploaded[1:]]))
    assert server.current_seq == 1  # the first item flown
    assert server.set_current(3) and server.current_seq == 3
    run(UploadTransfer(uploaded, SETTINGS), server)
    assert server.current_seq == 3  # kept, as ArduPlane does: send MISSION_SET_CURRENT after a renumbering
    run(UploadTransfer(uploaded[:2], SETTINGS), server)
    assert server.current_seq == 3 and len(server.items) == 2  # shorter: kept too (the vehicle flies on)
    assert server.set_current(0) and server.current_seq == 1  # 0 is home: the mission restarts at 1
    download = run(DownloadTransfer(SETTINGS), server)
    assert download.items[0].same_as(home)
