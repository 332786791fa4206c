"""Smoke test of the control-loop benchmark (benchmarks/bus.py): correct values only, never timing.

The wire-limited rate follows from the packet sizes (worked out by hand from
SERVOS.md); a short run per vendor at 100 Hz over the virtual bus produces
ticks, Return Delay Time 0 on every servo, and packet sizes that match the
bytes the bus counted; the breakdown's parts add up.
"""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from benchmarks import bus as bench
from benchmarks import bus_report
from benchmarks.jsonfile import write_json

# A starved machine may make the driver give up on a reply (after its retries): that is load, not a
# wrong value, so a cell may end on a CommError; any other error fails the test.
TOLERATED = ("CommError", "short reply")


def test_wire_limited_rate_from_packet_sizes() -> None:
    # Dynamixel 2.0, 6 servos, Goal Position (4 bytes) and Present Position (4 bytes):
    # sync write 14 + 6 * 5 = 44, sync read request 14 + 6 = 20, replies 6 * (11 + 4) = 90.
    dxl = bench.packet_sizes("dynamixel", 6, 4, 4)
    assert (dxl.sync_write, dxl.read_request, dxl.read_replies, dxl.total) == (44, 20, 90, 154)
    assert dxl.wire_time(1_000_000) == pytest.approx(1.54e-3)
    assert dxl.wire_hz(1_000_000) == pytest.approx(1e6 / 1540)  # 649.35 Hz
    # fast sync read: one reply of 8 + 6 * (4 + 4) = 56 bytes
    assert bench.packet_sizes("dynamixel", 6, 4, 4, fast_read=True).read_replies == 56
    # Feetech STS, 6 servos, Goal Position (2) and a 10-byte state block:
    # sync write 8 + 6 * 3 = 26, request 8 + 6 = 14, replies 6 * (6 + 10) = 96: 136 bytes, 735.3 Hz.
    sts = bench.packet_sizes("feetech", 6, 2, 10)
    assert (sts.sync_write, sts.read_request, sts.read_replies, sts.total) == (26, 14, 96, 136)
    assert sts.wire_hz(1_000_000) == pytest.approx(1e6 / 1360)
    assert sts.wire_hz(500_000) == pytest.approx(sts.wire_hz(1_000_000) / 2)
    with pytest.raises(ValueError, match="no fast sync read"):
        bench.packet_sizes("feetech", 6, 2, 10, fast_read=True)


@pytest.mark.parametrize("vendor", ["dynamixel", "feetech"])
def test_loop_at_100_hz_over_the_virtual_bus(vendor: str, tmp_path) -> None:
    r = bench.run_vendor(vendor, seconds=0.5, rates=(100.0,), flat_out=False, breakdown=False)
    s = r.sizes
    assert (r.arm, r.baud, s.servos) == (bench.ARMS[vendor], 1_000_000, 6)
    # what the driver wrote in one tick, and what the bus counted per tick, is what the formulas say
    assert r.sent_packets == [s.sync_write, s.read_request]
    assert r.counted_in_per_tick == s.sync_write + s.read_request
    assert r.counted_out_per_tick == s.read_replies
    assert s.write_data == (4 if vendor == "dynamixel" else 2)  # Goal Position
    assert r.wire_hz == pytest.approx(1e6 / (10 * s.total))
    assert r.return_delay == [0] * 6 and r.latency_timer_ms is None

    (cell,) = r.cells
    assert (cell.mode, cell.link, cell.wire_timing, cell.rate_hz) == ("loop", "sim.bus", True, 100.0)
    assert cell.error is None or cell.error.startswith(TOLERATED), cell.error
    assert cell.ticks > 0 and cell.overruns is not None and cell.overruns >= 0
    assert cell.achieved_hz > 0 and cell.ratio == pytest.approx(cell.achieved_hz / r.wire_hz)
    assert 0 < cell.period_p50 <= cell.period_p99 <= cell.period_max
    assert cell.cpu_per_tick > 0 and math.isfinite(cell.peer_cpu_per_tick)

    machine = bench.machine_info()
    text = bus_report.format_report(machine, [r], 0.5)
    assert vendor in text and f"{s.total} B" in text and r.verdict in text
    path = tmp_path / "bus.json"
    write_json(path, bus_report.to_json(machine, [r], 0.5))
    saved = json.loads(path.read_text(), parse_constant=_not_json)  # strict JSON: no NaN for what was not measured
    assert saved["results"][0]["sizes"]["total"] == s.total
    assert saved["results"][0]["cells"][0]["ticks"] == cell.ticks
    assert saved["machine"]["cores"] >= 1


def _not_json(name: str) -> None:
    raise ValueError(f"{name} is not JSON")


def test_benchmark_json_is_strict_with_null_for_what_was_not_measured(tmp_path) -> None:
    doc = {"a": math.nan, "b": [1.5, math.inf, np.float64(2.0)], "c": np.array([np.nan, 3.0]), "d": "x", "e": 4}
    write_json(tmp_path / "r.json", doc)
    assert json.loads((tmp_path / "r.json").read_text(), parse_constant=_not_json) == {
        "a": None, "b": [1.5, None, 2.0], "c": [None, 3.0], "d": "x", "e": 4}


@pytest.mark.parametrize("vendor", ["dynamixel", "feetech"])
def test_breakdown_parts_add_up(vendor: str) -> None:
    """Every cell of the breakdown runs (the in-memory port's replayed replies pass the driver's checks,
    the Dynamixel stale-reply check included) and the parts add up."""
    r = bench.run_vendor(vendor, seconds=0.2, rates=(), breakdown=True)
    kinds = {(c.mode, c.link, c.wire_timing) for c in r.cells}
    assert kinds == {
        ("loop", "sim.bus", True), ("driver", "sim.bus", True), ("raw", "sim.bus", True),
        ("raw spin", "sim.bus", True), ("loop", "sim.bus", False), ("driver", "memory", None),
        ("loop", "memory", None), ("raw", "sim.bus", False), ("raw", "bare pty", None),
    }
    assert all(c.ticks > 1 for c in r.cells), [(c.mode, c.link, c.ticks, c.error) for c in r.cells]
    assert all(c.error is None or c.error.startswith(TOLERATED) for c in r.cells), [c.error for c in r.cells]
    b = r.breakdown
    parts = ("controller", "sdk_driver", "pty", "emulator", "wire_added", "spin")
    assert b["sum"] == pytest.approx(sum(b[k] for k in parts))
    assert b["measured"] == pytest.approx(b["sum"] + b["rest"])
    assert b["wire_formula"] == pytest.approx(r.sizes.wire_time(r.baud))
    assert r.verdict.startswith(("goal met", "goal NOT met"))
