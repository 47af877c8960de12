"""Lossy links end to end: `mission_io.proxy.LossyProxy` between our ground side and two vehicle kinds.

Part 1: our `MissionClient` against the MAVSDK 4.1 test vehicle (testing/mavsdk_vehicle.py)
and sim_vehicle, directly and through the proxy at 10 % and 30 % loss each way; after every
upload the mission is downloaded (directly, no loss) and classified. Part 2: `planner serve`
through one proxy per vehicle at 30 % loss, both vehicle kinds; after the run each vehicle must
hold exactly the last mission the log says was uploaded.

Timeouts against MAVSDK 4.1 (measured, see the vehicle's docstring): its MissionRawServer
re-requests every 0.5 s and gives up after 5; a ground station that re-sends an item sooner than
that restarts its timer and starves its re-requests, so uploads here use 0.6 s per step. Serving
a download it counts its own 0.5 s ticks as retries and stops answering 2.5 s after its last
send, so read-backs use 0.2 s per step.

Fixed seeds everywhere (the proxy's losses; the missions); the numbers vary only with timing.
The slow runs start together in the background (the `lossy_runs` fixture); `pytest -s` prints
what each measured.
"""

import random
import threading
import time
from collections import Counter, defaultdict
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import pytest

pytest.importorskip("mavsdk")

from decsmu_base.headings import heading_to_compass_deg  # noqa: E402
from mission_io.client import MissionClient  # noqa: E402
from mission_io.link import Link, mavlink2  # noqa: E402
from mission_io.logs import iter_log  # noqa: E402
from mission_io.missions import path_to_mission, same_mission  # noqa: E402
from mission_io.protocol import MissionProtocolError  # noqa: E402
from mission_io.proxy import Impairment, LossyProxy  # noqa: E402
from planner.config import PlannerConfig  # noqa: E402
from planner.core.maps import load_map  # noqa: E402
from planner.errors import PlannerError  # noqa: E402
from planner.serve.daemon import resolve_speedup, serve  # noqa: E402
from sim_vehicle.launch import spawn_vehicle  # noqa: E402
from testing.mavsdk_vehicle import spawn_mavsdk_vehicle  # noqa: E402

MAPS = Path(__file__).resolve().parents[2] / "maps"
CIRCLE = load_map(MAPS / "circle.yaml")
GEOREF = CIRCLE.georef
# per-step timeout of our uploads: > MAVSDK's 0.5 s re-request period; sim_vehicle re-requests at
# whatever it is started with, so it gets a short one (and runs its own timer at it)
UPLOAD_STEP_S = {"mavsdk": 0.6, "sim_vehicle": 0.15}
READ_STEP_S = 0.2  # many tries inside MAVSDK's 2.5 s download window
MAVSDK_TRANSFER_TIMEOUT_S = 2.5
SERVE_WALL_LIMIT_S = 120.0
# serve runs: at 30 % loss an upload to MAVSDK takes ~5-10 s (a lost final ACK ~20 s: see the
# report in _serve_through_proxies), and a stage waits for it; sim_vehicle's take ~1 s
STAGES = {"sim_vehicle": 6, "mavsdk": 3}


same = same_mission  # as mission_io compares a read-back


def start_vehicle(kind, *, sysid, cell=(50, 50), heading_deg=90.0, speedup=1.0, extra=()):
    lat, lon = GEOREF.cell_to_latlon(*cell)
    if kind == "mavsdk":
        return spawn_mavsdk_vehicle(
            sysid=sysid,
            lat_deg=lat,
            lon_deg=lon,
            heading_deg=heading_deg,
            speedup=speedup,
            extra_args=["--acceptance-radius-m", "70", *extra],
        )
    vehicle = spawn_vehicle(
        sysid=sysid,
        lat_deg=lat,
        lon_deg=lon,
        heading_deg=heading_deg,
        speedup=speedup,
        extra_args=[
            "--mission-item-timeout-s",
            repr(UPLOAD_STEP_S["sim_vehicle"]),
            "--max-turn-rate-deg-s",
            "45",
            "--acceptance-radius-m",
            "70",
            *extra,
        ],
    )
    return vehicle


def read_back(url, sysid, attempts=4):
    """The mission a vehicle holds, downloaded on a link of our own (no loss); None if it never answers."""
    with Link(url, source_system=254) as link:
        reader = MissionClient(link, sysid, item_timeout_s=READ_STEP_S, retries=8)
        for _ in range(attempts):
            try:
                return reader.download()
            except MissionProtocolError:
                time.sleep(0.2)
    return None


@pytest.fixture(scope="module")
def lossy_runs(tmp_path_factory):
    """The slow runs of this file, started together in the background at the first test that
    asks: the client campaigns (part 1) and both serve runs (part 2). They mostly wait on
    protocol timers, so together they take the time of the slowest, ~1 minute; each test then
    waits for its own results. Every run has its own vehicles, proxies, ports and seeds."""
    pool = ThreadPoolExecutor(len(CAMPAIGNS) + 2)
    tmp_path = tmp_path_factory.mktemp("lossy")
    runs = {
        "serve": {kind: pool.submit(_serve_through_proxies, kind, tmp_path) for kind in ("mavsdk", "sim_vehicle")},
        "campaigns": [(c, pool.submit(_campaign, *c)) for c in CAMPAIGNS],
    }
    yield runs
    pool.shutdown(wait=True)


# --- part 1: the client against each vehicle kind ---------------------------------------------


def test_the_mavsdk_vehicle_flies_its_mission_reports_progress_and_orbits_the_end():
    vehicle = start_vehicle("mavsdk", sysid=4, cell=(30, 30), speedup=40.0, extra=["--wait-for-gcs"])
    try:
        with Link(vehicle.url) as link:
            heartbeat = link.wait_heartbeat(4, timeout_s=10)
            assert heartbeat.get_srcComponent() == 1 and heartbeat.type == mavlink2.MAV_TYPE_FIXED_WING
            cells = [(31, 30), (32, 30), (33, 31), (34, 32), (35, 32)]
            items = path_to_mission(cells, GEOREF)  # 5 waypoints and NAV_LOITER_UNLIM at the last
            client = MissionClient(link, 4, item_timeout_s=UPLOAD_STEP_S["mavsdk"])
            client.upload(items)  # verify: read back and compared
            reached, positions = [], []
            deadline = time.monotonic() + 8
            while time.monotonic() < deadline and (len(reached) < 5 or len(positions) < 40):
                for msg in link.recv(0.1):
                    if msg.get_type() == "MISSION_ITEM_REACHED":
                        reached.append(msg.seq)
                    elif msg.get_type() == "GLOBAL_POSITION_INT" and len(reached) >= 5:
                        positions.append(GEOREF.latlon_to_cell_frac(msg.lat / 1e7, msg.lon / 1e7))
            assert reached == [0, 1, 2, 3, 4]  # the loiter never completes
            # orbiting the last waypoint (centre 35.5, 32.5), never flying away
            assert all(abs(c - 35.5) < 0.6 and abs(r - 32.5) < 0.6 for c, r in positions), positions[-5:]
            # MISSION_SET_CURRENT moves it back
            link.send(mavlink2.MAVLink_mission_set_current_message(4, 1, 1))
            current = link.wait_for(lambda m: m.get_type() == "MISSION_CURRENT", 2.0)
            assert current is not None and current.seq == 1
            again = link.wait_for(lambda m: m.get_type() == "MISSION_ITEM_REACHED", 5.0)
            assert again is not None and again.seq == 1
    finally:
        summary = vehicle.stop()
    assert "1 success" in summary, summary


def test_a_failed_upload_leaves_the_old_mission_flying_on_the_mavsdk_vehicle():
    from mission_io.protocol import _item_message

    vehicle = start_vehicle("mavsdk", sysid=5, cell=(30, 30), speedup=20.0, extra=["--wait-for-gcs"])
    try:
        with Link(vehicle.url) as link:
            link.wait_heartbeat(5, timeout_s=10)
            old = path_to_mission([(31, 30), (32, 30), (33, 30), (34, 30), (35, 30), (36, 30)], GEOREF)
            MissionClient(link, 5, item_timeout_s=UPLOAD_STEP_S["mavsdk"]).upload(old)
            # a new upload that stops after two items: MAVSDK times out after 2.5 s (no cancel ACK)
            new = path_to_mission([(10, 60), (11, 60), (12, 60), (13, 60)], GEOREF)
            link.send(mavlink2.MAVLink_mission_count_message(5, 1, len(new), 0))
            answered = set()
            reached, positions = [], []
            deadline = time.monotonic() + MAVSDK_TRANSFER_TIMEOUT_S + 2.0
            while time.monotonic() < deadline:
                for msg in link.recv(0.05):
                    kind = msg.get_type()
                    if kind == "MISSION_REQUEST_INT" and msg.seq < 2 and msg.seq not in answered:
                        answered.add(msg.seq)
                        link.send(_item_message(new[msg.seq], 5, 1))
                    elif kind == "MISSION_ITEM_REACHED":
                        reached.append(msg.seq)
                    elif kind == "GLOBAL_POSITION_INT":
                        positions.append(GEOREF.latlon_to_cell_frac(msg.lat / 1e7, msg.lon / 1e7))
        held = read_back(vehicle.url, 5)
    finally:
        summary = vehicle.stop()
    assert "1 timeout" in summary and "1 success" in summary, summary
    # MAVSDK 4.1 itself now holds the two items it got (a partial mission) ...
    assert held is not None and same(held, new[:2])
    # ... but the vehicle flew on along the old mission (row 30, eastward), not toward row 60
    col, row = positions[-1]
    assert 30 <= row < 31.5 and col > 33, positions[-1]
    assert max(r for _, r in positions) < 32


def _campaign(kind, loss, n_uploads, seed):
    """Upload n missions through a proxy; after each, download directly and classify what is held."""
    vehicle = start_vehicle(kind, sysid=2)
    rng = random.Random(seed)
    outcomes = Counter()
    held_kinds = Counter()
    errors = []
    started = time.monotonic()
    try:
        with LossyProxy(("127.0.0.1", vehicle.port), impairment=Impairment(drop=loss), seed=seed) as proxy:
            with Link(proxy.url) as link:
                assert link.wait_heartbeat(2, timeout_s=10) is not None
                client = MissionClient(
                    link,
                    2,
                    item_timeout_s=UPLOAD_STEP_S[kind],
                    retries=5,
                    vehicle_timeout_s=MAVSDK_TRANSFER_TIMEOUT_S + 0.5,
                )
                last_held = []
                for _ in range(n_uploads):
                    c0, r0 = rng.randrange(20, 60), rng.randrange(20, 60)
                    items = path_to_mission([(c0 + i, r0 + i % 3) for i in range(rng.randrange(5, 9))], GEOREF)
                    try:
                        client.upload(items, verify=False)
                        ok = True
                    except MissionProtocolError as exc:
                        ok = False
                        errors.append(f"{type(exc).__name__}: {exc}")
                    outcomes["ok" if ok else "failed"] += 1
                    if not ok:  # let the vehicle's own transfer end before we look (MAVSDK sends no cancel)
                        time.sleep(max(0.0, client.ready_at_s - time.monotonic()))
                    held = read_back(f"udpout:127.0.0.1:{vehicle.port}", 2)
                    if held is None:
                        what = "unreadable"
                    elif same(held, items):
                        what = "new"
                    elif same(held, last_held):
                        what = "old"
                    elif len(held) < len(items) and same(held, items[: len(held)]):
                        what = "partial of new"
                    else:
                        what = "spliced"
                    held_kinds[what] += 1
                    if ok:
                        assert what == "new", f"the client said OK but the vehicle holds {what}"
                    if held is not None:
                        last_held = held
            stats = proxy.snapshot()
    finally:
        vehicle.stop()
    wall_s = time.monotonic() - started
    print(
        f"\n{kind} at {loss:.0%} loss: {outcomes['ok']}/{n_uploads} uploads ok, {outcomes['failed']} failed; "
        f"held after each: {dict(held_kinds)}; proxy up {stats.up.dropped}/{stats.up.received} dropped, "
        f"down {stats.down.dropped}/{stats.down.received}; {wall_s:.1f} s\n  " + "\n  ".join(errors)
    )
    return outcomes, held_kinds, errors


CAMPAIGNS = [("mavsdk", 0.1, 3, 2), ("mavsdk", 0.3, 3, 3), ("sim_vehicle", 0.3, 3, 3)]  # kind, loss, uploads, seed


def test_uploads_through_a_lossy_link_never_splice(lossy_runs):
    results = [(c, future.result()) for c, future in lossy_runs["campaigns"]]
    for (kind, loss, n_uploads, _), (outcomes, held, errors) in results:
        where = f"{kind} at {loss:.0%}: "
        assert held["spliced"] == 0 and held["unreadable"] == 0, where + str((dict(held), errors))
        if kind == "sim_vehicle":  # sim_vehicle keeps the old mission whole on a failed upload
            assert held["partial of new"] == 0, where + str(dict(held))
        # How often uploads fail is printed (pytest -s) and measured at scale by benchmarks/links.py.
        # sim_vehicle at 30 %: both sides re-request every 0.15 s, so an upload should not fail.
        # MAVSDK at 10 %: at most one failure. MAVSDK at 30 %: its receiver (5 requests 0.5 s apart per
        # item, then it gives up silently and keeps the partial; a re-sent earlier item only restarts
        # its timer) gives up on ~5 % of 10-item uploads whatever a conformant client does (3 of 60
        # measured at 0.6 s steps, 2026-12-18), so only the absence of splices is asserted there.
        if kind == "sim_vehicle":
            assert outcomes["ok"] == n_uploads, where + str(errors)
        elif loss <= 0.1:
            assert outcomes["ok"] >= n_uploads - 1, where + str(errors)


# --- part 2: planner serve through one proxy per vehicle -------------------------------------


def read_log(path):
    log = iter_log(path)
    messages = list(log)
    assert log.complete, log.damage
    return messages


def last_uploaded_missions(messages):
    """Per sysid: the items of the last plan whose upload the log says succeeded."""
    plans, last_ok = defaultdict(list), {}
    for m in messages:
        if m.topic == "/planner/plan":
            plans[m.data["sysid"]].append(m.data["cells"])
        elif m.topic == "/planner/upload" and m.data["ok"]:
            last_ok[m.data["sysid"]] = path_to_mission([tuple(c) for c in plans[m.data["sysid"]][-1]], GEOREF)
    return last_ok


def sent_uploads(messages):
    """Per target sysid, the items our client sent after each MISSION_COUNT: {seq: (x, y, command)}."""
    uploads = defaultdict(list)
    for m in messages:
        if not isinstance(m.data, dict) or m.data.get("_direction") != "tx":
            continue
        name = m.topic.rsplit("/", 1)[-1]
        if name == "MISSION_COUNT":
            uploads[m.data["target_system"]].append((m.data["count"], {}))
        elif name == "MISSION_ITEM_INT" and uploads[m.data["target_system"]]:
            count, items = uploads[m.data["target_system"]][-1]
            items.setdefault(m.data["seq"], set()).add((m.data["x"], m.data["y"], m.data["command"]))
    return uploads


def _serve_through_proxies(kind, tmp_path, *, loss=0.3, stages=None, n=2, seed=11):
    stages = stages or STAGES[kind]
    # upload the next stage as soon as the last one is in: at 30 % loss an upload takes seconds
    cfg = PlannerConfig(
        stages=stages, n_uavs=n, seed=seed, upload_item_timeout_s=UPLOAD_STEP_S[kind], upload_lead_waypoints=7
    )
    speedup = resolve_speedup(cfg, GEOREF.cell_size_m)
    rate_hz = cfg.positions_per_cell * cfg.airspeed_m_s / GEOREF.cell_size_m
    vehicles, proxies = [], []
    try:
        for i, start in enumerate(CIRCLE.default_starts(n)):
            common = ["--position-rate-hz", repr(rate_hz), "--wait-for-gcs", "--exit-with-parent"]
            if kind == "sim_vehicle":
                common += ["--attitude-rate-hz", "0", "--sim-rate-hz", repr(cfg.sim_rate_hz)]
            vehicles.append(
                start_vehicle(
                    kind,
                    sysid=i + 1,
                    cell=(start.col, start.row),
                    heading_deg=heading_to_compass_deg(start.heading),
                    speedup=speedup,
                    extra=common,
                )
            )
            proxies.append(
                LossyProxy(("127.0.0.1", vehicles[-1].port), impairment=Impairment(drop=loss), seed=seed + i).start()
            )
        log_path = tmp_path / f"{kind}.mcap"
        started = time.monotonic()
        # A run that never ends (a stage whose end is never reported) must not hang the suite: cut
        # the links, and serve stops with "every vehicle is lost". Seen with the MAVSDK vehicle in
        # about one run of three before 9d06d9a (a last stage whose end report is lost ends after
        # the stall time), in two ways, both because MAVSDK never repeats a progress report
        # (no periodic MISSION_CURRENT; the loiter at the end never completes):
        # (a) the final ACK of the last stage's upload is lost; the vehicle flies the whole stage
        #     (0.4 s of wall time here) and reports it while the client still reads the mission
        #     back; the scheduler drops reports while an upload is pending;
        # (b) the MISSION_ITEM_REACHED + MISSION_CURRENT pair of the last stage's last waypoint is
        #     lost (9 % at 30 % each way).
        watchdog = threading.Timer(SERVE_WALL_LIMIT_S, lambda: [p.stop() for p in proxies])
        watchdog.start()
        try:
            result = serve(CIRCLE, cfg, log_path=log_path, vehicle_urls=[p.url for p in proxies])
        except PlannerError as exc:
            raise AssertionError(f"{kind}: serve did not finish within {SERVE_WALL_LIMIT_S:.0f} s: {exc}") from exc
        finally:
            watchdog.cancel()
        wall_s = time.monotonic() - started
        stats = [p.snapshot() for p in proxies]
        for p in proxies:
            p.stop()
        time.sleep(MAVSDK_TRANSFER_TIMEOUT_S + 0.3)  # a transfer cut at shutdown ends on the vehicle's side
        held = {v.sysid: read_back(f"udpout:127.0.0.1:{v.port}", v.sysid) for v in vehicles}
        alive = [v.alive() for v in vehicles]
    finally:
        for p in proxies:
            p.stop()
        summaries = [v.stop() for v in vehicles]
    print("\n".join(line for text in summaries for line in text.splitlines()[-1:]))
    print(
        f"\nserve, {kind} x{n}, {loss:.0%} loss each way, {stages} stages: {result.uploads} uploads, "
        f"{result.upload_failures} failed, {result.upload_retries} retries, coverage {result.coverage:.3f}, "
        f"gaps median {sorted(result.gaps_s)[len(result.gaps_s) // 2] if result.gaps_s else 0:.1f} s max "
        f"{max(result.gaps_s, default=0):.1f} s (simulated), {wall_s:.1f} s wall; proxy drops "
        + ", ".join(f"{s.up.dropped}/{s.up.received} up {s.down.dropped}/{s.down.received} down" for s in stats)
    )
    return result, read_log(log_path), held, alive, stats


def test_serve_through_lossy_proxies_leaves_each_vehicle_holding_its_last_mission(lossy_runs):
    outcomes = {kind: future.result() for kind, future in lossy_runs["serve"].items()}
    for kind, (result, messages, held, alive, stats) in outcomes.items():
        where = f"{kind}: "
        assert all(alive), where + "a vehicle died"  # not ours: left flying (loitering at its last mission's end)
        assert all(s.up.dropped > 0 and s.down.dropped > 0 for s in stats), where + "the links were not lossy"
        assert not result.interrupted and len(result.coverage_per_stage) == STAGES[kind], where + str(result.to_json())
        assert result.vehicles_lost == 0, where + "a vehicle was declared lost"
        # every vehicle-stage was uploaded in the end (failed attempts are re-planned and retried)
        assert result.uploads >= 2 * STAGES[kind], where + f"{result.uploads} uploads"

        # Nothing we sent is a splice: within one MISSION_COUNT every seq carried one item only.
        for sysid, uploads in sent_uploads(messages).items():
            for count, items in uploads:
                assert all(len(v) == 1 for v in items.values()), where + f"sysid {sysid}: two items for one seq"
                assert set(items) <= set(range(count)), where + f"sysid {sysid}: an item beyond the count"

        # After the run each vehicle holds exactly the last mission the log says was uploaded.
        expected = last_uploaded_missions(messages)
        assert set(expected) == set(held), where + f"{sorted(expected)} uploaded to, {sorted(held)} read"
        for sysid, items in expected.items():
            assert held[sysid] is not None, where + f"sysid {sysid} did not answer the read-back"
            assert same(held[sysid], items), (
                where + f"sysid {sysid} holds {len(held[sysid])} items, not the {len(items)} of its last upload"
            )

    # Uploads to sim_vehicle almost always complete at their first attempt: its re-requests and
    # ours, 0.15 s apart, give ~12 tries per item before either side gives up, but a round trip is
    # lost half the time at 30 % each way, and the start (MISSION_COUNT, 6 tries) and the final ACK
    # have fewer: CI saw 1 failed of 12 once in ~20 runs. Two would be a regression. Against MAVSDK
    # 4.1 even that cannot hold at 30 % loss (its receiver gives up after 5 re-requests 0.5 s apart
    # and keeps the partial mission): there only the re-upload, checked above, is asserted.
    assert outcomes["sim_vehicle"][0].upload_failures <= 1


def test_replay_of_serve_through_lossy_proxies_agrees_stage_by_stage(lossy_runs):
    """30 % loss each way, sim_vehicle and MAVSDK vehicles: replay's per-stage coverage and counters are serve's."""
    from tests.e2e.test_replay_agrees import assert_replay_agrees

    for kind, future in lossy_runs["serve"].items():
        result = future.result()[0]
        assert_replay_agrees(result, result.log_path)
