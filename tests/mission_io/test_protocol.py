"""The mission protocol state machines, both sides, over real MAVLink 2 bytes but no sockets."""

import random

import pytest

from decsmu_base.georef import Georef
from mission_io.client import ClearTransfer, DownloadTransfer, TransferSettings, UploadTransfer
from mission_io.errors import MissionIoError
from mission_io.link import mavlink2
from mission_io.missions import MissionItem, path_to_items
from mission_io.protocol import MissionTimeoutError, MissionUploadError
from mission_io.server import MissionServer
from testing.wire import Wire

M = mavlink2
OAHU = Georef(21.829324, -158.366117, 800.0, 120.0)
ITEMS = path_to_items([(10, 10), (11, 11), (12, 12), (13, 12), (14, 12), (15, 11), (16, 10)], OAHU)
OLD = path_to_items([(1, 1), (2, 2)], OAHU)


GCS = Wire(255, 190, 1, 1)  # ground -> vehicle
VEHICLE = Wire(1, 1, 255, 190)  # vehicle -> ground
OTHER_GCS = Wire(254, 190, 1, 1)


def to_server(server, msgs, now=0.0, wire=GCS):
    replies = []
    for msg in wire(msgs):
        replies.extend(server.handle(msg, now))
    return VEHICLE(replies)


def server_with(items):
    server = MissionServer(1, 1)
    if items:
        upload(server, items)
    return server


def exchange(transfer, server, *, drop=0.0, dup=0.0, seed=0, dt=0.05, max_s=120.0):
    """Run one client transfer against the server over a lossy, duplicating channel (fake clock)."""
    rng = random.Random(seed)
    now = 0.0

    def lossy(msgs):
        out = []
        for msg in msgs:
            if rng.random() < drop:
                continue
            out.append(msg)
            if rng.random() < dup:
                out.append(msg)
        return out

    to_vehicle = lossy(GCS(transfer.start(now)))
    while not transfer.done and now < max_s:
        replies = []
        for msg in to_vehicle:
            replies.extend(server.handle(msg, now))
        replies.extend(server.poll(now))
        to_vehicle = []
        for msg in lossy(VEHICLE(replies)):
            to_vehicle.extend(transfer.handle(msg, now))
        now += dt
        to_vehicle.extend(transfer.poll(now))
        to_vehicle = lossy(GCS(to_vehicle))
    return transfer


def upload(server, items, **kw):
    return exchange(UploadTransfer(items, TransferSettings(255, 190, 1, 1, 1.5, kw.pop("retries", 5))), server, **kw)


def test_upload_replaces_the_mission_and_restarts_at_item_zero():
    server = server_with(OLD)
    server.current_seq = 1
    version = server.version
    transfer = upload(server, ITEMS)
    assert transfer.done and transfer.error is None
    assert list(server.items) == ITEMS
    assert server.current_seq == 0 and server.version == version + 1


@pytest.mark.parametrize("seed", range(8))
def test_upload_download_clear_survive_loss_and_duplicates(seed):
    server = server_with(OLD)
    up = upload(server, ITEMS, drop=0.25, dup=0.2, seed=seed, retries=12)
    assert up.error is None and list(server.items) == ITEMS
    down = exchange(
        DownloadTransfer(TransferSettings(255, 190, 1, 1, 1.5, 12)), server, drop=0.25, dup=0.2, seed=seed + 100
    )
    assert down.error is None
    assert all(a.same_as(b) for a, b in zip(down.items, ITEMS)) and len(down.items) == len(ITEMS)
    clear = exchange(
        ClearTransfer(TransferSettings(255, 190, 1, 1, 1.5, 12)), server, drop=0.25, dup=0.2, seed=seed + 200
    )
    assert clear.error is None and server.items == ()


def test_count_zero_clears_and_is_accepted():
    server = server_with(OLD)
    transfer = upload(server, [])
    assert transfer.error is None and server.items == ()


def test_count_65535_is_no_space_and_the_old_mission_stays():
    server = server_with(OLD)
    [ack] = to_server(server, [M.MAVLink_mission_count_message(1, 1, 65535, 0)])
    assert ack.get_type() == "MISSION_ACK" and ack.type == M.MAV_MISSION_NO_SPACE
    assert list(server.items) == OLD


def _bad(item_kw):
    base = dict(
        seq=0,
        frame=6,
        command=16,
        current=0,
        autocontinue=1,
        param1=0.0,
        param2=0.0,
        param3=0.0,
        param4=0.0,
        x=ITEMS[0].x,
        y=ITEMS[0].y,
        z=120.0,
    )
    base.update(item_kw)
    return [MissionItem(**base)] + ITEMS[1:]


@pytest.mark.parametrize(
    "item_kw,result",
    [
        (dict(frame=2), M.MAV_MISSION_UNSUPPORTED_FRAME),
        (dict(frame=1), M.MAV_MISSION_UNSUPPORTED_FRAME),
        (dict(command=22), M.MAV_MISSION_UNSUPPORTED),
        (dict(x=910_000_000), M.MAV_MISSION_INVALID_PARAM5_X),
        (dict(y=-1_800_000_001), M.MAV_MISSION_INVALID_PARAM6_Y),
        (dict(z=float("nan")), M.MAV_MISSION_INVALID_PARAM7),
    ],
)
def test_refused_items_carry_the_mission_result_and_keep_the_old_mission(item_kw, result):
    server = server_with(OLD)
    transfer = upload(server, _bad(item_kw))
    assert isinstance(transfer.error, MissionUploadError)
    assert isinstance(transfer.error, MissionIoError)
    assert transfer.error.result == result
    assert transfer.error.result_name in str(transfer.error)
    assert list(server.items) == OLD and not server.receiving


@pytest.mark.parametrize("frame", [0, 3, 6])
def test_the_three_global_frames_are_accepted(frame):
    server = server_with(OLD)
    assert upload(server, _bad(dict(frame=frame))).error is None


def _item_msg(item):
    return M.MAVLink_mission_item_int_message(
        1, 1, item.seq, item.frame, item.command, item.current, item.autocontinue, 0, 0, 0, 0, item.x, item.y, item.z, 0
    )


def test_duplicate_and_out_of_order_items_re_request_the_expected_one():
    server = server_with(OLD)
    [req] = to_server(server, [M.MAVLink_mission_count_message(1, 1, 7, 0)])
    assert (req.get_type(), req.seq) == ("MISSION_REQUEST_INT", 0)
    assert [r.seq for r in to_server(server, [_item_msg(ITEMS[0])])] == [1]
    assert [r.seq for r in to_server(server, [_item_msg(ITEMS[0])])] == [1]  # duplicate
    assert [r.seq for r in to_server(server, [_item_msg(ITEMS[3])])] == [1]  # out of order
    # A repeated count restarts from item 0 (it used to resume: how two missions got spliced).
    assert [r.seq for r in to_server(server, [M.MAVLink_mission_count_message(1, 1, 7, 0)])] == [0]
    assert list(server.items) == OLD


def test_stalled_upload_is_re_requested_then_cancelled_keeping_the_old_mission():
    server = server_with(OLD)
    to_server(server, [M.MAVLink_mission_count_message(1, 1, 7, 0)], now=0.0)
    to_server(server, [_item_msg(ITEMS[0])], now=0.1)
    sent = []
    now = 0.1
    while server.receiving and now < 30:
        now += 0.1
        sent.extend(VEHICLE(server.poll(now)))
    assert [m.get_type() for m in sent] == ["MISSION_REQUEST_INT"] * 5 + ["MISSION_ACK"]
    assert all(m.seq == 1 for m in sent[:5])
    assert sent[-1].type == M.MAV_MISSION_OPERATION_CANCELLED
    assert 0.1 + 6 * 1.5 <= now + 1e-9 <= 0.1 + 6 * 1.6 + 1e-9  # six waits of one timeout each, 0.1 s ticks
    assert list(server.items) == OLD


def test_messages_for_another_system_are_ignored():
    server = server_with(OLD)
    for msg in (
        M.MAVLink_mission_count_message(99, 1, 3, 0),
        M.MAVLink_mission_clear_all_message(99, 1, 0),
        M.MAVLink_mission_request_list_message(2, 0, 0),
        M.MAVLink_mission_count_message(1, 42, 3, 0),
    ):
        assert to_server(server, [msg]) == []
    assert list(server.items) == OLD


def test_second_ground_station_is_denied_while_an_upload_runs():
    server = server_with(OLD)
    to_server(server, [M.MAVLink_mission_count_message(1, 1, 7, 0)])
    [ack] = to_server(server, [M.MAVLink_mission_count_message(1, 1, 2, 0)], wire=OTHER_GCS)
    assert ack.type == M.MAV_MISSION_DENIED and ack.target_system == 254
    [req] = to_server(server, [M.MAVLink_mission_count_message(1, 1, 2, 0)])  # same GCS restarts
    assert req.seq == 0
    to_server(server, [_item_msg(OLD[0])])
    replies = to_server(server, [_item_msg(OLD[1])])
    assert replies[0].type == M.MAV_MISSION_ACCEPTED and list(server.items) == OLD


def test_lost_final_ack_is_answered_again_when_the_last_item_is_repeated():
    server = server_with([])
    upload(server, OLD)
    [ack] = to_server(server, [_item_msg(OLD[-1])])
    assert ack.type == M.MAV_MISSION_ACCEPTED and list(server.items) == OLD


def test_download_request_out_of_range_is_invalid_sequence_and_legacy_request_gets_float_item():
    server = server_with(OLD)
    [ack] = to_server(server, [M.MAVLink_mission_request_int_message(1, 1, 5, 0)])
    assert ack.type == M.MAV_MISSION_INVALID_SEQUENCE
    [item] = to_server(server, [M.MAVLink_mission_request_message(1, 1, 1, 0)])
    assert item.get_type() == "MISSION_ITEM" and item.x == pytest.approx(OLD[1].x / 1e7, abs=1e-6)


def test_fence_and_rally_are_unsupported():
    server = server_with(OLD)
    [ack] = to_server(server, [M.MAVLink_mission_count_message(1, 1, 3, M.MAV_MISSION_TYPE_FENCE)])
    assert ack.type == M.MAV_MISSION_UNSUPPORTED and ack.mission_type == M.MAV_MISSION_TYPE_FENCE
    assert list(server.items) == OLD


def test_set_current_moves_only_within_the_mission():
    server = server_with(ITEMS)
    [cur] = to_server(server, [M.MAVLink_mission_set_current_message(1, 1, 4)])
    assert cur.get_type() == "MISSION_CURRENT" and cur.seq == 4 and cur.total == 7
    cur, text = to_server(server, [M.MAVLink_mission_set_current_message(1, 1, 40)])
    assert cur.seq == 4 and server.current_seq == 4
    assert text.get_type() == "STATUSTEXT" and text.severity == M.MAV_SEVERITY_WARNING


def test_client_times_out_after_its_retries_with_a_timeout_error():
    transfer = UploadTransfer(ITEMS, TransferSettings(255, 190, 1, 1, 1.5, 5))
    sends = [transfer.start(0.0)]
    now = 0.0
    while not transfer.done:
        now += 0.25
        out = transfer.poll(now)
        if out:
            sends.append(out)
    # The count and its 5 re-sends, then the cancel (the transfer is given up).
    assert len(sends) == 7 and all(s[0].get_type() == "MISSION_COUNT" for s in sends[:6])
    [cancel] = sends[-1]
    assert cancel.get_type() == "MISSION_ACK" and cancel.type == M.MAV_MISSION_OPERATION_CANCELLED
    assert transfer.retries == 5 and transfer.cancelled_at_s == now
    assert isinstance(transfer.error, MissionTimeoutError) and isinstance(transfer.error, TimeoutError)
    assert now == pytest.approx(6 * 1.5, abs=0.3)


def test_client_ignores_a_stale_accept_and_messages_from_other_vehicles():
    transfer = UploadTransfer(ITEMS, TransferSettings(255, 190, 1, 1, 1.5, 5))
    transfer.start(0.0)
    assert transfer.handle(VEHICLE([M.MAVLink_mission_ack_message(255, 190, 0, 0)])[0], 0.1) == []
    assert not transfer.done
    other = Wire(2, 1, 255, 190)
    assert transfer.handle(other([M.MAVLink_mission_request_int_message(255, 190, 0, 0)])[0], 0.1) == []
    [item] = transfer.handle(VEHICLE([M.MAVLink_mission_request_int_message(255, 190, 0, 0)])[0], 0.1)
    assert item.get_type() == "MISSION_ITEM_INT" and item.seq == 0
