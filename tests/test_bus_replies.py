"""Replies matched to their requests: a late reply never passes for the answer to the next request.

The emulator answers some reads late — after the driver stopped waiting, into the next request's
wait — with the bytes of the register asked before (the same length, so the servo ID and the
parameter count match). Under two busy loops that load both cores, as CI may, thousands of
reads of registers holding known, distinct values must give no wrong value; the late replies
are counted (so the test provokes what it says), and a few reads may go unanswered (a retry).
"""

from __future__ import annotations

import random
import subprocess
import sys
from collections.abc import Iterator

import pytest

from animaface.calibration.busio import BusOptions, open_head
from animaface.controller.profile import HeadProfile, parse_profile
from animaface.controller.bus.dynamixel import DynamixelBus
from animaface.controller.bus.feetech import FeetechBus
from animaface.controller.errors import BusError
from animaface.sim.emulator import EmulatedServo, Emulator

# 4-byte registers (2-byte on Feetech) and the distinct values the servos hold in them, by ID
DXL_VALUES = {"homing_offset": 111, "max_position_limit": 3901, "min_position_limit": 203,
              "velocity_limit": 401, "profile_velocity": 57, "profile_acceleration": 33, "goal_position": 1500,
              "present_position": 2222}
STS_VALUES = {"min_position_limit": 105, "max_position_limit": 3890, "goal_position": 1700,
              "goal_velocity": 321, "present_position": 2345, "goal_time": 12}


@pytest.fixture()
def busy_cores() -> Iterator[None]:
    """Two busy loops, one per core of the test machine, for as long as the test runs."""
    procs = [subprocess.Popen([sys.executable, "-c", "while True: pass"]) for _ in range(2)]
    try:
        yield
    finally:
        for p in procs:
            p.kill()
            p.wait()


def _head(kind: str, port: str, baud: int, model: str) -> HeadProfile:
    return parse_profile({
        "name": "replies",
        "bus": {"kind": kind, "port": port, "baud": baud, "timeout_ms": 10,
                "protocol": "2.0" if kind == "dynamixel" else "sts"},
        "servos": [{"name": f"s{i}", "id": i, "model": model, "neutral_deg": 0, "min_deg": -90, "max_deg": 90,
                    "max_speed_dps": 300, "max_accel_dps2": 5000,
                    "latency": {"dead_time_s": 0.01, "time_constant_s": 0.02}} for i in (1, 2)],
    }, "replies")


def _servo(model: str, sid: int, baud: int, values: dict[str, int]) -> EmulatedServo:
    s = EmulatedServo(model, sid, baud=baud, position=values["present_position"] + sid)
    for name, value in values.items():
        if name != "present_position":
            s.set_register(name, value + sid)  # each servo's values differ too
    s.set_register("return_delay_time", 0)
    return s


def _hammer(bus: DynamixelBus | FeetechBus, values: dict[str, int], n: int, seed: int) -> tuple[list[str], int]:
    """`n` reads of random registers of random servos: (what was read wrong, unanswered reads)."""
    rng = random.Random(seed)
    wrong: list[str] = []
    missed = 0
    names = list(values)
    for k in range(n):
        sid, reg = rng.choice((1, 2)), rng.choice(names)
        try:
            got = bus.read(f"s{sid}", reg)
        except BusError:
            missed += 1
            continue
        if got != values[reg] + sid:
            wrong.append(f"read {k}: s{sid}.{reg} = {got}, not {values[reg] + sid}; {dict(bus.stats)}")
    return wrong, missed


@pytest.mark.slow
@pytest.mark.parametrize("kind,model,values,reads", [("dynamixel", "XL330-M288", DXL_VALUES, 10_000),
                                                      ("feetech", "STS3215", STS_VALUES, 3_000)])
def test_no_wrong_read_with_late_replies_under_load(busy_cores: None, kind: str, model: str,
                                                    values: dict[str, int], reads: int) -> None:
    baud = 1_000_000
    servos = [_servo(model, sid, baud, values) for sid in (1, 2)]
    with Emulator(kind, servos) as emu:  # type: ignore[arg-type]
        for sid in (1, 2):
            emu.set_late(sid, fraction=0.05, max_s=0.02, seed=sid)  # past the ~7 ms wait, into the next
        driver = DynamixelBus if kind == "dynamixel" else FeetechBus
        bus = driver(_head(kind, emu.port, baud, model), retries=2, latency_timer_ms=3.0, prepare=False)
        bus.connect()
        try:
            wrong, missed = _hammer(bus, values, reads, seed=1)
        finally:
            bus.close()
    assert wrong == []
    assert bus.stats["late"] > reads // 100  # the fault was really there, and every late reply was discarded
    assert bus.stats["widened"] > 0  # reads were widened past owed replies
    # unanswered: three waits in a row without the answer, or a servo backed up — a busy machine, never
    # a wrong value; most reads must still be answered, so the 0 above counts
    assert reads - missed >= reads // 2, f"{missed} of {reads} reads unanswered ({bus.stats})"


@pytest.mark.slow
def test_calibration_reads_at_57600_baud_under_load_are_never_wrong(busy_cores: None) -> None:
    """The issue's own case: calibration's generous timeout, the factory baud rate, plain load."""
    baud = 57_600
    servos = [_servo("XL330-M288", sid, baud, DXL_VALUES) for sid in (1, 2)]
    with Emulator("dynamixel", servos) as emu:
        for sid in (1, 2):
            emu.set_late(sid, fraction=0.03, max_s=0.4, seed=10 + sid)  # some beyond calibration's allowance
        profile = _head("dynamixel", emu.port, baud, "XL330-M288")
        bus = open_head(profile, emu.port, prepare=False, options=BusOptions())
        try:
            wrong, missed = _hammer(bus, DXL_VALUES, 500, seed=2)
        finally:
            bus.close()
    assert wrong == [] and missed < 250
    assert bus.stats["late"] > 0
