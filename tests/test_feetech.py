"""FeetechBus on the real scservo_sdk (feetech-servo-sdk) against the emulator on a pseudo-terminal."""

from __future__ import annotations

import time
from collections.abc import Iterator

import pytest
import scservo_sdk as scs

from animaface.controller.profile import HeadProfile, parse_profile
from animaface.controller.bus.base import Bus
from animaface.controller.bus.feetech import FeetechBus, scan
from animaface.controller.errors import BusError
from animaface.sim.emulator import EmulatedServo, Emulator

pytestmark = pytest.mark.emulated  # in-process emulators answer against the wall clock: `make test` runs these apart

# Waits far beyond what a busy machine makes an in-process emulator take (they cost nothing while
# the servos answer), two retries, a cycle budget they fit in, quick probes and reconnects.
FAST = dict(retries=2, latency_timer_ms=50.0, cycle_budget_s=2.0, probe_interval_s=0.02,
            reconnect_interval_s=0.05, shutdown_settle_s=0.3)
SERVOS = [("jaw", 1, 1, -3.0, 30.0, 0), ("lip", 2, -1, -20.0, 20.0, 40), ("cheek", 3, 1, -5.0, 35.0, 0)]


def head(port: str, model: str | dict[int, str] = "STS3215", protocol: str | None = None) -> HeadProfile:
    models = model if isinstance(model, dict) else {}
    return parse_profile({
        "name": "test_head",
        "bus": {"kind": "feetech", "port": port, "baud": 1_000_000, "timeout_ms": 100, "latency_timer_ms": 50,
                **({"protocol": protocol} if protocol else {})},
        "servos": [{"name": n, "id": i, "model": models.get(i, model if isinstance(model, str) else "STS3215"),
                    "direction": d, "neutral_deg": 0, "min_deg": lo, "max_deg": hi, "max_speed_dps": 270,
                    "max_accel_dps2": 4000, "homing_offset": off,
                    "latency": {"dead_time_s": 0.01, "time_constant_s": 0.05}}
                   for n, i, d, lo, hi, off in SERVOS],
    }, "test")


@pytest.fixture()
def emu() -> Iterator[Emulator]:
    with Emulator.with_servos("feetech", [1, 2, 3], "STS3215") as e:
        yield e


@pytest.fixture()
def bus(emu: Emulator) -> Iterator[FeetechBus]:
    b = FeetechBus(head(emu.port, protocol="sts"), **FAST)
    b.connect()
    yield b
    b.close()


def test_sts_bus_drives_and_reads_back(bus: FeetechBus, emu: Emulator) -> None:
    assert isinstance(bus, Bus)
    assert emu.servo(1).get_register("goal_velocity") == round(270 / (360 / 4096))  # speed limit backstop
    bus.set_torque(True)
    bus.sync_write_goal({"jaw": 20.0, "lip": 10.0, "cheek": -4.0})
    time.sleep(0.15)
    state = bus.sync_read_state()
    assert state["jaw"].position_deg == pytest.approx(20.0, abs=0.09)
    assert state["lip"].position_deg == pytest.approx(10.0, abs=0.09)
    assert state["cheek"].position_deg == pytest.approx(-4.0, abs=0.09)
    assert emu.servo(2).get_register("goal_position") == round(2048 + 40 - 10 / (360 / 4096))
    assert all(s.voltage_v == 7.4 and not s.faulted and s.alarms == () for s in state.values())
    assert [p[4] for p in emu.rx_log if p[2] == 0xFE][-1] == 0x82  # one SYNC READ for all


def test_sign_magnitude_values_round_trip(bus: FeetechBus, emu: Emulator) -> None:
    bus.write("jaw", "homing_offset", -2000)  # EEPROM, sign bit 11
    assert emu.servo(1).get_register("homing_offset") == -2000
    assert bytes(emu.servo(1).mem[31:33]) == (2000 | 1 << 11).to_bytes(2, "little")
    assert bus.read("jaw", "homing_offset") == -2000
    emu.servo(2).set_register("present_position", -123)  # multi-turn: sign bit 15
    assert bus.read("lip", "present_position") == -123
    with pytest.raises(BusError, match="out of range"):
        bus.write("jaw", "homing_offset", 2048)


def test_eeprom_writes_are_wrapped_in_the_lock(bus: FeetechBus, emu: Emulator) -> None:
    emu.servo(3).set_register("lock", 1)
    emu.clear_log()
    bus.write("cheek", "max_temperature_limit", 65)
    writes = [(p[5], p[6]) for p in emu.rx_log if p[4] == 0x03]  # (address, first data byte)
    assert writes == [(55, 0), (13, 65), (55, 1)]
    emu.power_cycle(3)
    assert emu.servo(3).get_register("max_temperature_limit") == 65  # saved, because unlocked for the write
    bus.write("cheek", "acceleration", 10)  # RAM: no lock dance
    assert emu.rx_log[-1][5] == 41


def test_scs_bus_is_big_endian_and_reads_servo_by_servo() -> None:
    with Emulator.with_servos("feetech", [1, 2, 3], "SCS0009") as emu:
        with FeetechBus(head(emu.port, "SCS0009"), **FAST) as bus:
            bus.set_torque(True)
            bus.sync_write_goal({"jaw": 15.0, "lip": -10.0, "cheek": 0.0})
            time.sleep(0.2)
            state = bus.sync_read_state()
            tick = 300 / 1024
            assert state["jaw"].position_deg == pytest.approx(15.0, abs=tick)
            assert state["lip"].position_deg == pytest.approx(-10.0, abs=tick)
            goal = round(512 + 15 / tick)
            assert bytes(emu.servo(1).mem[42:44]) == goal.to_bytes(2, "big")
            assert 0x82 not in [p[4] for p in emu.rx_log]  # no SYNC READ on SCS firmware


def test_mixing_sts_and_scs_is_refused() -> None:
    with pytest.raises(BusError, match="mixes STS servos .*jaw.* and SCS servos .*lip.*byte order"):
        FeetechBus(head("/dev/null", {1: "STS3215", 2: "SCS15", 3: "STS3215"}))
    with pytest.raises(BusError, match="protocol: scs"):
        FeetechBus(head("/dev/null", "SCS15", protocol="sts"))


def test_an_sts_and_an_scs_bus_share_one_process() -> None:
    """The SDK's byte order is global; the driver does not depend on it."""
    with Emulator.with_servos("feetech", [1, 2, 3], "STS3215") as e1, \
            Emulator.with_servos("feetech", [1, 2, 3], "SCS15") as e2:
        with FeetechBus(head(e1.port), **FAST) as sts, FeetechBus(head(e2.port, "SCS15"), **FAST) as scs15:
            assert scs.SCS_GETEND() == 1  # the last handler made set it to big-endian …
            sts.set_torque(True)
            scs15.set_torque(True)
            sts.sync_write_goal({"jaw": 12.0})
            scs15.sync_write_goal({"jaw": 12.0})
            time.sleep(0.15)
            assert sts.sync_read_state()["jaw"].position_deg == pytest.approx(12.0, abs=0.09)  # … STS still right
            assert scs15.sync_read_state()["jaw"].position_deg == pytest.approx(12.0, abs=200 / 1024)
            assert e1.servo(1).get_register("goal_position") == round(2048 + 12 / (360 / 4096))


def test_faults_are_reported_by_name_and_survived(bus: FeetechBus, emu: Emulator) -> None:
    bus.set_torque(True)
    emu.drop_replies(1, 1)
    assert not bus.sync_read_state()["jaw"].faulted  # retried
    emu.corrupt_replies(2, 1)
    assert not bus.sync_read_state()["lip"].faulted
    emu.set_silent(3)
    state = bus.sync_read_state()
    assert state["cheek"].faulted and bus.faulted == ("cheek",)
    bus.sync_write_goal({"jaw": 10.0, "lip": 5.0, "cheek": 20.0})
    time.sleep(0.1)
    state = bus.sync_read_state()
    assert state["jaw"].position_deg == pytest.approx(10.0, abs=0.09) and not state["jaw"].faulted
    emu.set_silent(3, False)
    deadline = time.monotonic() + 10.0  # a guard against a hang, not a measurement
    while bus.faulted and time.monotonic() < deadline:
        bus.sync_read_state()
        time.sleep(0.01)
    assert bus.faulted == ()
    emu.raise_alarm(2, "overload")
    state = bus.sync_read_state()
    assert state["lip"].alarms == ("overload",)
    emu.clear_alarm(2)
    assert bus.sync_read_state()["lip"].alarms == ()


def test_vanished_port_gives_a_clear_error(emu: Emulator) -> None:
    bus = FeetechBus(head(emu.port), **FAST)
    bus.connect()
    try:
        emu.stop()
        with pytest.raises(BusError, match="port lost"):
            bus.sync_read_state()
        bus.safe_shutdown()  # never raises
    finally:
        bus.close()


def test_safe_shutdown(bus: FeetechBus, emu: Emulator) -> None:
    bus.set_torque(True)
    bus.sync_write_goal({"jaw": 25.0, "lip": -15.0, "cheek": 30.0})
    time.sleep(0.1)
    bus.safe_shutdown()
    assert [emu.servo(i).get_register("goal_position") for i in (1, 2, 3)] == [2048, 2088, 2048]
    assert [emu.servo(i).get_register("torque_enable") for i in (1, 2, 3)] == [0, 0, 0]


def test_scan_tells_sts_from_scs_at_unexpected_ids_and_bauds() -> None:
    servos = [EmulatedServo("STS3215", 5, baud=115_200), EmulatedServo("SCS0009", 3, baud=1_000_000),
              EmulatedServo("STS3215", 1, baud=1_000_000)]
    with Emulator("feetech", servos) as emu:
        found = scan(emu.port, ids=range(0, 8), bauds=(1_000_000, 115_200), timeout_ms=20.0)
    assert [(f.baud, f.id, f.protocol, f.model) for f in found] == [
        (1_000_000, 1, "sts", "STS3215"), (1_000_000, 3, "scs", "SCS0009"), (115_200, 5, "sts", "STS3215")]
