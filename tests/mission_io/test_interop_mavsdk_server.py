"""Our MissionClient against a vehicle we did not write: MAVSDK 4.1's MissionRawServer."""

import threading
import time

import pytest

mavsdk = pytest.importorskip("mavsdk")
from mavsdk import ComponentType, Configuration, Mavsdk  # noqa: E402
from mavsdk.plugins.mission_raw_server.mission_raw_server import MissionRawServer  # noqa: E402

from decsmu_base.georef import Georef  # noqa: E402
from mission_io.client import MissionClient  # noqa: E402
from mission_io.link import Link  # noqa: E402
from mission_io.missions import path_to_items  # noqa: E402
from testing.mavsdk_vehicle import listen_udpin  # noqa: E402

OAHU = Georef(21.829324, -158.366117, 800.0, 120.0)
PATH = [(10, 10), (11, 11), (12, 12), (13, 12), (14, 12), (15, 11), (16, 10)]


def test_our_client_uploads_exactly_our_items_to_mavsdk_mission_raw_server():
    vehicle = Mavsdk(Configuration.create_with_component_type(ComponentType.AUTOPILOT))
    try:
        port = listen_udpin(vehicle, "127.0.0.1")  # a port this socket alone holds (MAVSDK binds with SO_REUSEADDR)
        server = MissionRawServer(vehicle.server_component())
        received = []
        arrived = threading.Event()

        def on_mission(result, plan, _user_data):
            received.append((result, plan.mission_items))
            arrived.set()

        server.subscribe_incoming_mission(on_mission)
        with Link(f"udpout:127.0.0.1:{port}") as link:
            heartbeat = link.wait_heartbeat(timeout_s=10.0)
            assert heartbeat is not None
            client = MissionClient(link, heartbeat.get_srcSystem(), heartbeat.get_srcComponent())
            items = path_to_items(PATH, OAHU)
            started = time.monotonic()
            client.upload(items)  # verify=True: downloads them back from MAVSDK and compares
            assert time.monotonic() - started < 5.0
        assert arrived.wait(5.0)
        [(result, got)] = received
        assert result.name == "SUCCESS"
        assert [(g.seq, g.frame, g.command, g.autocontinue, g.x, g.y, g.z, g.mission_type) for g in got] == [
            (i.seq, i.frame, i.command, i.autocontinue, i.x, i.y, i.z, i.mission_type) for i in items
        ]
    finally:
        vehicle.destroy()
