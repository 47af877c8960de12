"""Our `UploadTransfer` against a model of MAVSDK 4.1's MissionRawServer, in virtual time: how often
an upload fails at a given loss, step timeout and retries, over thousands of uploads in seconds.

    python -m testing.mavsdk_model [--loss 0.3] [--steps 0.45,0.51,0.6,0.75,1.0,1.5] [--retries 5]
        [--read-attempts 3] [--items 10] [--uploads 1000] [--seed 1]

The model is what testing/mavsdk_vehicle.py's MAVSDK was measured to do (2026-12-18, a ground
station of our own on a clean link): its receiver requests item k at once and every 0.5 s after
its last request or any item received, 5 requests in all, then gives up silently (keeping the
partial); an out-of-sequence item restarts that timer and is dropped without a re-request;
MISSION_COUNT is ignored while it receives; the final ACK is sent once. Its download server
answers MISSION_REQUEST_LIST with MISSION_COUNT (ignoring another while one is open), every
MISSION_REQUEST_INT with the item, re-sends its last message every 0.5 s (5 sends) and ends on any
MISSION_ACK. Each datagram is dropped with probability --loss in each direction (seeded), 2 ms of
latency. Every upload starts against an idle vehicle. Failure kinds: `vehicle gave up` (the
receiver's 5 requests of one item went unanswered), `client gave up` (our retries ran out while
the vehicle still waited), `read-back` (the final ACK was lost and every read-back timed out
although the vehicle holds the mission), `verify` (the vehicle gave up at the last item and holds
a partial mission: the read-back says so).
"""

from __future__ import annotations

import argparse
import random
from collections import Counter

from decsmu_base.georef import Georef
from mission_io.client import TransferSettings, UploadTransfer
from mission_io.link import mavlink2
from mission_io.missions import MissionItem, path_to_items
from mission_io.protocol import MissionTimeoutError, MissionVerifyError, _item_message
from testing.wire import Wire

M = mavlink2
TICK_S = 0.5  # MAVSDK 4.1's mission transfer timeout
SENDS = 5
KINDS = ("vehicle gave up", "client gave up", "read-back", "verify")


class MavsdkModel:
    """The vehicle side (sysid 1) for a ground station 255/190; see the module docstring."""

    def __init__(self) -> None:
        self.held: list = []
        self.up: dict | None = None  # the upload being received
        self.down: dict | None = None  # the download being served

    def handle(self, m, now_s: float) -> list:
        kind = m.get_type()
        up, down = self.up, self.down
        if kind == "MISSION_COUNT" and (up is None or up["done"]):
            self.up = {"count": m.count, "next": 0, "items": [], "sent": 1, "at": now_s + TICK_S, "done": False}
            return [M.MAVLink_mission_request_int_message(255, 190, 0, 0)]
        if kind == "MISSION_ITEM_INT" and up is not None and not up["done"]:
            up["at"] = now_s + TICK_S  # any item restarts the timer
            if m.seq != up["next"]:
                return []  # dropped, no re-request
            up["items"].append(MissionItem.from_message(m))
            if len(up["items"]) == up["count"]:
                up["done"], up["ok"], self.held = True, True, up["items"]
                return [M.MAVLink_mission_ack_message(255, 190, M.MAV_MISSION_ACCEPTED, 0)]
            up["next"], up["sent"] = up["next"] + 1, 1
            return [M.MAVLink_mission_request_int_message(255, 190, up["next"], 0)]
        if kind == "MISSION_REQUEST_LIST" and down is None:
            msg = M.MAVLink_mission_count_message(255, 190, len(self.held), 0)
            self.down = {"last": msg, "sent": 1, "at": now_s + TICK_S}
            return [msg]
        if kind == "MISSION_REQUEST_INT" and down is not None and m.seq < len(self.held):
            msg = _item_message(self.held[m.seq], 255, 190)
            down.update(last=msg, sent=1, at=now_s + TICK_S)
            return [msg]
        if kind == "MISSION_ACK":
            self.down = None
        return []

    def poll(self, now_s: float) -> list:
        out = []
        down, up = self.down, self.up
        if down is not None and now_s >= down["at"]:
            if down["sent"] >= SENDS:
                self.down = None
            else:
                down["sent"], down["at"] = down["sent"] + 1, now_s + TICK_S
                out.append(down["last"])
        if up is not None and not up["done"] and now_s >= up["at"]:
            if up["sent"] >= SENDS:
                up["done"], up["ok"] = True, False
                if up["items"]:
                    self.held = up["items"]  # MAVSDK keeps the partial mission
            else:
                up["sent"], up["at"] = up["sent"] + 1, now_s + TICK_S
                out.append(M.MAVLink_mission_request_int_message(255, 190, up["next"], 0))
        return out


def upload_once(items, settings: TransferSettings, rng: random.Random, loss: float, latency_s=0.002, dt_s=0.01):
    """One upload against an idle model vehicle -> (kind: "ok" or one of KINDS, virtual seconds)."""
    to_vehicle, to_ground = Wire(255, 190, 1, 1), Wire(1, 1, 255, 190)
    vehicle, transfer = MavsdkModel(), UploadTransfer(items, settings)
    in_flight: list = []  # (arrival s, to the vehicle?, message)
    now = 0.0

    def send(msgs, to_the_vehicle):
        for m in (to_vehicle if to_the_vehicle else to_ground)(msgs):
            if rng.random() >= loss:
                in_flight.append((now + latency_s, to_the_vehicle, m))

    send(transfer.start(now), True)
    while not transfer.done and now < 300.0:
        now = round(now + dt_s, 6)
        arrived = [f for f in in_flight if f[0] <= now]
        in_flight[:] = [f for f in in_flight if f[0] > now]
        for _, to_the_vehicle, m in arrived:
            if to_the_vehicle:
                send(vehicle.handle(m, now), False)
            else:
                send(transfer.handle(m, now), True)
        send(vehicle.poll(now), False)
        send(transfer.poll(now), True)
    if transfer.error is None:
        assert vehicle.up is not None and vehicle.up.get("ok"), "the client said OK, the vehicle does not hold it"
        return "ok", now
    if isinstance(transfer.error, MissionVerifyError):
        return "verify", now
    if isinstance(transfer.error, MissionTimeoutError) and transfer.read_attempts:  # read-backs timed out too
        return "read-back", now
    gave_up = vehicle.up is not None and vehicle.up["done"] and not vehicle.up.get("ok")
    return ("vehicle gave up" if gave_up else "client gave up"), now


def main(argv=None) -> None:
    p = argparse.ArgumentParser(prog="python -m testing.mavsdk_model", description=__doc__.splitlines()[0])
    p.add_argument("--loss", type=float, default=0.3, help="drop probability each way (default 0.3)")
    p.add_argument("--steps", default="0.45,0.51,0.6,0.75,1.0,1.5", help="upload step timeouts, s")
    p.add_argument("--retries", type=int, default=5, help="client retries per step (default 5, the spec's max)")
    p.add_argument("--read-attempts", type=int, default=3, help="read-backs after a lost final ACK (default 3)")
    p.add_argument("--items", type=int, default=10, help="items per mission (default 10)")
    p.add_argument("--uploads", type=int, default=1000, help="uploads per step (default 1000)")
    p.add_argument("--seed", type=int, default=1)
    a = p.parse_args(argv)
    items = path_to_items([(10 + i, 10 + i % 3) for i in range(a.items)], Georef(21.8, -158.3, 800.0, 120.0))
    print(
        f"{a.uploads} uploads of {a.items} items per row, {a.loss:.0%} loss each way, {a.retries} retries, "
        f"{a.read_attempts} read-back attempts\n"
    )
    print("| step s | failed | " + " | ".join(KINDS) + " | median s | p95 s |")
    print("|---" * (len(KINDS) + 4) + "|")
    for step in (float(s) for s in a.steps.split(",")):
        settings = TransferSettings(
            255, 190, 1, 1, item_timeout_s=step, retries=a.retries, read_attempts=a.read_attempts
        )
        rng = random.Random(a.seed)
        kinds, times = Counter(), []
        for _ in range(a.uploads):
            kind, t = upload_once(items, settings, rng, a.loss)
            kinds[kind] += 1
            times.append(t)
        times.sort()
        failed = a.uploads - kinds["ok"]
        print(
            f"| {step:g} | {100 * failed / a.uploads:.1f} % | "
            + " | ".join(f"{100 * kinds[k] / a.uploads:.1f} %" for k in KINDS)
            + f" | {times[len(times) // 2]:.1f} | {times[int(0.95 * len(times))]:.1f} |"
        )


if __name__ == "__main__":
    main()
