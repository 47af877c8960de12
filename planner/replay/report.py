"""`planner replay`'s report: the text summary of one log, the comparison of two, and the
command that prints them and writes the plot, the JSON and the exports (planner/cli.py parses)."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

from decsmu_base.text import plural
from planner.errors import PlannerError
from planner.outputs import check_not_input, check_output_path, write_json
from planner.replay.analysis import Cut, ReplaySummary, replay
from planner.replay.export import export_csv, export_geojson, export_missions, export_tlog, recover
from planner.replay.plot import plot_compare, plot_replay

__all__ = ["compare_text", "run_cli", "summary_text"]


def _pct(x: float | None) -> str:
    return "-" if x is None else f"{100 * x:.2f} %"


def _latlon(p: tuple[float, float] | None) -> str:
    return "-" if p is None else f"{p[0]:.6f}, {p[1]:.6f}"


def _sampled(n: int, k: int = 10) -> list[int]:
    """About k indices spread over 0..n-1, always the last."""
    if n <= k:
        return list(range(n))
    return sorted({round(i * (n - 1) / (k - 1)) for i in range(k)})


def _stage_list(stages: list[int]) -> str:
    """[1, 2, 3, 7] -> 'stages 1-3, 7'."""
    runs: list[list[int]] = []
    for k in stages:
        if runs and k == runs[-1][1] + 1:
            runs[-1][1] = k
        else:
            runs.append([k, k])
    text = ", ".join(f"{a}" if a == b else f"{a}-{b}" for a, b in runs)
    return f"stage{'s' if len(stages) != 1 else ''} {text}"


def summary_text(s: ReplaySummary) -> str:
    size = Path(s.path).stat().st_size
    lines = [f"log            {s.path} ({size / 1e6:.1f} MB, {plural(s.messages_read, 'message')})"]
    if s.complete is None:
        lines.append("               read up to the cut only")
        if s.damage:
            lines.append(f"DAMAGED        {s.damage}")
    elif not s.complete:
        lines.append(f"DAMAGED        {s.damage}")
        lines.append(
            f"               recovered {plural(s.messages_read, 'message')} from every readable chunk; analysing those"
        )
    lines.append(f"map            {s.map_name} ({s.map_source}), {s.mission_cells} mission cells")
    start_s, end_s = (s.window_start_ns - s.start_ns) / 1e9, (s.window_end_ns - s.start_ns) / 1e9
    simulated = f" ({s.duration_s * s.speedup:.0f} s simulated at speed-up {s.speedup:g})" if s.speedup else ""
    lines.append(
        f"duration       {s.duration_s:.1f} s of wall time{simulated}, from {start_s:.1f} s to {end_s:.1f} s of the log"
    )
    lines.append(f"vehicles       {len(s.vehicles)}")
    lines.append(
        f"  {'sysid':>5}  {'link':<10} {'messages':>8} {'rate/s':>7} {'positions':>9} {'pos/s':>6}  "
        f"{'first position (lat, lon)':<25}  last position (lat, lon)"
    )
    for _, v in sorted(s.vehicles.items()):
        lines.append(
            f"  {v.sysid:>5}  {v.link:<10} {v.messages:>8} {v.rate_hz:>7.1f} {v.positions:>9} {v.position_rate_hz:>6.1f}  "
            f"{_latlon(v.first_position):<25}  {_latlon(v.last_position)}"
        )
    if s.max_outside_map_m is not None:
        per_vehicle = ", ".join(f"{v.sysid}: {v.max_outside_map_m:.1f}" for _, v in sorted(s.vehicles.items()))
        lines.append(
            f"outside map    max {s.max_outside_map_m:.1f} m beyond the raster's edge (per sysid, m: {per_vehicle})"
        )
    of = f" of {s.stages_planned}" if s.stages_planned else ""
    lines.append(f"stages         {s.stage_numbers[-1] if s.stage_numbers else 0}{of}")
    planner_final = s.planner_summary.get("coverage") if s.planner_summary else None
    stages_same = sum(a == b for a, b in zip(s.coverage_per_stage, s.planner_coverage_per_stage))
    verdict = "agree exactly" if s.coverage_agrees else "DISAGREE"
    lines.append(
        f"coverage       {_pct(s.coverage)} from {s.positions_marked} reported positions; "
        f"planner {_pct(planner_final)}; per stage {stages_same}/{len(s.coverage_per_stage)} equal: {verdict}"
    )
    if s.coverage_per_stage:
        picks = _sampled(len(s.coverage_per_stage))
        lines.append("  stage        " + " ".join(f"{s.stage_numbers[i]:>6}" for i in picks))
        lines.append("  replay %     " + " ".join(f"{100 * s.coverage_per_stage[i]:>6.2f}" for i in picks))
        lines.append("  planner %    " + " ".join(f"{100 * s.planner_coverage_per_stage[i]:>6.2f}" for i in picks))
    planner_turns = s.planner_summary.get("turns_per_uav") if s.planner_summary else None
    turns_note = (
        ""
        if planner_turns is None
        else (
            "; planner: the same"
            if planner_turns == s.turns_per_uav
            else f"; planner: {' '.join(map(str, planner_turns))}"
        )
    )
    lines.append(f"turns per UAV  {' '.join(map(str, s.turns_per_uav))}{turns_note}")
    latency = f"; upload median {1000 * float(np.median(s.upload_latency_s)):.1f} ms" if s.upload_latency_s else ""
    lines.append(
        f"missions       {s.uploads} uploaded, {plural(s.upload_retries, 'retry')}, {s.upload_failures} failed{latency}"
    )
    rejected = (s.planner_summary or {}).get("frames_rejected") or {}
    if rejected or (s.planner_summary or {}).get("signing"):
        refused = ", ".join(f"{n} {why}" for why, n in sorted(rejected.items())) or "none"
        on = " (signing on)" if (s.planner_summary or {}).get("signing") else " (signing off)"
        lines.append(f"frames refused {refused}{on}: not in the log, counted by serve")
    if s.gaps_s:
        gaps = np.asarray(s.gaps_s)
        lines.append(
            f"gaps           median {np.median(gaps):.2f} s, max {gaps.max():.2f} s (simulated), "
            f"{np.count_nonzero(gaps > 0)} of {len(gaps)} stage changes waited for their mission"
        )
    if s.vehicles_lost:
        rejoined = f", {s.vehicles_rejoined} rejoined" if s.vehicles_rejoined else ""
        lines.append(f"vehicles lost  {s.vehicles_lost} (sysid {' '.join(map(str, s.vehicles_lost_sysids))}){rejoined}")
    if s.positions_refused:
        lines.append(
            f"refused        {plural(s.positions_refused, 'position')} the vehicle could not have flown to: not used"
        )
    for note in s.stages_not_rebuilt:
        lines.append(f"not rebuilt    {_stage_list(note['stages'])}: {note['why']}")
    for name, (ours, theirs) in s.counters_disagree.items():
        lines.append(f"DISAGREE       {name}: {ours} from the events, {theirs} in the planner's summary")
    lines.append("lost packets   (MAVLink sequence gaps of received frames, as mavloss counts them)")
    for _, st in sorted(s.streams.items()):
        lines.append(
            f"  {st.link:<10} {st.sysid:>3}/{st.compid:<3} {st.lost:>6} lost of {st.received + st.lost:>7} ({st.loss_pct:.2f} %)"
        )
    return "\n".join(lines)


def compare_text(a: ReplaySummary, b: ReplaySummary) -> str:
    n = max(len(a.coverage_per_stage), len(b.coverage_per_stage))
    lines = [
        f"A  {a.path}: {a.map_name}, {plural(len(a.vehicles), 'vehicle')}, {plural(len(a.coverage_per_stage), 'stage')}",
        f"B  {b.path}: {b.map_name}, {plural(len(b.vehicles), 'vehicle')}, {plural(len(b.coverage_per_stage), 'stage')}",
        f"{'stage':>6} {'A %':>8} {'B %':>8} {'B - A':>8}",
    ]

    def at(s: ReplaySummary, i: int) -> float | None:
        return s.coverage_per_stage[i] if i < len(s.coverage_per_stage) else None

    for i in _sampled(n):
        ca, cb = at(a, i), at(b, i)
        diff = f"{100 * (cb - ca):>+8.2f}" if ca is not None and cb is not None else f"{'-':>8}"
        lines.append(
            f"{i + 1:>6} {'-' if ca is None else f'{100 * ca:.2f}':>8} {'-' if cb is None else f'{100 * cb:.2f}':>8} {diff}"
        )
    lines.append(
        f"{'final':>6} {100 * a.coverage:>8.2f} {100 * b.coverage:>8.2f} {100 * (b.coverage - a.coverage):>+8.2f}"
    )
    lines.append(
        f"turns per UAV   A {' '.join(map(str, a.turns_per_uav))} (total {sum(a.turns_per_uav)}); "
        f"B {' '.join(map(str, b.turns_per_uav))} (total {sum(b.turns_per_uav)})"
    )
    lines.append(
        f"missions        A {a.uploads} uploaded, {plural(a.upload_retries, 'retry')}; B {b.uploads} uploaded, "
        f"{plural(b.upload_retries, 'retry')}"
    )
    return "\n".join(lines)


def run_cli(args: argparse.Namespace) -> int:
    """`planner replay` (planner/cli.py parses; this does the work)."""
    logs: list[str] = args.logs
    if args.recover:
        if len(logs) != 2:
            raise PlannerError("--recover takes IN OUT: the damaged log and the MCAP file to write")
        print(recover(logs[0], logs[1]))
        return 0
    if len(logs) > 2:
        raise PlannerError(f"replay takes one log, or two to compare, not {len(logs)}")
    check_output_path(args.plot, option="--plot", suffix=".png")
    check_output_path(args.json, option="--json")
    check_output_path(args.geojson, option="--geojson")
    check_output_path(args.tlog, option="--tlog")
    for option in ("plot", "json", "geojson", "tlog"):
        check_not_input(getattr(args, option), logs, option=f"--{option}")
    if args.csv and Path(args.csv).exists() and not Path(args.csv).is_dir():
        raise PlannerError(f"--csv {args.csv}: exists and is not a folder")
    if args.export:
        from planner.study.export import check_export_dir

        check_export_dir(args.export)  # the file names are known once the log is read
    cut = Cut(args.at, args.from_s, args.to_s)
    exports = [flag for flag in ("csv", "geojson", "tlog", "export") if getattr(args, flag)]
    if len(logs) == 2:
        if exports:
            raise PlannerError(f"--{exports[0]} exports one log; compare two logs without it")
        a, b = (replay(p, cut) for p in logs)
        for s in (a, b):
            if s.complete is False:
                print(
                    f"{s.path}: DAMAGED ({s.damage}); recovered {plural(s.messages_read, 'message')}, comparing those"
                )
        print(compare_text(a, b))
        if args.plot:
            plot_compare(a, b, args.plot)
        if args.json:
            write_json(args.json, {"a": a.to_json(), "b": b.to_json()})
        return 0
    s = replay(logs[0], cut, keep_tracks=bool(args.plot or args.json or args.geojson or args.export))
    print(summary_text(s))
    if args.plot:
        plot_replay(s, args.plot)
        print(f"plot           {args.plot}")
    if args.json:
        write_json(args.json, s.to_json())
        print(f"json           {args.json}")
    if args.csv:
        rows = export_csv(s, args.csv, cut)
        print(f"csv            {args.csv}: {plural(len(rows), 'table')}, {plural(sum(rows.values()), 'row')}")
    if args.geojson:
        collection = export_geojson(s, args.geojson)
        print(f"geojson        {args.geojson}: {plural(len(collection['features']), 'feature')}")
    if args.tlog:
        print(f"tlog           {args.tlog}: {plural(export_tlog(s, args.tlog, cut), 'frame')}")
    if args.export:
        names, warnings = export_missions(s, args.export)
        print(f"export         {args.export}: {', '.join(names)} (the missions sent)")
        for line in warnings:
            print(f"planner: warning: --export: {line}", file=sys.stderr)
    return 0
