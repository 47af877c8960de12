"""MissionServer (vehicle side) against mavlink.io "Mission Protocol", rule by rule.

Real MAVLink 2 bytes through an in-memory `Wire` (no sockets); time is driven by the now_s values
passed in, never by sleeping.
"""

import pytest

from decsmu_base.georef import Georef
from mission_io.link import mavlink2
from mission_io.missions import MissionItem, path_to_items, same_mission
from mission_io.server import MissionServer
from testing.wire import Wire

M = mavlink2
GEO = Georef(21.829324, -158.366117, 800.0, 120.0)
OLD = path_to_items([(1, 1), (2, 2)], GEO)
A = path_to_items([(10, 10), (11, 11), (12, 12)], GEO)
B = path_to_items([(20, 20), (21, 21), (22, 22)], GEO)  # same length as A
C = path_to_items([(30, 30), (31, 31)], GEO)  # shorter


GCS = Wire(255, 190, 1, 1)
OTHER_GCS = Wire(254, 190, 1, 1)
VEHICLE = Wire(1, 1, 255, 190)


def send(server, *msgs, now=0.0, wire=GCS):
    replies = []
    for msg in wire(list(msgs)):
        replies.extend(server.handle(msg, now))
    return VEHICLE(replies)


def count(n, mission_type=0):
    return M.MAVLink_mission_count_message(1, 1, n, mission_type)


def item(it, seq=None, command=None, frame=None):
    return M.MAVLink_mission_item_int_message(
        1,
        1,
        it.seq if seq is None else seq,
        it.frame if frame is None else frame,
        it.command if command is None else command,
        0,
        it.autocontinue,
        it.param1,
        it.param2,
        it.param3,
        it.param4,
        it.x,
        it.y,
        it.z,
        0,
    )


def ack(result, mission_type=0):
    return M.MAVLink_mission_ack_message(1, 1, result, mission_type)


def kinds(msgs):
    return [m.get_type() for m in msgs]


def load(server, items, now=0.0, wire=GCS):
    """A clean upload, step by step; returns the replies to the last item."""
    [req] = send(server, count(len(items)), now=now, wire=wire)
    assert (req.get_type(), req.seq) == ("MISSION_REQUEST_INT", 0)
    replies = []
    for it in items:
        replies = send(server, item(it), now=now, wire=wire)
    return replies


same = same_mission  # as mission_io compares a read-back


@pytest.fixture
def server():
    s = MissionServer(1, 1)
    load(s, OLD)
    return s


# -- upload ------------------------------------------------------------------------------------


def test_upload_requests_every_item_in_order_then_acks_and_reports_current(server):
    server.current_seq = 1
    version = server.version
    [req] = send(server, count(3))
    assert (req.seq, req.target_system, req.target_component, req.mission_type) == (0, 255, 190, 0)
    assert [r.seq for r in send(server, item(A[0]))] == [1]
    assert [r.seq for r in send(server, item(A[1]))] == [2]
    assert same(server.items, OLD) and server.receiving  # the old mission flies until the last item
    done, current = send(server, item(A[2]))
    assert (done.get_type(), done.type, done.target_system) == ("MISSION_ACK", M.MAV_MISSION_ACCEPTED, 255)
    assert (current.get_type(), current.seq, current.total) == ("MISSION_CURRENT", 0, 3)
    assert same(server.items, A) and server.current_seq == 0 and server.version == version + 1
    assert not server.receiving and server.uploads_completed == 2


def test_upload_accepts_waypoint_and_loiter_unlimited_in_the_three_global_frames():
    s = MissionServer(1, 1)
    loiter = MissionItem(0, 6, M.MAV_CMD_NAV_LOITER_UNLIM, 0, 1, 0.0, 0.0, 80.0, 0.0, A[0].x, A[0].y, 120.0)
    for frame in (0, 3, 6):
        send(s, count(2))
        send(s, item(A[0], frame=frame))
        [done, _] = send(s, item(loiter, seq=1, frame=frame))
        assert done.type == M.MAV_MISSION_ACCEPTED
        assert s.items[1].command == M.MAV_CMD_NAV_LOITER_UNLIM and s.items[1].frame == frame


@pytest.mark.parametrize("command", [M.MAV_CMD_NAV_LAND, M.MAV_CMD_NAV_LOITER_TIME, M.MAV_CMD_DO_CHANGE_SPEED])
def test_upload_of_another_command_is_unsupported_and_keeps_the_old_mission(server, command):
    send(server, count(2))
    [refusal] = send(server, item(A[0], command=command))
    assert refusal.get_type() == "MISSION_ACK" and refusal.type == M.MAV_MISSION_UNSUPPORTED
    assert same(server.items, OLD) and not server.receiving


def test_upload_of_count_zero_clears_and_is_accepted(server):
    version = server.version
    [done] = send(server, count(0))
    assert done.type == M.MAV_MISSION_ACCEPTED and server.items == () and server.version == version + 1


def test_upload_of_count_zero_from_the_partner_during_an_upload_clears(server):
    send(server, count(3))
    send(server, item(A[0]))
    [done] = send(server, count(0))
    assert done.type == M.MAV_MISSION_ACCEPTED and server.items == () and not server.receiving


def test_upload_count_too_large_is_no_space_and_the_old_mission_stays():
    s = MissionServer(1, 1, max_items=5)
    load(s, OLD)
    [refusal] = send(s, count(6))
    assert refusal.type == M.MAV_MISSION_NO_SPACE and same(s.items, OLD) and not s.receiving
    [req] = send(s, count(5))  # the limit itself is fine
    assert req.get_type() == "MISSION_REQUEST_INT" and req.seq == 0


def test_upload_count_65535_is_no_space(server):
    [refusal] = send(server, count(65535))
    assert refusal.type == M.MAV_MISSION_NO_SPACE and same(server.items, OLD)


# -- bad sequence numbers ----------------------------------------------------------------------


def test_bad_seq_items_are_dropped_and_the_expected_seq_requested_again(server):
    send(server, count(3))
    assert [r.seq for r in send(server, item(A[1]))] == [0]  # ahead of the expected one
    assert [r.seq for r in send(server, item(A[0]))] == [1]
    assert [r.seq for r in send(server, item(A[0]))] == [1]  # duplicate
    assert [r.seq for r in send(server, item(A[2]))] == [1]  # skips one
    assert [r.seq for r in send(server, item(A[0], seq=7))] == [1]  # beyond the count
    send(server, item(A[1]))
    [done, _] = send(server, item(A[2]))
    assert done.type == M.MAV_MISSION_ACCEPTED and same(server.items, A)


def test_bad_seq_items_do_not_restart_the_stall_timer(server):
    send(server, count(3), now=0.0)
    send(server, item(A[0]), now=0.0)
    sent, tick = [], 0
    while server.receiving and tick < 300:
        tick += 1
        if tick % 10 == 0:  # a wrong item every second
            send(server, item(A[0]), now=tick / 10)
        sent.extend(VEHICLE(server.poll(tick / 10)))
    assert kinds(sent) == ["MISSION_REQUEST_INT"] * 5 + ["MISSION_ACK"]
    assert sent[-1].type == M.MAV_MISSION_OPERATION_CANCELLED
    assert 6 * 1.5 <= tick / 10 <= 6 * 1.5 + 0.1  # as if the wrong items never came
    assert same(server.items, OLD)


# -- restart by a new count: never spliced -------------------------------------------------------


def test_restart_by_a_count_of_the_same_length_starts_again_at_item_zero(server):
    send(server, count(3))
    send(server, item(A[0]))
    send(server, item(A[1]))
    [req] = send(server, count(3))  # same length: it used to resume at seq 2
    assert req.seq == 0
    assert [r.seq for r in send(server, item(B[0]))] == [1]
    send(server, item(B[1]))
    [done, _] = send(server, item(B[2]))
    assert done.type == M.MAV_MISSION_ACCEPTED and same(server.items, B)  # not A[0], A[1], B[2]


def test_restart_by_a_count_of_another_length_starts_again_at_item_zero(server):
    send(server, count(3))
    send(server, item(A[0]))
    [req] = send(server, count(2))
    assert req.seq == 0
    send(server, item(C[0]))
    [done, _] = send(server, item(C[1]))
    assert done.type == M.MAV_MISSION_ACCEPTED and same(server.items, C)


def test_restart_by_a_duplicated_count_costs_a_restart_but_uploads_the_mission(server):
    send(server, count(3))
    send(server, item(A[0]))
    assert [r.seq for r in send(server, count(3))] == [0]
    for it in A[:2]:
        send(server, item(it))
    [done, _] = send(server, item(A[2]))
    assert done.type == M.MAV_MISSION_ACCEPTED and same(server.items, A)


# -- cancel -------------------------------------------------------------------------------------


@pytest.mark.parametrize("result", [M.MAV_MISSION_OPERATION_CANCELLED, M.MAV_MISSION_ERROR, M.MAV_MISSION_DENIED])
def test_cancel_by_the_ground_station_ends_the_upload_at_once(server, result):
    send(server, count(3), now=0.0)
    send(server, item(A[0]), now=0.1)
    assert send(server, ack(result), now=0.2) == []
    assert not server.receiving and same(server.items, OLD)
    assert all(server.poll(t / 10) == [] for t in range(2, 200))  # no further requests, ever
    assert send(server, item(A[1]), now=20.0) == []  # late items of the cancelled upload: ignored


def test_cancel_by_the_ground_station_then_a_new_upload_works(server):
    send(server, count(3))
    send(server, item(A[0]))
    send(server, ack(M.MAV_MISSION_OPERATION_CANCELLED))
    [done, _] = load(server, C)
    assert done.type == M.MAV_MISSION_ACCEPTED and same(server.items, C)


def test_cancel_ack_accepted_from_the_partner_does_not_end_an_upload(server):
    send(server, count(3))
    assert send(server, ack(M.MAV_MISSION_ACCEPTED)) == []  # e.g. the end of its own download
    assert server.receiving
    assert [r.seq for r in send(server, item(A[0]))] == [1]


def test_cancel_by_another_ground_station_is_ignored(server):
    send(server, count(3))
    assert send(server, ack(M.MAV_MISSION_OPERATION_CANCELLED), wire=OTHER_GCS) == []
    assert server.receiving


def test_cancel_by_the_vehicle_after_its_retries_keeps_the_old_mission(server):
    send(server, count(3), now=0.0)
    send(server, item(A[0]), now=0.1)
    sent, now = [], 0.1
    while server.receiving and now < 30:
        now += 0.1
        sent.extend(VEHICLE(server.poll(now)))
    assert kinds(sent) == ["MISSION_REQUEST_INT"] * 5 + ["MISSION_ACK"]
    assert all(m.seq == 1 for m in sent[:5]) and sent[-1].type == M.MAV_MISSION_OPERATION_CANCELLED
    assert sent[-1].target_system == 255
    assert same(server.items, OLD) and server.uploads_failed == 1


# -- timeouts and retries -------------------------------------------------------------------------


def test_timeouts_re_request_after_item_timeout_wall_time_and_progress_resets_the_retries():
    s = MissionServer(1, 1, item_timeout_s=0.5, retries=2)
    send(s, count(3), now=10.0)
    assert s.poll(10.49) == []
    [again] = VEHICLE(s.poll(10.5))
    assert again.seq == 0
    [again] = VEHICLE(s.poll(11.0))
    assert again.seq == 0
    send(s, item(A[0]), now=11.2)  # progress: two more retries from here
    assert s.poll(11.6) == []
    assert [m.seq for m in VEHICLE(s.poll(11.7))] == [1]
    assert [m.seq for m in VEHICLE(s.poll(12.2))] == [1]
    [cancel] = VEHICLE(s.poll(12.7))
    assert cancel.type == M.MAV_MISSION_OPERATION_CANCELLED and not s.receiving


# -- a second ground station ----------------------------------------------------------------------


def test_second_ground_station_count_is_denied_and_the_running_upload_unaffected(server):
    send(server, count(3))
    send(server, item(A[0]))
    [denied] = send(server, count(2), wire=OTHER_GCS)
    assert denied.type == M.MAV_MISSION_DENIED and (denied.target_system, denied.target_component) == (254, 190)
    assert send(server, item(C[1]), wire=OTHER_GCS) == []  # its items are ignored too
    assert [r.seq for r in send(server, item(A[1]))] == [2]
    [done, _] = send(server, item(A[2]))
    assert done.type == M.MAV_MISSION_ACCEPTED and same(server.items, A)


def test_the_same_sysid_from_another_source_is_another_ground_station(server):
    """The partner is (source, sysid, compid): a second sender using 255/190 from another address
    cannot join, cancel or replace the running upload."""

    def at(source, *msgs):
        return VEHICLE([r for m in GCS(list(msgs)) for r in server.handle(m, 0.0, source)])

    at("a", count(3))
    at("a", item(A[0]))
    [denied] = at("b", count(2))
    assert denied.type == M.MAV_MISSION_DENIED
    assert at("b", item(A[1])) == [] and at("b", ack(M.MAV_MISSION_OPERATION_CANCELLED)) == []
    assert server.receiving and server.transfer_source == "a" and server.transfer_partner == (255, 190)
    assert [r.seq for r in at("a", item(A[1]))] == [2]
    [done, _] = at("a", item(A[2]))
    assert done.type == M.MAV_MISSION_ACCEPTED and same(server.items, A)
    assert at("b", item(A[2])) == []  # the lost-final-ACK replay is for the partner's source only
    assert server.cancel_upload() == [] and server.transfer_source is None


def test_cancel_upload_ends_it_with_operation_cancelled_and_keeps_the_old_mission(server):
    send(server, count(3))
    [cancelled] = VEHICLE(server.cancel_upload())
    assert cancelled.type == M.MAV_MISSION_OPERATION_CANCELLED and not server.receiving and same(server.items, OLD)


def test_second_ground_station_may_upload_once_the_vehicle_is_idle(server):
    [done, _] = load(server, C, wire=OTHER_GCS)
    assert done.type == M.MAV_MISSION_ACCEPTED and done.target_system == 254 and same(server.items, C)


# -- the final ACK lost --------------------------------------------------------------------------


def test_lost_final_ack_a_re_sent_last_item_is_acked_again(server):
    load(server, A)
    version = server.version
    [again] = send(server, item(A[2]))
    assert again.type == M.MAV_MISSION_ACCEPTED and same(server.items, A) and server.version == version


def test_lost_final_ack_is_not_replayed_for_another_item_or_another_station(server):
    load(server, A)
    assert send(server, item(B[2])) == []  # same seq, different item: not the upload that completed
    assert send(server, item(A[2]), wire=OTHER_GCS) == []


# -- download ------------------------------------------------------------------------------------


def test_download_count_then_each_item_with_current_flag_and_the_final_ack_needs_no_answer(server):
    load(server, A)
    server.current_seq = 1
    [n] = send(server, M.MAVLink_mission_request_list_message(1, 1, 0))
    assert (n.get_type(), n.count, n.mission_type) == ("MISSION_COUNT", 3, 0)
    got = [send(server, M.MAVLink_mission_request_int_message(1, 1, seq, 0))[0] for seq in (0, 1, 2, 1)]
    assert kinds(got) == ["MISSION_ITEM_INT"] * 4 and [g.current for g in got] == [0, 1, 0, 1]
    assert same([MissionItem.from_message(g) for g in got[:3]], A)
    assert send(server, ack(M.MAV_MISSION_ACCEPTED)) == []


def test_download_seq_out_of_range_is_invalid_sequence(server):
    [refusal] = send(server, M.MAVLink_mission_request_int_message(1, 1, 2, 0))
    assert refusal.type == M.MAV_MISSION_INVALID_SEQUENCE
    s = MissionServer(1, 1)
    [refusal] = send(s, M.MAVLink_mission_request_int_message(1, 1, 0, 0))
    assert refusal.type == M.MAV_MISSION_INVALID_SEQUENCE


def test_download_is_stateless_and_works_during_an_upload(server):
    send(server, count(3))
    [n] = send(server, M.MAVLink_mission_request_list_message(1, 1, 0))
    assert n.count == len(OLD) and server.receiving


# -- clear ---------------------------------------------------------------------------------------


@pytest.mark.parametrize("mission_type", [0, M.MAV_MISSION_TYPE_ALL])
def test_clear_all_clears_and_reports_no_mission(server, mission_type):
    done, current = send(server, M.MAVLink_mission_clear_all_message(1, 1, mission_type))
    assert done.type == M.MAV_MISSION_ACCEPTED and done.mission_type == mission_type
    assert current.get_type() == "MISSION_CURRENT" and current.total == 65535
    assert current.mission_state == M.MISSION_STATE_NO_MISSION and server.items == ()


def test_clear_all_during_an_upload_ends_it(server):
    send(server, count(3))
    send(server, M.MAVLink_mission_clear_all_message(1, 1, 0))
    assert not server.receiving and send(server, item(A[0])) == []


# -- other mission types -------------------------------------------------------------------------


@pytest.mark.parametrize("mission_type", [M.MAV_MISSION_TYPE_FENCE, M.MAV_MISSION_TYPE_RALLY])
@pytest.mark.parametrize(
    "make",
    [
        lambda t: M.MAVLink_mission_count_message(1, 1, 3, t),
        lambda t: M.MAVLink_mission_request_list_message(1, 1, t),
        lambda t: M.MAVLink_mission_request_int_message(1, 1, 0, t),
        lambda t: M.MAVLink_mission_clear_all_message(1, 1, t),
    ],
    ids=["count", "request_list", "request_int", "clear_all"],
)
def test_other_mission_types_are_unsupported_with_their_type_in_the_ack(server, mission_type, make):
    [refusal] = send(server, make(mission_type))
    assert refusal.type == M.MAV_MISSION_UNSUPPORTED and refusal.mission_type == mission_type
    assert same(server.items, OLD) and not server.receiving


def test_other_mission_types_do_not_disturb_a_running_upload(server):
    send(server, count(3))
    [refusal] = send(server, count(2, M.MAV_MISSION_TYPE_FENCE))
    assert refusal.type == M.MAV_MISSION_UNSUPPORTED and server.receiving
    assert [r.seq for r in send(server, item(A[0]))] == [1]


# -- set current --------------------------------------------------------------------------------


def test_set_current_in_range_moves_and_reports(server):
    load(server, A)
    [current] = send(server, M.MAVLink_mission_set_current_message(1, 1, 2))
    assert (current.get_type(), current.seq, current.total) == ("MISSION_CURRENT", 2, 3) and server.current_seq == 2


@pytest.mark.parametrize("seq", [3, 40, 65535])
def test_set_current_out_of_range_keeps_the_item_and_says_why(server, seq):
    load(server, A)
    server.set_current(1)
    current, text = send(server, M.MAVLink_mission_set_current_message(1, 1, seq))
    assert current.get_type() == "MISSION_CURRENT" and current.seq == 1 and server.current_seq == 1
    assert text.get_type() == "STATUSTEXT" and text.severity == M.MAV_SEVERITY_WARNING
    assert str(seq) in text.text and "range" in text.text


def test_set_current_command_results():
    s = MissionServer(1, 1)
    result, [text] = s.set_current_command(0)
    assert result == M.MAV_RESULT_FAILED and text.get_type() == "STATUSTEXT" and "no mission" in text.text
    load(s, A)
    result, [current] = s.set_current_command(2)
    assert result == M.MAV_RESULT_ACCEPTED and current.get_type() == "MISSION_CURRENT" and current.seq == 2
    result, [text] = s.set_current_command(3)
    assert result == M.MAV_RESULT_FAILED and text.severity == M.MAV_SEVERITY_WARNING and s.current_seq == 2
    VEHICLE([text])  # it encodes (50 characters at most)


# -- addressing ---------------------------------------------------------------------------------


def test_messages_for_another_system_or_component_are_ignored(server):
    for msg in (
        M.MAVLink_mission_count_message(99, 1, 3, 0),
        M.MAVLink_mission_count_message(1, 42, 3, 0),
        M.MAVLink_mission_clear_all_message(99, 1, 0),
        M.MAVLink_mission_request_list_message(2, 0, 0),
        M.MAVLink_mission_set_current_message(7, 1, 0),
    ):
        assert send(server, msg) == []
    assert same(server.items, OLD) and not server.receiving
