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

from animaface.controller.profile import HeadProfile, parse_profile
from animaface.controller.bus.dynamixel import DynamixelBus
from animaface.controller.loop import ControlLoop, trajectory_source
from animaface.sim.emulator import Emulator

NAMES = ("jaw", "lip", "corner", "cheek")


def head(port: str) -> HeadProfile:
    return parse_profile({
        "name": "loop_head",
        "bus": {"kind": "dynamixel", "port": port, "baud": 1_000_000, "protocol": "2.0", "timeout_ms": 100},
        "servos": [{"name": n, "id": i + 1, "model": "XL330-M288", "neutral_deg": 0, "min_deg": -20, "max_deg": 20,
                    "max_speed_dps": 600, "max_accel_dps2": 10000,
                    "latency": {"dead_time_s": 0.01, "time_constant_s": 0.03}} for i, n in enumerate(NAMES)],
    }, "test")


@pytest.fixture()
def emu() -> Iterator[Emulator]:
    with Emulator.with_servos("dynamixel", [1, 2, 3, 4], "XL330-M288", baud=1_000_000) as e:
        yield e


# Waits far beyond what a busy machine makes an in-process emulator take; they cost nothing while
# the servos answer, and these tests never make one silent.
GENEROUS = dict(retries=2, latency_timer_ms=50.0, cycle_budget_s=0.5)


def sine(t: float) -> dict[str, float]:
    return {n: 10.0 * math.sin(2 * math.pi * 1.5 * t + i) for i, n in enumerate(NAMES)}


class FakeClock:
    """The loop's clock: time moves only when the loop waits (or a test says so)."""

    def __init__(self) -> None:
        self.t = 0.0

    def __call__(self) -> float:
        return self.t

    def wait(self, seconds: float) -> bool:
        self.t += max(0.0, seconds)
        return False


def test_loop_runs_every_cycle_and_reads_state(emu: Emulator) -> None:
    clock = FakeClock()
    bus = DynamixelBus(head(emu.port), **GENEROUS)
    bus.connect()
    bus.set_torque(True)
    seen: list[float] = []
    loop = ControlLoop(bus, sine, rate_hz=100, read_every=2, on_state=lambda t, s: seen.append(s["jaw"].position_deg),
                       clock=clock, wait=clock.wait)
    stats = loop.run(duration_s=1.0).summary()
    assert stats["cycles"] == 100 and stats["deadline_misses"] == 0 and stats["bus_errors"] == 0
    assert stats["achieved_hz"] == pytest.approx(100)
    assert len(seen) == 50
    assert emu.servo(1).get_register("goal_position") != 2048 or max(abs(x) for x in seen) > 0  # it was driven
    # safe shutdown after the run: neutral goal, torque off
    assert emu.servo(1).get_register("torque_enable") == 0
    assert emu.servo(1).get_register("goal_position") == 2048


def test_overruns_are_counted_and_missed_slots_skipped(emu: Emulator) -> None:
    clock = FakeClock()
    bus = DynamixelBus(head(emu.port), **GENEROUS)
    bus.connect()
    slow = {10: 0.025, 20: 0.0105}  # cycle 10 takes 2.5 periods, cycle 20 just over one

    def source(t: float) -> dict[str, float]:
        clock.t += slow.get(round(t * 100), 0.0)
        return sine(t)

    stats = ControlLoop(bus, source, rate_hz=100, clock=clock, wait=clock.wait).run(duration_s=0.5)
    assert stats.deadline_misses == 2
    # cycle 10 ends at 12.5 ms into the next period: slot 11 is skipped, slot 12 starts 5 ms late;
    # cycle 20 ends 0.5 ms into slot 21, which starts that late: nothing is made up in a burst
    assert stats.skipped_slots == 1
    assert stats.cycles == 50 - 1
    assert max(stats.lateness_s) == pytest.approx(0.005)
    assert stats.cycle_max_s == pytest.approx(0.025)


def test_loop_keeps_driving_when_a_servo_goes_silent(emu: Emulator) -> None:
    clock = FakeClock()
    bus = DynamixelBus(head(emu.port), retries=1, latency_timer_ms=2.0, cycle_budget_s=1.0, probe_interval_s=0.05)
    bus.connect()
    bus.set_torque(True)
    faulted: list[bool] = []
    loop = ControlLoop(bus, sine, rate_hz=100, on_state=lambda t, s: faulted.append(s["corner"].faulted),
                       clock=clock, wait=clock.wait)
    emu.set_silent(3)
    stats = loop.run(duration_s=0.2, shutdown=False)
    assert faulted[-1] and stats.cycles == 20 and stats.bus_errors == 0
    assert emu.servo(1).get_register("goal_position") != 2048  # the others are still driven
    emu.set_silent(3, False)
    give_up = time.monotonic() + 20.0  # the probes run on the machine's clock: a failure, not a hang

    def recovered(t: float, s: dict) -> None:
        if not s["corner"].faulted or time.monotonic() > give_up:
            again.stop()

    again = ControlLoop(bus, sine, rate_hz=100, on_state=recovered, clock=clock, wait=clock.wait)
    again.run(duration_s=1e6)
    assert bus.faulted == () and bus.stats["recovered"] >= 1  # picked up again by a probe


def test_trajectory_source_plays_rows_then_ends() -> None:
    times = np.array([-0.05, 0.0, 0.05, 0.1])
    angles = np.arange(8, dtype=float).reshape(4, 2)
    src = trajectory_source(times, ("a", "b"), angles)
    assert src(0.0) == {"a": 0.0, "b": 1.0}
    assert src(0.06) == {"a": 2.0, "b": 3.0}
    assert src(0.16) is None


@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGINT])
def test_a_signal_stops_the_loop_in_another_process_safely(emu: Emulator, sig: signal.Signals) -> None:
    code = textwrap.dedent(f"""
        import sys
        from animaface.controller.bus.dynamixel import DynamixelBus
        from animaface.controller.loop import ControlLoop
        from animaface.controller.stopping import Stopped, driving, stop_on_signals
        sys.path.insert(0, {os.path.dirname(__file__)!r})
        from test_loop import GENEROUS, head, sine
        try:
            with stop_on_signals(), driving(DynamixelBus(head({emu.port!r}), **GENEROUS)) as bus:
                bus.set_torque(True)
                print("running", flush=True)
                ControlLoop(bus, sine, rate_hz=100).run(duration_s=60)
        except Stopped as stop:
            print("stopped", stop.name, flush=True)
            sys.exit(stop.exit_code)
    """)
    proc = subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.PIPE, text=True)

    def next_line(timeout_s: float = 30.0) -> str:  # a loop that never stops fails here instead of hanging
        assert proc.stdout is not None
        ready, _, _ = select.select([proc.stdout], [], [], timeout_s)
        assert ready, f"the loop process printed nothing for {timeout_s:g} s"
        return proc.stdout.readline()

    try:
        assert next_line().strip() == "running"
        deadline = time.monotonic() + 10
        while emu.servo(1).get_register("goal_position") == 2048 and time.monotonic() < deadline:
            time.sleep(0.01)  # until the loop has moved the head away from neutral
        assert emu.servo(1).get_register("torque_enable") == 1
        proc.send_signal(sig)
        assert next_line().split() == ["stopped", sig.name]
        assert proc.wait(timeout=30) == 128 + sig
    finally:
        proc.kill()
    for sid in (1, 2, 3, 4):
        assert emu.servo(sid).get_register("torque_enable") == 0
        assert emu.servo(sid).get_register("goal_position") == 2048


def test_a_signal_in_the_loops_sleep_unwinds_to_a_safe_shutdown(emu: Emulator) -> None:
    """SIGTERM raises Stopped wherever the main thread is, its Event.wait between cycles included;
    the driving guard still brings the head to neutral with torque off."""
    import threading

    from animaface.controller.stopping import Stopped, driving, stop_on_signals

    timer = threading.Timer(0.3, os.kill, (os.getpid(), signal.SIGTERM))
    with pytest.raises(Stopped) as stopped:
        with stop_on_signals(), driving(DynamixelBus(head(emu.port), **GENEROUS)) as bus:
            bus.set_torque(True)
            timer.start()
            ControlLoop(bus, sine, rate_hz=20).run(duration_s=60)  # mostly asleep between cycles
    timer.join()
    assert stopped.value.signum == signal.SIGTERM
    assert [emu.servo(i).get_register("torque_enable") for i in (1, 2, 3, 4)] == [0, 0, 0, 0]
    assert [emu.servo(i).get_register("goal_position") for i in (1, 2, 3, 4)] == [2048] * 4
    assert signal.getsignal(signal.SIGTERM) is signal.SIG_DFL  # handlers restored


@pytest.mark.parametrize("protocol", ["dynamixel", "feetech"])
def test_bench_bus_reports_rate_and_wire_bound(protocol: str) -> None:
    from animaface.controller.bus.bench import bench_bus

    out = bench_bus(protocol, 4, seconds=0.5, timeout_ms=300.0, latency_timer_ms=20.0)  # waits a busy machine keeps
    assert out["cycles"] > 30 and out["wire_time_bound_ms"] > 0
    assert {"cycle_ms_p50", "cycle_ms_p99", "cycle_ms_max", "deadline_misses", "achieved_hz"} <= set(out)
    # the bound is a lower bound: no cycle can beat the wire
    assert out["cycle_ms_p50"] >= out["wire_time_bound_ms"]
