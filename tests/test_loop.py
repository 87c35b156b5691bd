"""The fixed-rate control loop on a real driver (dynamixel_sdk) against the emulator."""

from __future__ import annotations

import math
import os
import select
import signal
import subprocess
import sys
import textwrap
import time
from collections.abc import Iterator

import numpy as np
import pytest

from animaface.calibration.profile import HeadProfile, parse_profile
from animaface.controller.bus.dynamixel import DynamixelBus
from animaface.controller.loop import ControlLoop, trajectory_source
from animaface.sim.emulator import Emulator

NAMES = ("jaw", "lip", "corner", "cheek")


def head(port: str) -> HeadProfile:
    return parse_profile({
        "name": "loop_head",
        "bus": {"kind": "dynamixel", "port": port, "baud": 1_000_000, "protocol": "2.0", "timeout_ms": 20},
        "servos": [{"name": n, "id": i + 1, "model": "XL330-M288", "neutral_deg": 0, "min_deg": -20, "max_deg": 20,
                    "max_speed_dps": 600, "max_accel_dps2": 10000,
                    "latency": {"dead_time_s": 0.01, "time_constant_s": 0.03}} for i, n in enumerate(NAMES)],
    }, "test")


@pytest.fixture()
def emu() -> Iterator[Emulator]:
    with Emulator.with_servos("dynamixel", [1, 2, 3, 4], "XL330-M288", baud=1_000_000) as e:
        yield e


def sine(t: float) -> dict[str, float]:
    return {n: 10.0 * math.sin(2 * math.pi * 1.5 * t + i) for i, n in enumerate(NAMES)}


def test_loop_runs_at_rate_and_reads_state(emu: Emulator) -> None:
    bus = DynamixelBus(head(emu.port), retries=2, latency_timer_ms=10.0, cycle_budget_s=0.008)
    bus.connect()
    bus.set_torque(True)
    seen: list[float] = []
    loop = ControlLoop(bus, sine, rate_hz=100, read_every=2, on_state=lambda t, s: seen.append(s["jaw"].position_deg))
    stats = loop.run(duration_s=1.0).summary()
    assert 90 <= stats["cycles"] <= 101
    assert stats["achieved_hz"] == pytest.approx(100, rel=0.1)
    assert len(seen) == pytest.approx(stats["cycles"] / 2, abs=1)
    assert max(abs(x) for x in seen) > 5  # the servo really moved
    # safe shutdown after the run: neutral goal, torque off
    assert emu.servo(1).get_register("torque_enable") == 0
    assert emu.servo(1).get_register("goal_position") == 2048


def test_loop_keeps_driving_when_a_servo_goes_silent(emu: Emulator) -> None:
    # allowance 2·2+1 = 5 ms: a probe of the silent servo fits the 8 ms cycle budget
    bus = DynamixelBus(head(emu.port), retries=1, latency_timer_ms=2.0, cycle_budget_s=0.008, probe_interval_s=0.05)
    bus.connect()
    bus.set_torque(True)
    faulted: list[bool] = []
    loop = ControlLoop(bus, sine, rate_hz=100, on_state=lambda t, s: faulted.append(s["corner"].faulted))
    emu.set_silent(3)
    stats = loop.run(duration_s=0.5, shutdown=False)
    assert any(faulted) and stats.cycles >= 40
    assert emu.servo(1).get_register("goal_position") != 2048  # the others are still driven
    emu.set_silent(3, False)
    faulted.clear()
    ControlLoop(bus, sine, rate_hz=100, on_state=lambda t, s: faulted.append(s["corner"].faulted)).run(duration_s=0.4)
    assert faulted[-1] is False  # picked up again


def test_trajectory_source_plays_rows_then_ends() -> None:
    times = np.array([-0.05, 0.0, 0.05, 0.1])
    angles = np.arange(8, dtype=float).reshape(4, 2)
    src = trajectory_source(times, ("a", "b"), angles)
    assert src(0.0) == {"a": 0.0, "b": 1.0}
    assert src(0.06) == {"a": 2.0, "b": 3.0}
    assert src(0.16) is None


@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGINT])
def test_signal_stops_the_loop_safely_within_200ms(emu: Emulator, sig: signal.Signals) -> None:
    code = textwrap.dedent(f"""
        import math, sys, time
        from animaface.calibration.profile import parse_profile
        from animaface.controller.bus.dynamixel import DynamixelBus
        from animaface.controller.loop import ControlLoop, stop_on_signals
        sys.path.insert(0, {os.path.dirname(__file__)!r})
        from test_loop import head, sine
        bus = DynamixelBus(head({emu.port!r}), retries=2, latency_timer_ms=10.0, shutdown_settle_s=0.1)
        bus.connect(); bus.set_torque(True)
        loop = ControlLoop(bus, sine, rate_hz=100)
        with stop_on_signals(loop):
            print("running", flush=True)
            loop.run(duration_s=30)
        print("stopped", time.monotonic(), flush=True)
    """)
    proc = subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.PIPE, text=True)

    def next_line(timeout_s: float = 15.0) -> str:  # a loop that never stops fails here instead of hanging
        assert proc.stdout is not None
        ready, _, _ = select.select([proc.stdout], [], [], timeout_s)
        assert ready, f"the loop process printed nothing for {timeout_s:g} s"
        return proc.stdout.readline()

    try:
        assert next_line().strip() == "running"
        time.sleep(0.3)
        assert emu.servo(1).get_register("torque_enable") == 1
        sent = time.monotonic()
        proc.send_signal(sig)
        line = next_line().split()
        assert line[0] == "stopped"
        assert float(line[1]) - sent < 0.2
        assert proc.wait(timeout=10) == 0
    finally:
        proc.kill()
    for sid in (1, 2, 3, 4):
        assert emu.servo(sid).get_register("torque_enable") == 0
        assert emu.servo(sid).get_register("goal_position") == 2048


def test_the_signal_handler_takes_no_lock() -> None:
    """A handler runs on the main thread, maybe inside the loop's Event.wait, which holds the
    event's lock at moments: a handler that waited for that lock would hang the loop with torque
    on (it did, once in a full test run). Hold the lock and call the handler from another thread:
    it must return at once."""
    import threading

    from animaface.controller.loop import stop_on_signals

    loop = ControlLoop(bus=None, source=sine)  # type: ignore[arg-type]  # never run: only stopped
    with stop_on_signals(loop):
        handler = signal.getsignal(signal.SIGTERM)
        assert callable(handler)
        with loop.stop_event._cond:  # type: ignore[attr-defined]  # CPython's Event: a Condition over a Lock
            caller = threading.Thread(target=handler, args=(signal.SIGTERM, None), daemon=True)
            caller.start()
            caller.join(timeout=2.0)
            returned = not caller.is_alive()
        caller.join()
    assert returned, "the signal handler waited for the stop event's lock"
    assert loop.stop_signal == signal.SIGTERM


@pytest.mark.parametrize("protocol", ["dynamixel", "feetech"])
def test_bench_bus_reports_rate_and_wire_bound(protocol: str) -> None:
    from animaface.controller.bus.bench import bench_bus

    out = bench_bus(protocol, 4, seconds=0.5)
    assert out["cycles"] > 30 and out["wire_time_bound_ms"] > 0
    assert {"cycle_ms_p50", "cycle_ms_p99", "cycle_ms_max", "deadline_misses", "achieved_hz"} <= set(out)
    # the bound is a lower bound: no cycle can beat the wire
    assert out["cycle_ms_p50"] >= out["wire_time_bound_ms"]
