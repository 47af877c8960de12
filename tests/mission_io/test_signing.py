"""MAVLink 2 signing (mission_io.signing) on real Links and against pymavlink's own mavutil peer."""

from __future__ import annotations

import json
import os
import stat

import pytest
from pymavlink import mavutil

from mission_io.link import Link
from mission_io.link import mavlink2 as M
from mission_io.signing import (
    NEW_STREAM_WINDOW_TICKS,
    Signing,
    SigningError,
    key_from_passphrase,
    load_key,
    timestamp_now,
    write_key,
)

KEY = bytes(range(1, 33))
OTHER = bytes(range(2, 34))


def heartbeat() -> M.MAVLink_message:
    return M.MAVLink_heartbeat_message(M.MAV_TYPE_FIXED_WING, M.MAV_AUTOPILOT_GENERIC, 0, 0, M.MAV_STATE_ACTIVE, 3)


def signed_frame(key: bytes, timestamp: int | None = None, sysid: int = 1, link_id: int = 0) -> bytes:
    """A heartbeat signed by pymavlink itself, at `timestamp` (default: now)."""
    codec = M.MAVLink(None, srcSystem=sysid, srcComponent=1)
    codec.signing.secret_key, codec.signing.sign_outgoing, codec.signing.link_id = key, True, link_id
    codec.signing.timestamp = timestamp_now() if timestamp is None else timestamp
    return bytes(heartbeat().pack(codec))


@pytest.fixture
def pair():
    """A listening Link with signing on, and a plain UDP socket to send it raw frames."""
    import socket

    signing = Signing(KEY)
    link = Link("udpin:127.0.0.1:0", signing=signing)
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sock.bind(("127.0.0.1", 0))
    yield link, signing, lambda raw: sock.sendto(raw, link.local_address)
    link.close()
    sock.close()


def received(link: Link, timeout_s: float = 0.2) -> list:
    return link.recv(timeout_s)


# --- key files ---------------------------------------------------------------------------------


def test_a_written_key_is_private_and_reads_back(tmp_path):
    path = tmp_path / "fleet.key"
    key = write_key(path)
    assert stat.S_IMODE(path.stat().st_mode) == 0o600
    assert load_key(path) == key and len(key) == 32
    assert key.hex() in path.read_text() and path.read_text().startswith("#")
    with pytest.raises(SigningError, match="exists"):
        write_key(path)


@pytest.mark.parametrize(
    "content, mode, message",
    [
        ("00" * 32 + "\n", 0o600, "all zeros"),
        ("abc\n", 0o600, "64 hex digits"),
        ("zz" * 32 + "\n", 0o600, "64 hex digits"),
        ("11" * 32 + "\n", 0o644, "can be read by others"),
    ],
)
def test_bad_key_files_say_what_is_wrong_in_one_line(tmp_path, content, mode, message):
    path = tmp_path / "k"
    path.write_text(content)
    os.chmod(path, mode)
    with pytest.raises(SigningError, match=message) as info:
        load_key(path)
    assert "\n" not in str(info.value)
    assert content.strip() not in str(info.value) or len(content.strip()) < 10  # the key is never echoed


def test_missing_binary_and_directory_keys(tmp_path):
    with pytest.raises(SigningError, match="cannot read"):
        load_key(tmp_path / "absent")
    with pytest.raises(SigningError, match="is a directory"):
        load_key(tmp_path)
    path = tmp_path / "bin"
    path.write_bytes(b"\xff\xfe" * 40)
    os.chmod(path, 0o600)
    with pytest.raises(SigningError, match="not text"):
        load_key(path)


def test_the_passphrase_key_is_mavproxys():
    # MAVProxy's "signing setup PASSPHRASE" uses hashlib.sha256(passphrase).digest()
    import hashlib

    assert key_from_passphrase("correct horse") == hashlib.sha256(b"correct horse").digest()


def test_the_key_is_not_in_repr():
    assert KEY.hex() not in repr(Signing(KEY)) and str(list(KEY)) not in repr(Signing(KEY))


# --- frames ------------------------------------------------------------------------------------


def test_signed_links_talk_and_everything_sent_is_signed():
    signing = Signing(KEY)
    with Link("udpin:127.0.0.1:0", signing=Signing(KEY)) as vehicle_side:
        port = vehicle_side.local_address[1]
        sent = []
        with Link(f"udpout:127.0.0.1:{port}", signing=signing, on_send=lambda m, raw: sent.append(raw)) as gcs:
            for _ in range(3):
                gcs.send_heartbeat()
            got = vehicle_side.recv(0.5)
            while len(got) < 3:
                more = vehicle_side.recv(0.5)
                assert more, got
                got += more
    assert [m.get_type() for m in got] == ["HEARTBEAT"] * 3
    assert all(raw[0] == 0xFD and raw[2] & 0x01 and len(raw) == 12 + raw[1] + 13 for raw in sent)
    stamps = [int.from_bytes(raw[-12:-6], "little") for raw in sent]
    assert stamps == sorted(set(stamps)) and abs(stamps[0] - timestamp_now()) < 100_000  # within a second


def test_unsigned_wrongly_signed_and_replayed_frames_are_dropped_and_counted(pair):
    link, signing, send = pair
    good = signed_frame(KEY)
    send(good)
    assert [m.get_type() for m in received(link)] == ["HEARTBEAT"]
    plain = M.MAVLink(None, srcSystem=2, srcComponent=1)
    send(bytes(heartbeat().pack(plain)))  # unsigned MAVLink 2
    send(bytes(heartbeat().pack(plain, force_mavlink1=True)))  # MAVLink 1 cannot be signed
    send(signed_frame(OTHER, sysid=3))  # another key
    send(good)  # the same frame again: a replay
    tampered = bytearray(signed_frame(KEY))
    tampered[-7] ^= 1  # the timestamp changed after signing
    send(bytes(tampered))
    assert received(link) == []
    assert dict(link.rejected) == {"unsigned": 2, "bad signature": 2, "replayed": 1}
    assert signing.rejected == {"unsigned": 2, "bad signature": 2, "replayed": 1} and signing.accepted == 1
    assert link.sysids == [1]  # refused frames make no peer


def test_a_forged_frame_cannot_push_a_stream_ahead_and_lock_its_sender_out(pair):
    # pymavlink 2.4 moves a stream's timestamp before it checks the signature: a frame with a bad
    # signature and a far-future timestamp would then make every genuine frame look replayed.
    link, _, send = pair
    now = timestamp_now()
    send(signed_frame(KEY, now))
    forged = bytearray(signed_frame(OTHER, now + 10**9))
    send(bytes(forged))
    send(signed_frame(KEY, now + 10))
    got = received(link) + received(link, 0.1)
    assert len(got) == 2 and link.rejected["bad signature"] == 1


def test_a_new_stream_more_than_a_minute_old_is_refused(pair):
    link, _, send = pair
    send(signed_frame(KEY, timestamp_now() - NEW_STREAM_WINDOW_TICKS - 100_000, sysid=9))
    assert received(link) == [] and link.rejected["replayed"] == 1
    send(signed_frame(KEY, timestamp_now() - NEW_STREAM_WINDOW_TICKS // 2, sysid=9))
    assert len(received(link)) == 1


def test_replay_protection_survives_a_restart(tmp_path):
    state = tmp_path / "k.state"
    first = Signing(KEY, state_path=state)
    recorded = [signed_frame(KEY, timestamp_now() + i) for i in range(3)]
    codec = M.MAVLink(None)
    for raw in recorded:
        assert first.check(codec.decode(bytearray(raw))) is None
    sent_before = first.next_timestamp()
    first.save()
    assert stat.S_IMODE(state.stat().st_mode) == 0o600
    assert KEY.hex() not in state.read_text() and json.loads(state.read_text())["timestamp"] >= sent_before

    again = Signing(KEY, state_path=state)  # the process restarted: within the minute a replay would pass
    assert again.next_timestamp() > sent_before
    assert [again.check(codec.decode(bytearray(raw))) for raw in recorded] == ["replayed"] * 3
    fresh = signed_frame(KEY, timestamp_now() + 1000)
    assert again.check(codec.decode(bytearray(fresh))) is None


def test_a_damaged_state_file_is_not_fatal(tmp_path):
    state = tmp_path / "k.state"
    state.write_text("{not json")
    signing = Signing(KEY, state_path=state)
    assert signing.warnings and "unreadable" in signing.warnings[0]
    assert abs(signing.next_timestamp() - timestamp_now()) < 100_000


@pytest.mark.parametrize("same_key", [True, False])
def test_a_pymavlink_peer_with_the_key_talks_and_one_without_is_refused(same_key, monkeypatch):
    """pymavlink's mavutil (not our code on the other side) signing with setup_signing."""
    monkeypatch.setenv("MAVLINK20", "1")  # mavutil speaks MAVLink 1 unless told; v1 cannot sign
    monkeypatch.setattr(mavutil, "mavlink", mavutil.mavlink)  # put back what set_dialect swaps
    monkeypatch.setattr(mavutil, "current_dialect", mavutil.current_dialect)
    with Link("udpin:127.0.0.1:0", signing=Signing(KEY)) as link:
        port = link.local_address[1]
        peer = mavutil.mavlink_connection(f"udpout:127.0.0.1:{port}", source_system=7, dialect="common")
        try:
            if same_key:
                peer.setup_signing(KEY, sign_outgoing=True)
            peer.mav.heartbeat_send(M.MAV_TYPE_FIXED_WING, M.MAV_AUTOPILOT_GENERIC, 0, 0, M.MAV_STATE_ACTIVE)
            got = link.recv(0.5)
            if not same_key:
                assert got == [] and link.rejected["unsigned"] == 1
                return
            assert [m.get_type() for m in got] == ["HEARTBEAT"] and got[0].get_srcSystem() == 7
            link.send_heartbeat()  # and it accepts ours: mavutil checks our signature with its key
            reply = peer.recv_match(type="HEARTBEAT", blocking=True, timeout=2)
            assert reply is not None and reply.get_srcSystem() == 255
            assert peer.mav.signing.goodsig_count >= 1 and peer.mav.signing.badsig_count == 0
        finally:
            peer.close()
