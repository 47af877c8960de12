"""Messages per wall second a vehicle sends, by type: `python -m testing.stream_rates --speedup 160`.

Starts one sim_vehicle (port 0), talks to it once (so it sends to us), counts what arrives over
--seconds of wall time and prints one line per message type, and the vehicle's CPU (Linux /proc). Extra sim_vehicle options go after
`--`, e.g. `-- --position-rate-hz 0.625 --attitude-rate-hz 0`.
"""

from __future__ import annotations

import argparse
import os
import time
from collections import Counter

from mission_io.link import Link
from sim_vehicle.launch import spawn_vehicle


def _cpu_s(pid: int) -> float:
    with open(f"/proc/{pid}/stat") as f:
        fields = f.read().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def main() -> None:
    p = argparse.ArgumentParser(prog="python -m testing.stream_rates")
    p.add_argument("--speedup", type=float, default=160.0)
    p.add_argument("--seconds", type=float, default=5.0)
    p.add_argument("extra", nargs="*", help="sim_vehicle options (after --)")
    args = p.parse_args()
    with spawn_vehicle(sysid=1, lat_deg=21.5, lon_deg=-158.0, speedup=args.speedup, extra_args=args.extra) as v:
        link = Link(v.url)
        try:
            link.wait_heartbeat(1, timeout_s=10.0)
            counts: Counter[str] = Counter()
            start, cpu0 = time.monotonic(), _cpu_s(v.pid)
            end = start + args.seconds
            next_beat = 0.0
            while (now := time.monotonic()) < end:
                if now >= next_beat:
                    link.send_heartbeat()
                    next_beat = now + 1.0
                counts.update(m.get_type() for m in link.recv(0.05))
            wall_s, cpu_s = time.monotonic() - start, _cpu_s(v.pid) - cpu0
        finally:
            link.close()
    options = " ".join(args.extra) or "(defaults)"
    print(f"speedup {args.speedup:g}, {wall_s:.1f} s wall, vehicle CPU {100 * cpu_s / wall_s:.0f} %, options {options}")
    for kind, n in sorted(counts.items()):
        print(f"  {kind:<22} {n / wall_s:8.1f} /s")


if __name__ == "__main__":
    main()
