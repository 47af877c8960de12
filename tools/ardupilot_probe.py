#!/usr/bin/env python3
"""Measure how the real ArduPlane SITL behaves towards a ground station (docs/ardupilot.md).

Each section starts its own ArduPlane SITL (tests/ardupilot/sitl.py), talks to it with pymavlink
over UDP and prints what it measured. Times are simulated seconds since the autopilot booted
(time_boot_ms), unless they say "wall". Distances are metres on a flat-earth frame at home
(x east, y north).

    python tools/ardupilot_probe.py                      # every section
    python tools/ardupilot_probe.py startup params       # some
    python tools/ardupilot_probe.py flight --speedup 10

Sections: startup (a), params (b), flight (c), updates (d), fence (e), rtl (f).
"""

from __future__ import annotations

import argparse
import math
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from pymavlink import mavutil  # noqa: E402
from pymavlink.dialects.v20 import ardupilotmega as mav  # noqa: E402

from tests.ardupilot.sitl import ArduPlaneSitl, free_udp_port, missing_reason  # noqa: E402

HOME = (47.0, 8.0, 400.0, 90.0)  # lat, lon, alt AMSL, heading (east)
R_EARTH = 6378137.0
PREARM = mav.MAV_SYS_STATUS_PREARM_CHECK
MODES = {
    0: "MANUAL",
    10: "AUTO",
    11: "RTL",
    12: "LOITER",
    15: "GUIDED",
    16: "INITIALISING",
    5: "FBWA",
    2: "STABILIZE",
    13: "TAKEOFF",
}
ACK = {v.name.replace("MAV_RESULT_", ""): k for k, v in mav.enums["MAV_RESULT"].items()}
ACK_NAME = {k: v.name.replace("MAV_RESULT_", "") for k, v in mav.enums["MAV_RESULT"].items()}
MISSION_ACK_NAME = {k: v.name.replace("MAV_MISSION_", "") for k, v in mav.enums["MAV_MISSION_RESULT"].items()}


def xy(lat, lon):
    lat0, lon0 = HOME[0], HOME[1]
    return (math.radians(lon - lon0) * R_EARTH * math.cos(math.radians(lat0)), math.radians(lat - lat0) * R_EARTH)


def latlon(x, y):
    lat0, lon0 = HOME[0], HOME[1]
    return (lat0 + math.degrees(y / R_EARTH), lon0 + math.degrees(x / (R_EARTH * math.cos(math.radians(lat0)))))


def seg_dist(p, a, b):
    """Signed distance of p from segment a-b (left of travel positive) and whether p projects
    inside it."""
    ax, ay = a
    bx, by = b
    dx, dy = bx - ax, by - ay
    L2 = dx * dx + dy * dy
    t = ((p[0] - ax) * dx + (p[1] - ay) * dy) / L2
    tc = min(1.0, max(0.0, t))
    cx, cy = ax + tc * dx, ay + tc * dy
    d = math.hypot(p[0] - cx, p[1] - cy)
    cross = dx * (p[1] - ay) - dy * (p[0] - ax)
    return math.copysign(d, cross), 0.0 <= t <= 1.0


class Vehicle:
    """One SITL and a pymavlink link to it, with everything it said recorded."""

    def __init__(self, speedup: float, sysid: int = 1, extra_params=None):
        sock = free_udp_port()
        port = sock.getsockname()[1]
        sock.close()
        self.conn = mavutil.mavlink_connection(
            f"udpin:127.0.0.1:{port}", source_system=255, source_component=190, dialect="ardupilotmega"
        )
        self.sitl = ArduPlaneSitl(HOME, gcs_port=port, sysid=sysid, speedup=speedup, extra_params=extra_params)
        self.wall0 = time.monotonic()
        self.sitl.start()
        self.sysid = sysid
        self.t = 0.0  # sim s (time_boot_ms)
        self.mode = None
        self.armed = False
        self.mode_log = []  # (t, mode)
        self.texts = []  # (t, text)
        self.current = None
        self.current_log = []  # (t, seq) on change
        self.reached = []  # (t, seq, x, y, alt)
        self.pos = None  # (t, x, y, rel_alt, vx, vy, hdg)
        self.track = []
        self.acks = []  # COMMAND_ACK
        self.mission_acks = []
        self.requests = []
        self.fence = []  # (t, FENCE_STATUS)
        self.home_pos = None
        self.params = {}
        self.last = {}
        self.counts = {}
        self.hooks = []

    def close(self):
        self.sitl.stop()
        self.conn.close()

    # ------------------------------------------------------------ receiving
    def handle(self, m):
        typ = m.get_type()
        if typ == "BAD_DATA" or m.get_srcSystem() != self.sysid:
            return
        self.counts[typ] = self.counts.get(typ, 0) + 1
        self.last[typ] = m
        tb = getattr(m, "time_boot_ms", None)
        if tb:
            self.t = tb / 1000.0
        elif self.t == 0.0:  # nothing time-stamped yet: estimate from the wall clock
            self.t = 0.0
        if typ == "HEARTBEAT" and m.get_srcComponent() == 1:
            armed = bool(m.base_mode & mav.MAV_MODE_FLAG_SAFETY_ARMED)
            if m.custom_mode != self.mode or armed != self.armed:
                self.mode_log.append((self.t, m.custom_mode, armed))
            self.mode, self.armed = m.custom_mode, armed
        elif typ == "STATUSTEXT":
            self.texts.append((self.t, m.text))
        elif typ == "MISSION_CURRENT":
            if m.seq != self.current:
                self.current_log.append((self.t, m.seq))
            self.current = m.seq
        elif typ == "MISSION_ITEM_REACHED":
            p = self.pos or (0, 0, 0, 0)
            self.reached.append((self.t, m.seq, p[1], p[2], p[3]))
        elif typ == "GLOBAL_POSITION_INT":
            x, y = xy(m.lat / 1e7, m.lon / 1e7)
            # (t, x east, y north, relative alt, v east, v north, heading); GLOBAL_POSITION_INT vx is north
            self.pos = (self.t, x, y, m.relative_alt / 1000.0, m.vy / 100.0, m.vx / 100.0, m.hdg / 100.0)
            if m.lat != 0 or m.lon != 0:
                self.track.append(self.pos)
        elif typ == "COMMAND_ACK":
            self.acks.append((self.t, m.command, m.result))
        elif typ == "MISSION_ACK":
            self.mission_acks.append((self.t, m.type, m.mission_type))
        elif typ in ("MISSION_REQUEST_INT", "MISSION_REQUEST"):
            self.requests.append((m.seq, getattr(m, "mission_type", 0)))
        elif typ == "FENCE_STATUS":
            self.fence.append((self.t, m))
        elif typ == "HOME_POSITION" and self.home_pos is None:
            self.home_pos = (self.t, m)
        elif typ == "PARAM_VALUE":
            self.params[m.param_id] = m.param_value
        for h in self.hooks:
            h(m)

    def pump(self, wall_s=0.05):
        end = time.monotonic() + wall_s
        while True:
            m = self.conn.recv_match(blocking=True, timeout=max(0.0, end - time.monotonic()))
            if m is not None:
                self.handle(m)
            if time.monotonic() >= end:
                return

    def wait(self, cond, timeout_sim=60.0, wall_max=120.0):
        """Pump until cond() is true; False after timeout_sim simulated seconds (or wall_max)."""
        t_end = self.t + timeout_sim
        w_end = time.monotonic() + wall_max
        while not cond():
            if self.t > t_end or time.monotonic() > w_end:
                return False
            m = self.conn.recv_match(blocking=True, timeout=0.2)
            if m is not None:
                self.handle(m)
        return True

    def sleep_sim(self, s):
        t_end = self.t + s
        self.wait(lambda: self.t >= t_end, timeout_sim=s + 5)

    # ------------------------------------------------------------ sending
    @property
    def mav(self):
        return self.conn.mav

    def command(self, cmd, *params, timeout_sim=5.0):
        p = list(params) + [0.0] * (7 - len(params))
        n = len(self.acks)
        self.mav.command_long_send(self.sysid, 1, cmd, 0, *p)
        ok = self.wait(lambda: any(a[1] == cmd for a in self.acks[n:]), timeout_sim)
        if not ok:
            return None
        return next(a[2] for a in self.acks[n:] if a[1] == cmd)

    def set_mode(self, mode):
        return self.command(mav.MAV_CMD_DO_SET_MODE, 1, mode)

    def arm(self, force=False):
        return self.command(mav.MAV_CMD_COMPONENT_ARM_DISARM, 1, 21196 if force else 0)

    def set_interval(self, msg_id, hz):
        return self.command(mav.MAV_CMD_SET_MESSAGE_INTERVAL, msg_id, 1e6 / hz)

    def param(self, name, timeout_sim=3.0):
        self.params.pop(name, None)
        self.mav.param_request_read_send(self.sysid, 1, name.encode(), -1)
        self.wait(lambda: name in self.params, timeout_sim)
        return self.params.get(name)

    def param_set(self, name, value):
        self.params.pop(name, None)
        self.mav.param_set_send(self.sysid, 1, name.encode(), float(value), mav.MAV_PARAM_TYPE_REAL32)
        self.wait(lambda: name in self.params, 3.0)
        return self.params.get(name)

    def upload(self, items, mission_type=0, partial=None, timeout_sim=20.0):
        """Upload items (MISSION_ITEM_INT messages); partial=(start, end) uses
        MISSION_WRITE_PARTIAL_LIST with items a {seq: item} dict. Returns (ack name, sim time)."""
        nack = len(self.mission_acks)
        self.requests.clear()
        served = 0
        by_seq = items if isinstance(items, dict) else {it.seq: it for it in items}
        if partial is None:
            self.mav.mission_count_send(self.sysid, 1, len(items), mission_type)
        else:
            self.mav.mission_write_partial_list_send(self.sysid, 1, partial[0], partial[1], mission_type)
        t_end = self.t + timeout_sim
        while self.t < t_end:
            self.pump(0.02)
            while served < len(self.requests):
                seq, mt = self.requests[served]
                served += 1
                if seq in by_seq:
                    it = by_seq[seq]
                    it.mission_type = mission_type
                    self.mav.send(it)
            new = [a for a in self.mission_acks[nack:] if a[2] == mission_type]
            if new:
                return MISSION_ACK_NAME.get(new[0][1], new[0][1]), new[0][0]
        return None, self.t

    def wait_ready(self, timeout_sim=120):
        def ready():
            s = self.last.get("SYS_STATUS")
            return s is not None and s.onboard_control_sensors_health & PREARM

        return self.wait(ready, timeout_sim)

    def dist_home(self):
        return math.hypot(self.pos[1], self.pos[2]) if self.pos else float("nan")


def item(seq, cmd, x=0.0, y=0.0, alt=0.0, p1=0.0, p2=0.0, p3=0.0, p4=0.0, frame=3, current=0):
    lat, lon = latlon(x, y)
    return mav.MAVLink_mission_item_int_message(
        1, 1, seq, frame, cmd, current, 1, p1, p2, p3, p4, int(round(lat * 1e7)), int(round(lon * 1e7)), alt, 0
    )


def mission(wps, *, takeoff_alt=100.0, pitch=15.0, frame=3, loiter=None, alt=100.0):
    """[home, NAV_TAKEOFF, waypoints..., NAV_LOITER_UNLIM at `loiter` (default: last wp)]."""
    items = [
        item(0, mav.MAV_CMD_NAV_WAYPOINT, 0, 0, 0, frame=0),
        item(1, mav.MAV_CMD_NAV_TAKEOFF, 0, 0, takeoff_alt, p1=pitch, frame=frame),
    ]
    for x, y in wps:
        items.append(item(len(items), mav.MAV_CMD_NAV_WAYPOINT, x, y, alt, frame=frame))
    lx, ly = loiter if loiter is not None else wps[-1]
    items.append(item(len(items), mav.MAV_CMD_NAV_LOITER_UNLIM, lx, ly, alt, frame=frame))
    return items


def renumber(wps, loiter, frame=3, alt=100.0):
    """[home, waypoints..., loiter] (no takeoff: for uploads in flight)."""
    items = [item(0, mav.MAV_CMD_NAV_WAYPOINT, 0, 0, 0, frame=0)]
    for x, y in wps:
        items.append(item(len(items), mav.MAV_CMD_NAV_WAYPOINT, x, y, alt, frame=frame))
    items.append(item(len(items), mav.MAV_CMD_NAV_LOITER_UNLIM, loiter[0], loiter[1], alt, frame=frame))
    return items


def fly_start(v, items, pos_hz=10.0):
    """Wait ready, raise the position rate, upload, arm, AUTO. Returns (ack, arm, mode) results."""
    assert v.wait_ready(), "never ready to arm"
    v.set_interval(mav.MAVLINK_MSG_ID_GLOBAL_POSITION_INT, pos_hz)
    up = v.upload(items)
    a = v.arm()
    m = v.set_mode(10)
    return up, ACK_NAME.get(a, a), ACK_NAME.get(m, m)


def bearing(dx, dy):
    return math.degrees(math.atan2(dx, dy)) % 360.0


def fmt_texts(texts, t0=-1.0, t1=1e9, prefix=None):
    return [f"{t:.1f}s {s}" for t, s in texts if t0 <= t <= t1 and (prefix is None or s.startswith(prefix))]


# ====================================================================== sections
def sec_startup(args):
    print("== (a) start-up timeline (sim s = time_boot_ms; wall s since process start)")
    v = Vehicle(args.speedup)
    firsts = {}
    arm_early = {}

    def mark(name, cond_true):
        if cond_true and name not in firsts:
            firsts[name] = (v.t, time.monotonic() - v.wall0)

    def hook(m):
        typ = m.get_type()
        if typ == "HEARTBEAT" and m.get_srcComponent() == 1:
            mark("HEARTBEAT first", True)
            mark("HEARTBEAT custom_mode 16->0", m.custom_mode == 0)
        elif typ == "GPS_RAW_INT":
            mark("GPS_RAW_INT fix_type>=3", m.fix_type >= 3)
        elif typ == "EKF_STATUS_REPORT":
            mark("EKF_STATUS_REPORT EKF_POS_HORIZ_ABS", m.flags & mav.EKF_POS_HORIZ_ABS)
        elif typ == "HOME_POSITION":
            mark("HOME_POSITION first", True)
        elif typ == "GLOBAL_POSITION_INT":
            mark("GLOBAL_POSITION_INT lat/lon != 0", m.lat != 0 or m.lon != 0)
        elif typ == "SYS_STATUS":
            mark("SYS_STATUS health PREARM_CHECK", m.onboard_control_sensors_health & PREARM)

    v.hooks.append(hook)
    try:
        v.wait(lambda: "HEARTBEAT first" in firsts, 30)
        # try to arm before it is ready (it is still INITIALISING / has no GPS)
        r = v.arm()
        arm_early["at"] = (v.t, ACK_NAME.get(r, r))
        v.wait(lambda: "HEARTBEAT custom_mode 16->0" in firsts, 30)
        v.wait(lambda: "GPS_RAW_INT fix_type>=3" in firsts, 60)
        r = v.arm()
        arm_early["at GPS 3D fix, before ready"] = (v.t, ACK_NAME.get(r, r))
        v.wait(lambda: len(firsts) >= 7, 120)
        t_ready = firsts.get("SYS_STATUS health PREARM_CHECK", (v.t,))[0]
        v.sleep_sim(2)
        for k, (ts, tw) in sorted(firsts.items(), key=lambda kv: kv[1][0]):
            print(f"  {k:40s} sim {ts:6.2f} s   wall {tw:5.2f} s")
        for k, (ts, r) in arm_early.items():
            print(f"  arm attempt {k}: sim {ts:.2f} s -> COMMAND_ACK {r}")
        print("  STATUSTEXT until ready (+2 s):")
        for line in fmt_texts(v.texts, t1=t_ready + 2):
            print("    " + line)
        print("  PreArm texts:", sorted({s for _, s in v.texts if s.startswith("PreArm")}))
        st = v.last.get("SYS_STATUS")
        print(
            f"  SYS_STATUS present/enabled/health: 0x{st.onboard_control_sensors_present:08x} "
            f"0x{st.onboard_control_sensors_enabled:08x} 0x{st.onboard_control_sensors_health:08x}"
        )
        r = v.arm()
        print(f"  arm when ready: {ACK_NAME.get(r, r)}; heartbeat armed={v.wait(lambda: v.armed, 3)}")
    finally:
        v.close()


def sec_params(args):
    print("== (b) parameters and stream rates")
    v = Vehicle(args.speedup)
    try:
        v.wait_ready()
        for name in (
            "AIRSPEED_CRUISE",
            "AIRSPEED_MIN",
            "AIRSPEED_MAX",
            "ROLL_LIMIT_DEG",
            "PTCH_LIM_MAX_DEG",
            "PTCH_LIM_MIN_DEG",
            "WP_RADIUS",
            "WP_LOITER_RAD",
            "WP_MAX_RADIUS",
            "NAVL1_PERIOD",
            "TKOFF_ALT",
            "TKOFF_PITCH",
            "TKOFF_DIST",
            "TKOFF_LVL_ALT",
            "TKOFF_THR_MAX",
            "RTL_ALTITUDE",
            "RTL_RADIUS",
            "RTL_AUTOLAND",
            "ALT_HOLD_RTL",
            "LOG_BACKEND_TYPE",
            "SR0_POSITION",
            "SR0_EXTRA1",
            "SR0_EXT_STAT",
            "MIS_TOTAL",
            "MIS_RESTART",
            "FENCE_ENABLE",
            "TRIM_ARSPD_CM",
            "THR_MAX",
            "SYSID_THISMAV",
            "MAV_SYSID",
        ):
            val = v.param(name, 2.0)
            print(f"  {name:18s} {val if val is not None else '(no such parameter)'}")

        def rate(msg, sim_s=10.0):
            n0, t0 = v.counts.get(msg, 0), v.t
            v.sleep_sim(sim_s)
            return (v.counts.get(msg, 0) - n0) / (v.t - t0)

        print(f"  GLOBAL_POSITION_INT default rate: {rate('GLOBAL_POSITION_INT'):.2f} /sim s")
        print(
            f"  HEARTBEAT rate: {rate('HEARTBEAT'):.2f} /sim s; GPS_RAW_INT "
            f"{rate('GPS_RAW_INT', 5):.2f}; MISSION_CURRENT {rate('MISSION_CURRENT', 5):.2f}"
        )
        for hz in (10.0, 4.0):
            r = v.set_interval(mav.MAVLINK_MSG_ID_GLOBAL_POSITION_INT, hz)
            v.sleep_sim(1)
            print(
                f"  SET_MESSAGE_INTERVAL GLOBAL_POSITION_INT {hz} Hz: ACK {ACK_NAME.get(r, r)}, "
                f"measured {rate('GLOBAL_POSITION_INT'):.2f} /sim s"
            )
        r = v.command(mav.MAV_CMD_SET_MESSAGE_INTERVAL, mav.MAVLINK_MSG_ID_FENCE_STATUS, 1e6)
        print(
            f"  SET_MESSAGE_INTERVAL FENCE_STATUS 1 Hz: ACK {ACK_NAME.get(r, r)}, measured "
            f"{rate('FENCE_STATUS', 5):.2f} /sim s"
        )
        # the whole list
        v.params.clear()
        v.mav.param_request_list_send(v.sysid, 1)
        n = -1
        while len(v.params) != n:
            n = len(v.params)
            v.pump(1.0)
        print(f"  PARAM_REQUEST_LIST: {len(v.params)} parameters")
        fence = {k: v.params[k] for k in sorted(v.params) if k.startswith("FENCE_")}
        print("  FENCE_* defaults:", fence)
        print("  TKOFF_*:", {k: v.params[k] for k in sorted(v.params) if k.startswith("TKOFF_")})
        print("  RTL_*:", {k: v.params[k] for k in sorted(v.params) if k.startswith("RTL_")})
    finally:
        v.close()


# grid of 200 m cells: 3 waypoints east, then 45-degree turns (NE, N, NW) (x east, y north)
GRID_WPS = [(2400, 0), (2800, 0), (3200, 0), (3600, 400), (3600, 800), (3200, 1200)]
GRID_LOITER = (2800, 1600)


def sec_flight(args):
    print("== (c) a flight: home, NAV_TAKEOFF (pitch 15, 100 m), 6 grid waypoints, NAV_LOITER_UNLIM")
    v = Vehicle(args.speedup)
    try:
        v.wait_ready()
        # which frames does it take for NAV items?
        for fr in (6, 3):
            ack = v.upload(mission(GRID_WPS, frame=fr, loiter=GRID_LOITER))[0]
            v.mav.mission_request_int_send(v.sysid, 1, 2, 0)
            v.wait(lambda: "MISSION_ITEM_INT" in v.last and v.last["MISSION_ITEM_INT"].seq == 2, 3)
            back = v.last.get("MISSION_ITEM_INT")
            print(f"  upload with frame {fr}: {ack}; item 2 read back in frame {back.frame if back else '?'}")
            v.last.pop("MISSION_ITEM_INT", None)
        items = mission(GRID_WPS, loiter=GRID_LOITER)
        up, a, m = fly_start(v, items)
        t_auto = v.t
        print(f"  upload {up}, arm {a}, DO_SET_MODE AUTO {m} at sim {t_auto:.1f} s")
        first = {}

        def hook(msg):
            if msg.get_type() != "GLOBAL_POSITION_INT" or not v.pos:
                return
            t, x, y, alt = v.pos[:4]
            for thr in (1.0, 50.0, 90.0, 98.0):
                if alt >= thr and thr not in first:
                    first[thr] = (t, x, y)

        v.hooks.append(hook)
        n = len(items)
        v.wait(lambda: v.current == n - 1, 400)
        v.wait(lambda: math.hypot(v.pos[1] - GRID_LOITER[0], v.pos[2] - GRID_LOITER[1]) < 120, 100)
        v.sleep_sim(60)
        for thr, (t, x, y) in sorted(first.items()):
            print(
                f"  altitude {thr:5.1f} m first at sim +{t - t_auto:5.1f} s, {math.hypot(x, y):6.0f} m from home"
                f" (x {x:.0f}, y {y:.0f})"
            )
        print("  ground roll ~ distance at 1 m altitude (above)")
        targets = {it.seq: xy(it.x / 1e7, it.y / 1e7) for it in items}
        for t, seq, x, y, alt in v.reached:
            tx, ty = targets.get(seq, (0, 0))
            print(
                f"  MISSION_ITEM_REACHED {seq}: sim +{t - t_auto:6.1f} s, at ({x:.0f},{y:.0f}) alt {alt:.1f} m, "
                f"{math.hypot(x, y):.0f} m from home, {math.hypot(x - tx, y - ty):.0f} m from the item"
            )
        print("  waypoint texts:", [f"+{t - t_auto:.1f}s {x}" for t, x in v.texts if t >= t_auto and "aypoint" in x])
        print("  other texts:", [f"+{t - t_auto:.1f}s {x}" for t, x in v.texts if t >= t_auto and "aypoint" not in x])
        # ground speed in cruise: between reaching seq 3 and seq 4 (straight east at 100 m)
        rt = {seq: t for t, seq, *_ in v.reached}
        if 3 in rt and 4 in rt:
            seg = [p for p in v.track if rt[3] <= p[0] <= rt[4]]
            gs = [math.hypot(p[4], p[5]) for p in seg]
            alts = [p[3] for p in seg]
            print(
                f"  cruise (seq 3->4, east): ground speed mean {sum(gs) / len(gs):.1f} m/s "
                f"(min {min(gs):.1f}, max {max(gs):.1f}); altitude {min(alts):.1f}..{max(alts):.1f} m"
            )
        # turns: cross-track error from the polyline around each 45-degree corner
        wp = {it.seq: xy(it.x / 1e7, it.y / 1e7) for it in items}
        for corner in (4, 5, 6):
            a, b, c = wp[corner - 1], wp[corner], wp[corner + 1]
            t0, t1 = rt.get(corner - 1), rt.get(corner + 1)
            if t0 is None or t1 is None:
                continue
            worst = 0.0
            for p in v.track:
                if t0 <= p[0] <= t1:
                    d1, _ = seg_dist(p[1:3], a, b)
                    d2, _ = seg_dist(p[1:3], b, c)
                    d = d1 if abs(d1) < abs(d2) else d2
                    if abs(d) > abs(worst):
                        worst = d
            print(
                f"  45-degree turn at seq {corner} {b}: max cross-track error {worst:+.0f} m "
                f"(+ = left of the path, i.e. inside of a left turn)"
            )
        # loiter
        lx, ly = GRID_LOITER
        ds = [math.hypot(p[1] - lx, p[2] - ly) for p in v.track if p[0] > v.t - 40]
        print(
            f"  loiter: MISSION_CURRENT {v.current}, distance from loiter point {min(ds):.0f}..{max(ds):.0f} m "
            f"over the last 40 s; mode {MODES.get(v.mode, v.mode)}"
        )
        print("  MISSION_CURRENT changes:", [(round(t - t_auto, 1), s) for t, s in v.current_log if t >= t_auto])
    finally:
        v.close()


def track_summary(v, t0, t1):
    pts = [p for p in v.track if t0 <= p[0] <= t1]
    return [(round(p[0] - t0, 1), round(p[1]), round(p[2]), round(bearing(p[4], p[5]))) for p in pts[::5]]


def centre(v, last_s):
    pts = [p for p in v.track if p[0] > v.t - last_s]
    return sum(p[1] for p in pts) / len(pts), sum(p[2] for p in pts) / len(pts)


def sec_updates(args):
    print("== (d) mission updates in flight (AUTO)")
    v = Vehicle(args.speedup)
    # a straight line east, 400 m apart
    wps = [(2000 + 400 * k, 0) for k in range(10)]
    loiter = (6400, 0)
    try:
        items = mission(wps, loiter=loiter)
        up, a, m = fly_start(v, items)
        print(f"  mission {len(items)} items: upload {up}, arm {a}, AUTO {m}")
        v.wait(lambda: v.current == 3, 300)
        # (i) full re-upload, the same first items, one waypoint more at the end
        wps_i = wps + [(6000, 400)]
        items_i = mission(wps_i, loiter=(6000, 800))
        cur0 = v.current
        ack, t_ack = v.upload(items_i)
        v.sleep_sim(3)
        after = [(round(t - t_ack, 2), s) for t, s in v.current_log if t >= t_ack - 0.5]
        print(
            f"  (i) same first items, {len(items_i)} items, flying to {cur0}: ACK {ack}; MISSION_CURRENT "
            f"now {v.current}; changes since {after}; texts {fmt_texts(v.texts, t_ack - 1, prefix='Flight')}"
        )
        # (ii) renumbered: [home, remaining..., new ones turning north, loiter] + MISSION_SET_CURRENT 1
        v.wait(lambda: v.current == 5, 200)
        cur0 = v.current
        tgt = xy(items_i[cur0].x / 1e7, items_i[cur0].y / 1e7)
        remaining = [tgt, (tgt[0] + 400, 0)]
        new = [(tgt[0] + 400, 400 * k) for k in range(1, 7)]
        items_ii = renumber(remaining + new, loiter=(tgt[0] + 400, 3200))
        wrong = xy(items_ii[cur0].x / 1e7, items_ii[cur0].y / 1e7)
        n_cur = len(v.current_log)
        t_before = v.t
        ack, t_ack = v.upload(items_ii)
        cur_at_ack = v.current
        v.mav.mission_set_current_send(v.sysid, 1, 1)
        t_set = v.t
        ok = v.wait(lambda: v.current == 1, 10)
        t_one = v.t
        v.sleep_sim(4)
        print(
            f"  (ii) renumbered upload while flying to seq {cur0} {tgt}: {len(items_ii)} items, ACK {ack} at "
            f"sim +{t_ack - t_before:.2f} s; MISSION_CURRENT right after the ACK {cur_at_ack} "
            f"(seq {cur0} is now {wrong}); MISSION_SET_CURRENT 1 sent at +{t_set - t_ack:.2f} s after "
            f"the ACK; MISSION_CURRENT==1 {'at +%.2f s' % (t_one - t_set) if ok else 'never'} after it"
        )
        print(f"       MISSION_CURRENT changes: {[(round(t - t_ack, 2), s) for t, s in v.current_log[n_cur:]]}")
        print(f"       track (t after ACK, x, y, course deg): {track_summary(v, t_ack - 1, t_ack + 4)}")
        print(
            f"       bearing to right target {bearing(tgt[0] - v.pos[1], tgt[1] - v.pos[2]):.0f}, to the wrong "
            f"seq-{cur0} item {bearing(wrong[0] - v.pos[1], wrong[1] - v.pos[2]):.0f}"
        )
        # the same again, but waiting 3 s before the set-current (shows what the index alone does)
        v.wait(lambda: v.current == 2, 60)
        cur0 = v.current
        tgt = xy(items_ii[cur0].x / 1e7, items_ii[cur0].y / 1e7)
        rest = [xy(it.x / 1e7, it.y / 1e7) for it in items_ii[cur0:-1]]
        items_iib = renumber(rest, loiter=(tgt[0], 3200))
        n_cur = len(v.current_log)
        ack, t_ack = v.upload(items_iib)
        v.sleep_sim(3)
        cur_mid = v.current
        v.mav.mission_set_current_send(v.sysid, 1, 1)
        t_set = v.t
        ok = v.wait(lambda: v.current == 1, 10)
        print(
            f"  (ii-b) renumbered upload flying to seq {cur0}, set-current 1 only after 3 s: ACK {ack}; "
            f"MISSION_CURRENT during the 3 s {cur_mid}; ==1 {'%.2f s after' % (v.t - t_set) if ok else 'never'}"
        )
        print(f"       MISSION_CURRENT changes: {[(round(t - t_ack, 2), s) for t, s in v.current_log[n_cur:]]}")
        print(f"       track (t after ACK, x, y, course): {track_summary(v, t_ack - 1, v.t + 0.1)}")
        print(f"       texts: {fmt_texts(v.texts, t_ack - 1)}")
        cur_items = items_iib
        # (iii) MAV_CMD_DO_SET_MISSION_CURRENT (224): skip one
        v.sleep_sim(3)
        cur0 = v.current
        n_cur = len(v.current_log)
        t0 = v.t
        r = v.command(mav.MAV_CMD_DO_SET_MISSION_CURRENT, cur0 + 1)
        ok = v.wait(lambda: v.current == cur0 + 1, 10)
        print(
            f"  (iii) COMMAND_LONG 224 param1={cur0 + 1} while at {cur0}: ACK {ACK_NAME.get(r, r)}; "
            f"MISSION_CURRENT {v.current} {'%.2f s after' % (v.t - t0) if ok else ''}; "
            f"changes {[(round(t - t0, 2), s) for t, s in v.current_log[n_cur:]]}"
        )
        r = v.command(mav.MAV_CMD_DO_SET_MISSION_CURRENT, 99)
        print(f"       224 with seq 99 (past the end): ACK {ACK_NAME.get(r, r)}, MISSION_CURRENT {v.current}")
        # (iv) partial write within the count and past it
        cur0 = v.current
        n = len(cur_items)
        seq = min(cur0 + 1, n - 2)
        old = xy(cur_items[seq].x / 1e7, cur_items[seq].y / 1e7)
        repl = item(seq, mav.MAV_CMD_NAV_WAYPOINT, old[0] - 300, old[1], 100)
        ack, t_ack = v.upload({seq: repl}, partial=(seq, seq))
        v.sleep_sim(1)
        v.mav.mission_request_int_send(v.sysid, 1, seq, 0)
        v.last.pop("MISSION_ITEM_INT", None)
        v.wait(lambda: "MISSION_ITEM_INT" in v.last, 3)
        back = v.last.get("MISSION_ITEM_INT")
        bx = xy(back.x / 1e7, back.y / 1e7) if back else None
        print(
            f"  (iv) WRITE_PARTIAL_LIST ({seq},{seq}) within count {n}, flying to {cur0}: ACK {ack}; item read "
            f"back at {tuple(round(c) for c in bx) if bx else None} (sent {old[0] - 300:.0f},{old[1]:.0f}); "
            f"MISSION_CURRENT {v.current}"
        )
        cur0 = v.current
        ack, t_ack = v.upload(
            {cur0: item(cur0, mav.MAV_CMD_NAV_WAYPOINT, *xy(cur_items[cur0].x / 1e7, cur_items[cur0].y / 1e7), 100)},
            partial=(cur0, cur0),
        )
        print(f"       partial rewrite of the current item {cur0}: ACK {ack}; MISSION_CURRENT {v.current}")
        reqs = []
        v.hooks.append(
            lambda m: reqs.append(m.seq) if m.get_type() in ("MISSION_REQUEST_INT", "MISSION_REQUEST") else None
        )
        extra = {s: item(s, mav.MAV_CMD_NAV_WAYPOINT, 0, 0, 100) for s in (n, n + 1)}
        ack, t_ack = v.upload(extra, partial=(n, n + 1), timeout_sim=5)
        v.mav.mission_request_list_send(v.sysid, 1, 0)
        v.wait(lambda: "MISSION_COUNT" in v.last, 3)
        print(
            f"       WRITE_PARTIAL_LIST ({n},{n + 1}) past the count: ACK {ack}; requests {reqs}; "
            f"MISSION_COUNT now {v.last['MISSION_COUNT'].count if 'MISSION_COUNT' in v.last else '?'}"
        )
        v.hooks.pop()
        # (ii-c) renumbered upload and no set-current at all: what does it fly next?
        cur0 = v.current
        tgt = xy(cur_items[cur0].x / 1e7, cur_items[cur0].y / 1e7)
        items_iic = renumber(
            [tgt] + [(tgt[0] - 400 * k, tgt[1] + 400 * k) for k in range(1, 7)], loiter=(tgt[0] - 3200, tgt[1] + 3200)
        )
        n_r, n_cur = len(v.reached), len(v.current_log)
        ack, t_ack = v.upload(items_iic)
        v.wait(lambda: len(v.reached) > n_r, 120)
        t_r = v.t
        v.sleep_sim(15)
        r_seq = v.reached[n_r][1] if len(v.reached) > n_r else None
        rp = v.reached[n_r][2:4] if r_seq is not None else (0, 0)
        nxt = v.current
        nx = xy(items_iic[nxt].x / 1e7, items_iic[nxt].y / 1e7) if nxt < len(items_iic) else None
        print(
            f"  (ii-c) renumbered upload, no set-current, flying to seq {cur0} {tuple(round(c) for c in tgt)} "
            f"(new seq 1; new seq {cur0} is {tuple(round(c) for c in xy(items_iic[cur0].x / 1e7, items_iic[cur0].y / 1e7))}): "
            f"ACK {ack}; next MISSION_ITEM_REACHED seq {r_seq} at {tuple(round(c) for c in rp)} "
            f"(+{t_r - t_ack:.1f} s); MISSION_CURRENT then {[(round(t - t_ack, 1), s) for t, s in v.current_log[n_cur:]]}; "
            f"15 s later course {bearing(v.pos[4], v.pos[5]):.0f} (bearing to seq {nxt} "
            f"{bearing(nx[0] - v.pos[1], nx[1] - v.pos[2]) if nx else float('nan'):.0f})"
        )
        cur_items = items_iic
        # (vi) at the loiter
        last = len(cur_items) - 1
        lpos = xy(cur_items[last].x / 1e7, cur_items[last].y / 1e7)
        n_r = len(v.reached)
        n_cur = len(v.current_log)
        v.wait(lambda: v.current == last, 300)
        t_l = v.t
        v.sleep_sim(100)
        ds = [math.hypot(p[1] - lpos[0], p[2] - lpos[1]) for p in v.track if p[0] > v.t - 30]
        print(
            f"  (vi) loiter seq {last}: MISSION_ITEM_REACHED since {[(round(t - t_l, 1), s) for t, s, *_ in v.reached[n_r:]]}"
            f" (t from MISSION_CURRENT=={last}); MISSION_CURRENT changes "
            f"{[(round(t - t_l, 1), s) for t, s in v.current_log[n_cur:]]}; circling {min(ds):.0f}..{max(ds):.0f} m "
            f"from the loiter point; texts {fmt_texts(v.texts, t_l - 1)}"
        )
        # (v) uploads while loitering at the last item
        p = v.pos
        n_cur = len(v.current_log)
        same_len = renumber([(p[1] + 400 * (k + 1), p[2] - 800) for k in range(last - 1)], loiter=(p[1], p[2] - 2000))
        ack, t_ack = v.upload(same_len)
        v.sleep_sim(40)
        new_l = xy(same_len[-1].x / 1e7, same_len[-1].y / 1e7)
        c = centre(v, 25)
        print(
            f"  (v) upload while loitering at {last}, {len(same_len)} items (same count, loiter item moved 2 km "
            f"south): ACK {ack}; MISSION_CURRENT {v.current}; changes "
            f"{[(round(t - t_ack, 1), s) for t, s in v.current_log[n_cur:]]}; 40 s later circling around "
            f"({c[0]:.0f},{c[1]:.0f}): {math.hypot(c[0] - lpos[0], c[1] - lpos[1]):.0f} m from the old loiter point, "
            f"{math.hypot(c[0] - new_l[0], c[1] - new_l[1]):.0f} m from the new one"
        )
        longer = renumber([(p[1] + 300 * (k + 1), p[2] + 500) for k in range(last + 2)], loiter=(p[1], p[2] + 2000))
        n_cur = len(v.current_log)
        ack, t_ack = v.upload(longer)
        v.sleep_sim(40)
        c = centre(v, 25)
        print(
            f"      upload of {len(longer)} items (seq {last} is now a waypoint): ACK {ack}; MISSION_CURRENT "
            f"{v.current}; changes {[(round(t - t_ack, 1), s) for t, s in v.current_log[n_cur:]]}; "
            f"reached {[s for t, s, *_ in v.reached if t >= t_ack]}; 40 s later circling around "
            f"({c[0]:.0f},{c[1]:.0f}), {math.hypot(c[0] - lpos[0], c[1] - lpos[1]):.0f} m from the old loiter point"
        )
        n_cur = len(v.current_log)
        t0 = v.t
        v.mav.mission_set_current_send(v.sysid, 1, 1)
        v.sleep_sim(15)
        w1 = xy(longer[1].x / 1e7, longer[1].y / 1e7)
        print(
            f"      then MISSION_SET_CURRENT 1: changes {[(round(t - t0, 2), s) for t, s in v.current_log[n_cur:]]};"
            f" course {bearing(v.pos[4], v.pos[5]):.0f} (bearing to seq 1 "
            f"{bearing(w1[0] - v.pos[1], w1[1] - v.pos[2]):.0f}); mode {MODES.get(v.mode, v.mode)}"
        )
    finally:
        v.close()


def fence_items(corners):
    return [
        mav.MAVLink_mission_item_int_message(
            1,
            1,
            i,
            0,
            mav.MAV_CMD_NAV_FENCE_POLYGON_VERTEX_INCLUSION,
            0,
            1,
            len(corners),
            0,
            0,
            0,
            int(round(latlon(x, y)[0] * 1e7)),
            int(round(latlon(x, y)[1] * 1e7)),
            0,
            mav.MAV_MISSION_TYPE_FENCE,
        )
        for i, (x, y) in enumerate(corners)
    ]


def sec_fence(args):
    print("== (e) geofence")
    v = Vehicle(args.speedup)
    try:
        v.wait_ready()
        v.set_interval(mav.MAVLINK_MSG_ID_GLOBAL_POSITION_INT, 10)
        names = (
            "FENCE_ENABLE",
            "FENCE_TYPE",
            "FENCE_ACTION",
            "FENCE_ALT_MAX",
            "FENCE_ALT_MIN",
            "FENCE_MARGIN",
            "FENCE_RADIUS",
            "FENCE_TOTAL",
            "FENCE_AUTOENABLE",
            "FENCE_RET_RALLY",
            "FENCE_RET_ALT",
            "FENCE_OPTIONS",
        )
        print("  defaults:", {n: v.param(n, 2) for n in names})
        # a polygon that does not contain home
        away = [(1000, -500), (3000, -500), (3000, 500), (1000, 500)]
        ack, _ = v.upload(fence_items(away), mission_type=mav.MAV_MISSION_TYPE_FENCE)
        print(f"  upload inclusion polygon (4 vertices, home outside): {ack}; FENCE_TOTAL {v.param('FENCE_TOTAL')}")
        n_t = len(v.texts)
        r = v.command(mav.MAV_CMD_DO_FENCE_ENABLE, 1)
        print(f"  MAV_CMD_DO_FENCE_ENABLE 1: ACK {ACK_NAME.get(r, r)}; FENCE_ENABLE {v.param('FENCE_ENABLE')}")
        v.sleep_sim(3)
        r = v.arm()
        v.sleep_sim(1)
        print(f"  arm while outside the enabled fence: {ACK_NAME.get(r, r)}; texts {fmt_texts(v.texts[n_t:])}")
        print(f"  FENCE_STATUS messages so far: {len(v.fence)}" + (f", last {v.fence[-1][1]}" if v.fence else ""))
        r = v.command(mav.MAV_CMD_DO_FENCE_ENABLE, 0)
        print(f"  MAV_CMD_DO_FENCE_ENABLE 0: ACK {ACK_NAME.get(r, r)}; FENCE_ENABLE {v.param('FENCE_ENABLE')}")
        # a polygon around home, 2.4 km east; a waypoint outside it
        box = [(-600, -600), (1800, -600), (1800, 600), (-600, 600)]
        ack, _ = v.upload(fence_items(box), mission_type=mav.MAV_MISSION_TYPE_FENCE)
        print(f"  upload polygon around home (x -600..1800, y -600..600): {ack}")
        print(f"  PARAM_SET FENCE_ENABLE 1 -> {v.param_set('FENCE_ENABLE', 1)}")
        wps = [(1200, 0), (3000, 0)]
        items = mission(wps, loiter=(3500, 0))
        up = v.upload(items)[0]
        n_t = len(v.texts)
        r = v.arm()
        m = v.set_mode(10)
        t_auto = v.t
        print(f"  mission upload {up}; arm inside the fence: {ACK_NAME.get(r, r)}; AUTO {ACK_NAME.get(m, m)}")
        n_mode = len(v.mode_log)
        v.wait(lambda: v.mode == 11 or (v.pos and v.pos[1] > 3500), 250)
        t_b = v.t
        v.sleep_sim(200)
        bx = [p for p in v.track if p[0] >= t_auto and p[1] > 1800]
        print(f"  breach: first position east of the fence (x>1800) at sim +{bx[0][0] - t_auto:.1f} s" if bx else "")
        print(
            f"  mode changes: {[(round(t - t_auto, 1), MODES.get(md, md), arm) for t, md, arm in v.mode_log[n_mode:]]}"
        )
        print(f"  texts: {fmt_texts(v.texts[n_t:], t_auto)}")
        fs = [
            (
                round(t - t_auto, 1),
                f.breach_status,
                f.breach_count,
                f.breach_type,
                f.breach_time,
                getattr(f, "breach_mitigation", None),
            )
            for t, f in v.fence
            if t >= t_auto
        ]
        changes = [fs[i] for i in range(len(fs)) if i == 0 or fs[i][1:4] != fs[i - 1][1:4]]
        print(
            f"  FENCE_STATUS {len(fs)} messages (~{len(fs) / max(1e-9, v.t - t_auto):.2f}/s); changes "
            f"(t, breach_status, count, type, breach_time ms, mitigation): {changes}"
        )
        xs = [p for p in v.track if p[0] >= t_b]
        if xs:
            print(
                f"  after the breach: x max {max(p[1] for p in xs):.0f} m, last position ({xs[-1][1]:.0f},"
                f"{xs[-1][2]:.0f}) alt {xs[-1][3]:.0f} m, {math.hypot(xs[-1][1], xs[-1][2]):.0f} m from home, "
                f"distance from home over the last 30 s "
                f"{min(math.hypot(p[1], p[2]) for p in xs if p[0] > v.t - 30):.0f}.."
                f"{max(math.hypot(p[1], p[2]) for p in xs if p[0] > v.t - 30):.0f} m; mode {MODES.get(v.mode)}"
            )
            c = centre(v, 40)
            rr = [math.hypot(p[1] - c[0], p[2] - c[1]) for p in xs if p[0] > v.t - 40]
            print(
                f"  200 s after the breach: circling around ({c[0]:.0f},{c[1]:.0f}), radius {min(rr):.0f}..{max(rr):.0f}"
                f" m, {math.hypot(*c):.0f} m from home; track every 10 s: "
                f"{[(round(p[0] - t_b), round(p[1]), round(p[2]), round(p[3])) for p in xs[::100]]}"
            )
    finally:
        v.close()


def sec_rtl(args):
    print("== (f) RTL and LOITER")
    v = Vehicle(args.speedup)
    try:
        items = mission([(2000, 0), (3000, 0)], loiter=(4000, 0))
        up, a, m = fly_start(v, items)
        print(
            f"  RTL_ALTITUDE {v.param('RTL_ALTITUDE')}, RTL_RADIUS {v.param('RTL_RADIUS')}, WP_LOITER_RAD "
            f"{v.param('WP_LOITER_RAD')}, RTL_AUTOLAND {v.param('RTL_AUTOLAND')}"
        )
        v.wait(lambda: any(r[1] == 3 for r in v.reached), 300)
        t0 = v.t
        p0 = v.pos
        r = v.set_mode(11)
        v.sleep_sim(1)
        print(
            f"  DO_SET_MODE 11 at ({p0[1]:.0f},{p0[2]:.0f}) alt {p0[3]:.0f} m, {math.hypot(p0[1], p0[2]):.0f} m "
            f"from home: ACK {ACK_NAME.get(r, r)}; mode {MODES.get(v.mode)}; MISSION_CURRENT {v.current}"
        )
        v.wait(lambda: v.dist_home() < 300, 300)
        t_h = v.t
        print(f"  within 300 m of home after {t_h - t0:.1f} s")
        v.sleep_sim(80)
        last = [p for p in v.track if p[0] > v.t - 40]
        alts = [p[3] for p in v.track if t0 <= p[0]]
        print(
            f"  RTL: altitude from {min(alts):.0f} to {max(alts):.0f} m (last 40 s {min(p[3] for p in last):.0f}.."
            f"{max(p[3] for p in last):.0f}); distance from home last 40 s "
            f"{min(math.hypot(p[1], p[2]) for p in last):.0f}..{max(math.hypot(p[1], p[2]) for p in last):.0f} m; "
            f"mode {MODES.get(v.mode)}; texts {fmt_texts(v.texts, t0)}"
        )
        r = v.set_mode(10)
        v.sleep_sim(10)
        cur_auto = v.current
        v.wait(lambda: v.dist_home() > 800, 100)
        rtl_alt = v.param_set("RTL_ALTITUDE", 150)
        t0 = v.t
        r2 = v.command(mav.MAV_CMD_NAV_RETURN_TO_LAUNCH)
        v.sleep_sim(40)
        seg = [p for p in v.track if p[0] >= t0]
        print(
            f"  back to AUTO {ACK_NAME.get(r, r)} (MISSION_CURRENT {cur_auto}); at {seg[0][1]:.0f} m east, "
            f"RTL_ALTITUDE set to {rtl_alt}, MAV_CMD_NAV_RETURN_TO_LAUNCH: ACK {ACK_NAME.get(r2, r2)}, mode "
            f"{MODES.get(v.mode)}; altitude after 10/20/40 s: "
            f"{[round(next(p[3] for p in seg if p[0] >= t0 + dt)) for dt in (10, 20, 39)]} m; distance from "
            f"home {seg[0][1]:.0f} -> {v.dist_home():.0f} m"
        )
        v.param_set("RTL_ALTITUDE", 100)
        r = v.set_mode(10)
        v.wait(lambda: v.dist_home() > 1200, 200)
        p0 = v.pos
        t0 = v.t
        r = v.set_mode(12)
        v.sleep_sim(80)
        last = [p for p in v.track if p[0] > v.t - 40]
        cx = sum(p[1] for p in last) / len(last)
        cy = sum(p[2] for p in last) / len(last)
        print(
            f"  DO_SET_MODE 12 (LOITER) at ({p0[1]:.0f},{p0[2]:.0f}) course {bearing(p0[4], p0[5]):.0f}: ACK "
            f"{ACK_NAME.get(r, r)}; mode {MODES.get(v.mode)}; circle centre ~({cx:.0f},{cy:.0f}), "
            f"{math.hypot(cx - p0[1], cy - p0[2]):.0f} m from where it switched; radius "
            f"{min(math.hypot(p[1] - cx, p[2] - cy) for p in last):.0f}..{max(math.hypot(p[1] - cx, p[2] - cy) for p in last):.0f} m;"
            f" alt {min(p[3] for p in last):.0f}..{max(p[3] for p in last):.0f} m"
        )
    finally:
        v.close()


SECTIONS = {
    "startup": sec_startup,
    "params": sec_params,
    "flight": sec_flight,
    "updates": sec_updates,
    "fence": sec_fence,
    "rtl": sec_rtl,
}


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("sections", nargs="*", default=[], help=f"which to run (default all): {', '.join(SECTIONS)}")
    ap.add_argument("--speedup", type=float, default=10.0, help="SITL speed-up (default 10)")
    args = ap.parse_args(argv)
    bad = [s for s in args.sections if s not in SECTIONS]
    if bad:
        ap.error(f"unknown section(s) {bad}; choose from {list(SECTIONS)}")
    reason = missing_reason()
    if reason:
        print(reason, file=sys.stderr)
        return 2
    for name in args.sections or list(SECTIONS):
        t = time.monotonic()
        SECTIONS[name](args)
        print(f"   ({name}: {time.monotonic() - t:.0f} s wall)\n", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
