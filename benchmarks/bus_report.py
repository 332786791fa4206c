"""The control-loop benchmark's report: verdicts, the plain-text tables and the JSON (benchmarks/bus.py measures)."""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import asdict
from typing import TYPE_CHECKING, Any

import numpy as np

if TYPE_CHECKING:
    from benchmarks.bus import VendorResult

RATIO_GOAL = 0.9
LATE_GOAL = 0.2e-3  # [s] sim.bus answering after its wire model at most (median, raw replay, wire timing on)

PARTS = {
    "controller": "controller.loop (trajectory, tracking, history)",
    "sdk_driver": "SDK + driver, client side (packets, parsing, checks)",
    "pty": "pty round trip between two processes",
    "emulator": "sim.bus answering (parse, registers, goal log)",
    "wire_added": "what --wire-timing adds",
    "spin": "waiting for replies by polling (as the SDKs do), not blocking",
    "rest": "the rest (not explained by the parts)",
}


def verdict(r: VendorResult) -> str:
    """The one-paragraph verdict of a vendor's cells: the flat-out ratio against the goal and, if it is
    missed, the largest part of a tick besides the wire (from ``r.breakdown``)."""
    flat = r.cell("loop", "sim.bus", True)
    if flat is None or not math.isfinite(flat.ratio):
        return "flat out not measured"
    head = (f"flat out {flat.achieved_hz:.0f} Hz = {flat.ratio:.2f} x the wire-limited {r.wire_hz:.0f} Hz "
            f"(goal >= {RATIO_GOAL})")
    late = r.breakdown.get("late", math.nan)
    if math.isfinite(late):
        head += (f"; sim.bus answers {late * 1e3:.2f} ms (median) after its wire model "
                 f"(goal <= {LATE_GOAL * 1e3:.1f} ms: {'met' if late <= LATE_GOAL else 'NOT met'})")
    if flat.ratio >= RATIO_GOAL:
        return "goal met: " + head
    out = "goal NOT met: " + head
    b = r.breakdown
    parts = {k: b[k] for k in ("controller", "sdk_driver", "pty", "emulator", "spin", "rest")
             if math.isfinite(b.get(k, math.nan))}
    if parts:
        worst = max(parts, key=lambda k: parts[k])
        out += (f". A tick takes {flat.period_p50 * 1e3:.2f} ms (median) against {b['wire_formula'] * 1e3:.2f} ms "
                      f"of wire; the largest part besides the wire is {PARTS[worst]}: {parts[worst] * 1e3:.2f} ms")
    raw = r.cell("raw", "sim.bus", True)
    if raw is not None and math.isfinite(raw.ratio) and raw.ratio < RATIO_GOAL:
        out += f". The driver's bytes replayed with blocking reads reach {raw.ratio:.2f} x"
        out += (": sim.bus adds its own answer time to the wire time it models, so no client reaches the goal "
                      "over it here" if not late <= LATE_GOAL else
                      ", with sim.bus on time against its wire model: what is left is the servos' answer times and "
                      "the two processes' own time on the machine")
    loads = [c.other_load_cores for c in r.cells if math.isfinite(c.other_load_cores)]
    if loads and float(np.mean(loads)) > 0.25:
        out += f". Other processes kept {np.mean(loads):.2f} cores busy on average during these cells"
    return out


def _ms(x: float | None, digits: int = 2) -> str:
    return "-" if x is None or not math.isfinite(x) else f"{x * 1e3:.{digits}f}"


def _num(x: float | None, fmt: str) -> str:
    return "-" if x is None or not math.isfinite(x) else fmt.format(x)


def _table(rows: list[list[str]]) -> str:
    widths = [max(len(r[i]) for r in rows) for i in range(len(rows[0]))]
    lines = ["  ".join(c.ljust(w) for c, w in zip(r, widths)).rstrip() for r in rows]
    lines.insert(1, "  ".join("-" * w for w in widths))
    return "\n".join(lines)


def format_report(machine: dict[str, Any], results: Sequence[VendorResult], seconds: float) -> str:
    """The plain-text report: machine, packets and wire limit, every cell, the breakdown, the verdicts."""
    load = " / ".join(f"{x:.2f}" for x in machine["load_average"])
    out = [
        "armctl control-loop benchmark (benchmarks/bus.py)",
        f"machine: {machine['cpu']}, {machine['cores']} cores, load average {load} (1/5/15 min) at the start; "
        f"Python {machine['python']}; " + ", ".join(f"{k} {v}" for k, v in machine["versions"].items()),
        f"date {machine['date']}; commit {machine['commit']}; {seconds:g} s per cell",
        "bus: python -m armctl.sim.bus in its own process; Return Delay Time 0; no USB latency timer (pty) but in the "
        "cells marked USB (--usb-latency-ms)",
        "",
        "Packets per tick: sync write of Goal Position + sync read of the driver's state block",
    ]
    rows = [["vendor", "arm", "baud", "sync write", "read request", "replies", "total", "bus counted in + out",
             "wire time", "wire-limited", "RDT read back", "latency timer", "bus idle CPU"]]
    for r in results:
        s = r.sizes
        rows.append([r.vendor, r.arm, f"{r.baud:,}", f"{s.sync_write} B (X={s.write_data})", f"{s.read_request} B",
                     f"{s.servos} x {s.read_replies // s.servos} B (X={s.read_data})", f"{s.total} B",
                     f"{r.counted_in_per_tick:.1f} + {r.counted_out_per_tick:.1f} B", f"{_ms(s.wire_time(r.baud), 3)} ms",
                     f"{r.wire_hz:.1f} Hz", ",".join(map(str, sorted(set(r.return_delay)))),
                     "none" if r.latency_timer_ms is None else f"{r.latency_timer_ms} ms",
                     _num(r.bus_idle_cores, "{:.2f} cores")])
    out += [_table(rows), "", "Cells (loop = controller.loop.run streaming a joint move; flat out = never sleeps):"]
    rows = [["vendor", "mode", "over", "target", "ticks", "achieved", "x wire limit", "period p50/p99/max",
             "overruns", "client CPU/tick", "peer CPU/tick", "other load", "note"]]
    for r in results:
        for c in r.cells:
            error = c.error if c.error is None or len(c.error) <= 60 else c.error[:57] + "..."
            note = "; ".join(x for x in (f"{c.retries} retries" if c.retries else "", error) if x)
            rows.append([r.vendor, c.mode, c.label, "flat out" if c.rate_hz is None else f"{c.rate_hz:g} Hz",
                         str(c.ticks), _num(c.achieved_hz, "{:.1f} Hz"), _num(c.ratio, "{:.2f}"),
                         f"{_ms(c.period_p50)}/{_ms(c.period_p99)}/{_ms(c.period_max)} ms",
                         "-" if c.overruns is None else str(c.overruns), f"{_ms(c.cpu_per_tick, 3)} ms",
                         f"{_ms(c.peer_cpu_per_tick, 3)} ms", _num(c.other_load_cores, "{:.2f} cores"), note])
    out += [_table(rows), ""]
    shown = [r for r in results if r.breakdown]
    if shown:
        out.append("Where a flat-out tick goes (median periods of the cells above):")
        how = {"wire_formula": "packet sizes", "controller": "loop - driver, memory", "sdk_driver": "driver, memory",
               "pty": "raw, bare pty", "emulator": "raw wire off - bare pty", "wire_added": "raw wire on - raw wire off",
               "spin": "raw spin - raw, wire on", "sum": "", "measured": "loop flat out, wire on", "rest": "measured - sum",
               "answer_model": "6 x sim.bus MEAN_ANSWER_S", "late": "raw wire on - wire - answers - pty"}
        names = {"wire_formula": "wire time", "sum": "sum of the parts", "measured": "measured",
                 "answer_model": "servos' answer times (modelled, mean)", "late": "sim.bus after its wire model", **PARTS}
        rows = [["part", "from", *[r.vendor for r in shown]]]
        for k in ("wire_formula", "controller", "sdk_driver", "pty", "emulator", "wire_added", "spin", "sum", "measured",
                  "rest", "answer_model", "late"):
            rows.append([names[k], how[k], *[f"{_ms(r.breakdown.get(k), 3)} ms" for r in shown]])
        out += [_table(rows), ""]
    out += [f"{r.vendor}: {r.verdict}" for r in results]
    for r in results:
        usb = [c for c in r.cells if c.usb_latency_ms is not None]
        if usb:
            out.append(f"{r.vendor}: flat out through a USB adapter's latency timer: " + "; ".join(
                f"{c.usb_latency_ms:g} ms: {_num(c.achieved_hz, '{:.0f} Hz')} ({_num(c.ratio, '{:.2f}')} x wire)"
                for c in usb))
    if "load_average_end" in machine:
        out.append(f"load average at the end: {' / '.join(f'{x:.2f}' for x in machine['load_average_end'])}")
    return "\n".join(out)


def to_json(machine: dict[str, Any], results: Sequence[VendorResult], seconds: float) -> dict[str, Any]:
    """Every result as plain JSON data (non-finite numbers as null)."""
    def clean(x: Any) -> Any:
        if isinstance(x, float) and not math.isfinite(x):
            return None
        if isinstance(x, dict):
            return {k: clean(v) for k, v in x.items()}
        if isinstance(x, list):
            return [clean(v) for v in x]
        return x

    rows = []
    for r in results:
        d = asdict(r)
        d["sizes"].update(total=r.sizes.total, wire_time=r.sizes.wire_time(r.baud))
        rows.append(d)
    return clean({"machine": machine, "seconds_per_cell": seconds, "ratio_goal": RATIO_GOAL, "results": rows})
