"""DynamixelBus on the real dynamixel_sdk against the emulator on a pseudo-terminal."""

from __future__ import annotations

import dataclasses
import itertools
import math
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import dynamixel_sdk as dxl
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from animaface.controller.profile import HeadProfile, parse_profile
from animaface.controller.bus.base import Bus
from animaface.controller.bus.dynamixel import DynamixelBus, scan
from animaface.controller.errors import BusError
from animaface.sim.emulator import EmulatedServo, Emulator

pytestmark = pytest.mark.emulated  # in-process emulators answer against the wall clock: `make test` runs these apart

SERVOS = [  # name, id, direction, min, max, homing offset
    ("jaw", 1, 1, -3.0, 30.0, 0),
    ("lip", 2, -1, -20.0, 20.0, 100),
    ("corner", 3, 1, -30.0, 30.0, 0),
    ("cheek", 4, 1, -5.0, 35.0, -50),
]
# Waits far beyond what a busy machine makes an in-process emulator take (they cost nothing while
# the servos answer), two retries, a cycle budget they fit in, quick probes and reconnects.
FAST = dict(retries=2, latency_timer_ms=150.0, cycle_budget_s=2.0, probe_interval_s=0.02,
            reconnect_interval_s=0.05, shutdown_settle_s=0.3)


def head(port: str, models: dict[int, str] | None = None, kind: str = "dynamixel") -> HeadProfile:
    models = models or {}
    return parse_profile({
        "name": "test_head",
        "bus": {"kind": kind, "port": port, "baud": 1_000_000, "protocol": "2.0", "timeout_ms": 300, "latency_timer_ms": 150},
        "servos": [{"name": n, "id": i, "model": models.get(i, "XL330-M288"), "direction": d, "neutral_deg": 0,
                    "min_deg": lo, "max_deg": hi, "max_speed_dps": 600, "max_accel_dps2": 10000,
                    "homing_offset": off, "latency": {"dead_time_s": 0.01, "time_constant_s": 0.03}}
                   for n, i, d, lo, hi, off in SERVOS],
    }, "test")


@pytest.fixture()
def emu() -> Iterator[Emulator]:
    with Emulator.with_servos("dynamixel", [1, 2, 3, 4], "XL330-M288", baud=1_000_000) as e:
        yield e


@pytest.fixture(params=[False, True], ids=["sync_read", "fast_sync_read"])
def bus(request: pytest.FixtureRequest, emu: Emulator) -> Iterator[DynamixelBus]:
    b = DynamixelBus(head(emu.port), fast_sync_read=request.param, **FAST)
    b.connect()
    yield b
    b.close()


def settle(bus: DynamixelBus, seconds: float = 0.15) -> dict:
    time.sleep(seconds)
    return bus.sync_read_state()


def test_connect_prepares_the_servos(bus: DynamixelBus, emu: Emulator) -> None:
    assert isinstance(bus, Bus)
    assert bus.servo_names == ("jaw", "lip", "corner", "cheek")
    for sid in (1, 2, 3, 4):
        assert emu.servo(sid).get_register("return_delay_time") == 0  # was 250 (500 µs)
        assert emu.servo(sid).get_register("profile_velocity") == math.ceil(600 / 1.374)  # speed limit backstop
    assert bus.ping("cheek")


def test_connect_reads_each_servos_settings_in_one_confirmed_block(emu: Emulator) -> None:
    """What connect trusts (return delay, mode, velocity limit, position limits, current limit) comes
    from one READ of their block per servo, confirmed by a second alike: 49 instructions for the
    7-servo head instead of 133. A write inside the block (the return delay fixed to 0) drops it, so
    what is read after it is the servo's again."""
    def reads() -> list[tuple[int, int, int]]:  # (ID, address, length) of every READ the servos heard
        return [(p[4], p[8] | p[9] << 8, p[10] | p[11] << 8) for p in emu.rx_log if p[7] == dxl.INST_READ]

    first = DynamixelBus(head(emu.port), **FAST)
    emu.clear_log()
    first.connect()  # return delays 250 -> 0: written, so read again from the servo
    assert first._return_delay_ms == 0.0
    first.close()
    emu.clear_log()
    with DynamixelBus(head(emu.port), **FAST):
        got = reads()
    table = emu.servo(1).model.table
    start, length = table.span(["return_delay_time", "operating_mode", "velocity_limit", "min_position_limit",
                                "max_position_limit", "current_limit"])
    for sid in (1, 2, 3, 4):
        mine = [(a, n) for i, a, n in got if i == sid]
        assert mine.count((start, length)) == 2, mine
        assert not [(a, n) for a, n in mine if (a, n) != (start, length) and start <= a < start + length], mine


def test_a_settings_block_that_never_reads_alike_names_what_changed(emu: Emulator) -> None:
    bus = DynamixelBus(head(emu.port), **FAST)
    reads = itertools.count()
    real = bus._read_bytes

    def glitchy(c: Any, address: int, length: int) -> bytes:  # the line garbles one register of the block
        data = bytearray(real(c, address, length))
        if length > 8:
            data[c.model.table["max_position_limit"].address - address] = next(reads) % 256
        return bytes(data)

    bus._read_bytes = glitchy  # type: ignore[method-assign]
    with pytest.raises(BusError, match=r"^servo 'jaw' \(ID 1\): max_position_limit read differently each time; "
                                       r"check the cable"):
        bus.connect()


def test_connect_names_missing_and_wrong_servos(emu: Emulator) -> None:
    emu.remove_servo(4)
    with pytest.raises(BusError, match=r"cheek \(ID 4\).*bus scan"):
        DynamixelBus(head(emu.port), **FAST).connect()
    emu.add_servo(EmulatedServo("XL330-M288", 4, baud=1_000_000))
    with pytest.raises(BusError, match="model number 1200, not 1020"):
        DynamixelBus(head(emu.port, {2: "XM430-W350"}), **FAST).connect()


def test_goals_are_converted_clamped_and_nan_holds(bus: DynamixelBus, emu: Emulator) -> None:
    bus.set_torque(True)
    bus.sync_write_goal({"jaw": 10.0, "lip": 5.0, "corner": 1e9, "cheek": -math.inf})
    time.sleep(0.01)
    goal = {sid: emu.servo(sid).get_register("goal_position") for sid in (1, 2, 3, 4)}
    tick = 360 / 4096
    assert goal[1] == round(2048 + 10 / tick)
    assert goal[2] == round(2048 + 100 - 5 / tick)  # direction -1, homing offset 100
    assert goal[3] == math.floor(2048 + 30 / tick)  # clamped inside max_deg, never past it
    assert goal[4] == math.ceil(2048 - 50 - 5 / tick)
    bus.sync_write_goal({"jaw": float("nan"), "lip": 0.0})
    time.sleep(0.01)
    assert emu.servo(1).get_register("goal_position") == goal[1]
    with pytest.raises(BusError, match="no servo named 'nose'"):
        bus.sync_write_goal({"nose": 1.0})


@settings(max_examples=300, deadline=None)
@given(deg=st.one_of(st.floats(allow_nan=True, allow_infinity=True), st.floats(-40, 40)),
       name=st.sampled_from([s[0] for s in SERVOS]))
def test_no_goal_leaves_the_calibrated_range(deg: float, name: str) -> None:
    b = DynamixelBus(head("/dev/null"), **FAST)  # not connected: conversion only
    c = b._channels[name]
    c.last_goal = c.angles.to_ticks(0.0)
    ticks = b._goal_ticks(c, deg)
    assert ticks is not None
    assert c.servo.min_deg - 1e-9 <= c.angles.to_degrees(ticks) <= c.servo.max_deg + 1e-9


def test_state_follows_the_goals(bus: DynamixelBus, emu: Emulator) -> None:
    bus.set_torque(True)
    bus.sync_write_goal({"jaw": 20.0, "lip": 12.0, "corner": -7.5, "cheek": 30.0})
    state = settle(bus)
    assert state["jaw"].position_deg == pytest.approx(20.0, abs=0.09)
    assert state["lip"].position_deg == pytest.approx(12.0, abs=0.09)
    assert state["corner"].position_deg == pytest.approx(-7.5, abs=0.09)
    assert state["cheek"].position_deg == pytest.approx(30.0, abs=0.09)
    assert emu.servo(2).get_register("present_position") < 2048 + 100  # lip moved the other way in ticks
    assert all(s.voltage_v == 5.0 and s.temperature_c == 30.0 and not s.faulted for s in state.values())


def test_values_needing_stuffing_go_through_the_driver(bus: DynamixelBus, emu: Emulator) -> None:
    bus.write("jaw", "homing_offset", -131073)  # FF FF FD FF on the wire
    assert emu.servo(1).get_register("homing_offset") == -131073
    assert any(b"\xff\xff\xfd\xfd\xff" in p for p in emu.rx_log)  # (the last packet is its read-back)
    assert bus.read("jaw", "homing_offset") == -131073


def test_register_errors_are_clear(bus: DynamixelBus, emu: Emulator) -> None:
    bus.set_torque(True, ("jaw",))
    with pytest.raises(BusError, match="EEPROM.*torque is on"):
        bus.write("jaw", "return_delay_time", 10)
    assert emu.servo(1).get_register("return_delay_time") == 0
    with pytest.raises(BusError, match="read-only"):
        bus.write("jaw", "present_position", 5)
    with pytest.raises(BusError, match="did you mean goal_position"):
        bus.read("jaw", "goal_positon")
    with pytest.raises(BusError, match="out of range"):
        bus.write("jaw", "id", 300)


def test_a_dropped_reply_is_retried_within_the_cycle_budget(bus: DynamixelBus, emu: Emulator) -> None:
    emu.drop_replies(2, 1)
    state = bus.sync_read_state()
    assert not state["lip"].faulted and bus.faulted == ()
    assert bus.stats["drains"] >= 1  # the line was drained after the miss, then asked again:
    assert bus.stats["retries"] >= 1 or bus.fast_sync_read  # (FAST SYNC READ falls back to SYNC READ at once)
    bus.cycle_budget_s = 0.0  # no time for a retry: faulted at once, picked up by a later probe
    retried = bus.stats["retries"]
    emu.drop_replies(2, 2)
    assert bus.sync_read_state()["lip"].faulted
    assert bus.stats["retries"] == retried


def test_a_silent_servo_is_faulted_the_others_driven_then_it_recovers(bus: DynamixelBus, emu: Emulator) -> None:
    bus.set_torque(True)
    emu.set_silent(3)
    before = bus.stats["timeouts"]
    state = bus.sync_read_state()
    assert state["corner"].faulted and bus.faulted == ("corner",)
    assert bus.stats["timeouts"] - before <= 2 * (1 + bus.retries)  # bounded: the reads and their retries
    assert not any(state[n].faulted for n in ("jaw", "lip", "cheek"))
    bus.sync_write_goal({"jaw": 15.0, "lip": 10.0, "corner": 5.0, "cheek": 10.0})
    state = settle(bus, 0.1)
    assert state["jaw"].position_deg == pytest.approx(15.0, abs=0.09)
    assert state["corner"].faulted
    bus.probe_interval_s = 1e9
    before = bus.stats["timeouts"]
    emu.clear_log()
    bus.sync_read_state()
    assert bus.stats["timeouts"] == before  # the faulted servo is no longer waited for…
    assert all(3 not in p[12:-2] for p in emu.rx_log if p[7] in (0x82, 0x8A))  # …nor asked
    bus.probe_interval_s = 0.02
    emu.set_silent(3, False)
    deadline = time.monotonic() + 10.0  # a guard against a hang, not a measurement
    while bus.faulted and time.monotonic() < deadline:
        state = bus.sync_read_state()
        time.sleep(0.005)
    assert bus.faulted == ()
    assert state["corner"].position_deg == pytest.approx(5.0, abs=0.09)  # it got its goal while silent


def test_a_faulted_servo_comes_back_even_when_its_probe_never_fits_a_cycle(bus: DynamixelBus, emu: Emulator) -> None:
    """An adapter with a long latency timer makes every probe's wait longer than a cycle's budget: the
    servo is still asked once a second (one late cycle), so it comes back during a show."""
    bus.set_torque(True)
    emu.set_silent(3)
    assert bus.sync_read_state()["corner"].faulted
    bus.cycle_budget_s = 1e-6  # no probe fits
    emu.set_silent(3, False)
    probed_at = []
    deadline = time.monotonic() + 20.0  # a guard against a hang, not a measurement
    while bus.faulted and time.monotonic() < deadline:
        before = bus.stats["recovered"]
        bus.sync_read_state()
        if bus.stats["recovered"] > before:
            probed_at.append(time.monotonic())
        time.sleep(0.01)
    assert bus.faulted == () and probed_at


def test_a_bus_wide_miss_heals_in_one_probe_even_when_probes_never_fit_a_cycle(bus: DynamixelBus,
                                                                                 emu: Emulator) -> None:
    """Every servo missed at once (the adapter or the computer stalled): the overdue probe asks all of
    them in one SYNC READ, so the head is whole again after one late cycle, not a servo a second."""
    bus.set_torque(True)
    for sid in emu.ids:
        emu.set_silent(sid)
    assert all(s.faulted for s in bus.sync_read_state().values())
    for sid in emu.ids:
        emu.set_silent(sid, False)
    bus.cycle_budget_s = 1e-6  # no probe fits
    healed = []  # servos that came back, per cycle that brought any back
    deadline = time.monotonic() + 20.0  # a guard against a hang, not a measurement
    while bus.faulted and time.monotonic() < deadline:
        before = bus.stats["recovered"]
        bus.sync_read_state()
        if bus.stats["recovered"] > before:
            healed.append(bus.stats["recovered"] - before)
        time.sleep(0.01)
    assert bus.faulted == () and healed == [len(emu.ids)]


def test_corrupt_late_and_unplugged_servos(bus: DynamixelBus, emu: Emulator) -> None:
    emu.corrupt_replies(1, 1)
    assert not bus.sync_read_state()["jaw"].faulted
    emu.corrupt_replies(1, 50)
    assert bus.sync_read_state()["jaw"].faulted
    emu.servo(1).faults.corrupt = 0
    emu.set_delay(2, 1.0)  # far beyond any timeout
    assert bus.sync_read_state()["lip"].faulted
    emu.set_delay(2, 0.0)
    gone = emu.remove_servo(4)
    assert bus.sync_read_state()["cheek"].faulted
    assert "cheek" in bus.faulted
    emu.add_servo(gone)
    time.sleep(0.06)
    deadline = time.monotonic() + 10.0  # a guard against a hang, not a measurement
    while bus.faulted and time.monotonic() < deadline:
        bus.sync_read_state()
        time.sleep(0.02)
    assert bus.faulted == ()
    assert bus.stats["recovered"] >= 3


def test_alarms_are_named(bus: DynamixelBus, emu: Emulator) -> None:
    bus.set_torque(True)
    emu.raise_alarm(1, "overheating", "overload")
    state = bus.sync_read_state()
    assert state["jaw"].alarms == ("overheating", "overload") and not state["jaw"].faulted
    assert state["lip"].alarms == ()
    assert emu.servo(1).get_register("torque_enable") == 0  # the servo's Shutdown policy
    with pytest.raises(BusError, match="jaw"):
        bus.set_torque(True, ("jaw",))
    emu.clear_alarm(1)  # the cause is gone, the Hardware Error Status stays until a reboot
    time.sleep(0.3)
    assert bus.sync_read_state()["jaw"].alarms == ("overheating", "overload")
    bus.reboot("jaw")
    assert bus.sync_read_state()["jaw"].alarms == ()
    bus.set_torque(True, ("jaw",))
    assert emu.servo(1).get_register("profile_velocity") == math.ceil(600 / 1.374)  # restored after reboot


def test_vanished_port_gives_a_clear_error_and_reconnects(tmp_path: Path) -> None:
    link = tmp_path / "ttyDXL"
    first = Emulator.with_servos("dynamixel", [1, 2, 3, 4], "XL330-M288", link_path=link).start()
    bus = DynamixelBus(head(str(link)), **FAST)
    bus.connect()
    try:
        first.stop()
        with pytest.raises(BusError, match=f"{link}: port lost"):
            bus.sync_read_state()
        with pytest.raises(BusError, match="port is gone"):
            bus.sync_write_goal({"jaw": 1.0})
        with Emulator.with_servos("dynamixel", [1, 2, 3, 4], "XL330-M288", link_path=link):
            time.sleep(0.06)
            state = bus.sync_read_state()
            assert not any(s.faulted for s in state.values())
    finally:
        bus.close()
        first.stop()


def test_safe_shutdown_goes_neutral_then_releases_torque(bus: DynamixelBus, emu: Emulator) -> None:
    bus.set_torque(True)
    bus.sync_write_goal({"jaw": 25.0, "lip": -15.0, "corner": 20.0, "cheek": 30.0})
    settle(bus, 0.1)
    emu.set_silent(4)  # a servo that does not answer must not stop the shutdown (it still hears it)
    bus.safe_shutdown()
    assert emu.servo(1).get_register("goal_position") == 2048
    assert emu.servo(2).get_register("goal_position") == 2148
    assert abs(emu.servo(1).get_register("present_position") - 2048) <= 17
    assert [emu.servo(i).get_register("torque_enable") for i in (1, 2, 3, 4)] == [0, 0, 0, 0]
    emu.remove_servo(3)
    bus.safe_shutdown()  # nor one that is gone


def test_context_manager_leaves_the_servos_safe(emu: Emulator) -> None:
    with DynamixelBus(head(emu.port), **FAST) as bus:
        bus.set_torque(True)
        bus.sync_write_goal({"jaw": 10.0})
    assert all(emu.servo(i).get_register("torque_enable") == 0 for i in (1, 2, 3, 4))
    assert emu.servo(1).get_register("goal_position") == 2048


def test_waits_are_sized_from_the_wire_not_the_sdks_fixed_latency(emu: Emulator) -> None:
    """A READ at 1 Mbps waits wire time both ways + return delay + the USB allowance (2 · latency
    timer + 1 ms), and the drain after a miss as long minus the request's own wire time; the SDK's
    own sizing would wait ≥ 34 ms (a fixed 16 ms latency timer, twice, + 2 ms)."""
    with DynamixelBus(head(emu.port), retries=3, latency_timer_ms=50.0) as bus:  # connected with a loaded machine's waits
        bus.allowance_ms = DynamixelBus(head(emu.port), latency_timer_ms=1.0).allowance_ms  # then sized for a 1 ms timer
        assert bus.allowance_ms == 3.0
        wait, quiet = bus._wait_ms(14, 15, 1)
        assert wait == pytest.approx((14 + 15) * 10 / 1e6 * 1e3 + 3.0)  # return delay 0 after connect
        assert quiet == pytest.approx(15 * 10 / 1e6 * 1e3 + 3.0)
        emu.set_silent(2)
        before = dict(bus.stats)
        assert not bus.ping("lip")  # four tries, each followed by a drain, until the servo is backed up
        tries = bus.stats["timeouts"] - before["timeouts"]
        assert tries == bus.stats["drains"] - before["drains"] == 3  # MAX_BACKLOG
        assert bus.stats["backlog"] - before["backlog"] == 1  # the fourth is not piled on


def test_fast_sync_read_is_used_when_asked(emu: Emulator) -> None:
    with DynamixelBus(head(emu.port), fast_sync_read=True, **FAST) as bus:
        emu.clear_log()
        bus.sync_read_state()
        assert [p[7] for p in emu.rx_log] == [0x8A]


@pytest.mark.realtime  # a ping's short window at each ID and baud: one at a time
def test_scan_finds_servos_at_unexpected_ids_and_bauds() -> None:
    servos = [EmulatedServo("XL330-M288", 1, baud=1_000_000), EmulatedServo("XL430-W250", 9, baud=57_600),
              EmulatedServo("XM430-W350", 200, baud=2_000_000)]
    with Emulator("dynamixel", servos) as emu:
        found = scan(emu.port, ids=[*range(0, 12), 200], bauds=(57_600, 1_000_000, 2_000_000), timeout_ms=60.0)
    assert [(f.baud, f.id, f.model) for f in found] == [
        (57_600, 9, "XL430-W250"), (1_000_000, 1, "XL330-M288"), (2_000_000, 200, "XM430-W350")]


def test_wrong_bus_kind_is_refused() -> None:
    with pytest.raises(BusError, match="feetech"):
        DynamixelBus(parse_profile({
            "name": "f", "bus": {"kind": "feetech", "port": "/dev/null"},
            "servos": [{"name": "jaw", "id": 1, "model": "STS3215", "neutral_deg": 0, "min_deg": -1, "max_deg": 1,
                        "max_speed_dps": 100, "max_accel_dps2": 100,
                        "latency": {"dead_time_s": 0, "time_constant_s": 0}}]}, "f"))


def test_cli_scan_and_monitor(emu: Emulator, tmp_path: Path) -> None:
    from typer.testing import CliRunner

    from animaface.controller.profile import dump_profile
    from animaface.sim.cli import build_app

    app = build_app()
    runner = CliRunner()
    result = runner.invoke(app, ["bus", "scan", "--port", emu.port, "--protocol", "dynamixel", "--ids", "0-5",
                                 "--baud", "1000000", "--timeout-ms", "20"])
    assert result.exit_code == 0, result.output
    assert result.output.count("XL330-M288") == 4
    profile = tmp_path / "head.yaml"
    profile.write_text(dump_profile(head(emu.port)))
    result = runner.invoke(app, ["bus", "monitor", "--head", str(profile), "--seconds", "0.3", "--rate", "20"])
    assert result.exit_code == 0, result.output
    assert "cheek" in result.output and "ok" in result.output
    assert emu.servo(1).get_register("return_delay_time") == 250  # monitor only looks
    emu.remove_servo(3)
    result = runner.invoke(app, ["bus", "monitor", "--head", str(profile), "--seconds", "0.1"])
    assert isinstance(result.exception, BusError) and "corner (ID 3)" in str(result.exception)


def test_fast_sync_read_is_dropped_when_the_servos_do_not_support_it(emu: Emulator) -> None:
    with DynamixelBus(head(emu.port), fast_sync_read=True, **FAST) as bus:
        for sid in (1, 2, 3, 4):  # old firmware: FAST SYNC READ unknown (silently ignored as broadcast)
            emu.servo(sid).model = dataclasses.replace(emu.servo(sid).model, supports_fast_sync_read=False)
        for _ in range(4):
            assert not any(s.faulted for s in bus.sync_read_state().values())
        assert bus.fast_sync_read is False


def test_torque_loss_is_reported_and_restored_only_where_the_profile_allows(emu: Emulator) -> None:
    data = head(emu.port).model_dump(mode="json", exclude_none=True)
    data["servos"][0]["restore_torque"] = True  # jaw may be re-energised unattended; the others not
    bus = DynamixelBus(parse_profile(data, "test"), torque_check_interval_s=0.0, **FAST)
    bus.connect()
    try:
        bus.set_torque(True)
        emu.power_cycle(1)  # a power cut to two servos: RAM (torque, Profile Velocity) back to defaults
        emu.power_cycle(2)
        assert emu.servo(1).get_register("profile_velocity") == 0
        for _ in range(8):  # one torque-on servo is checked per cycle
            bus.sync_write_goal({"jaw": 5.0, "lip": 5.0, "corner": 5.0, "cheek": 5.0})
            bus.sync_read_state()
        assert bus.torque_lost == {"jaw": 1, "lip": 1}
        assert bus.torque_restored == {"jaw": 1}
        assert emu.servo(1).get_register("torque_enable") == 1
        assert emu.servo(1).get_register("profile_velocity") == math.ceil(600 / 1.374)  # prepared again first
        assert emu.servo(2).get_register("torque_enable") == 0  # left limp, as its profile says
        assert bus.torque_on == ("jaw", "corner", "cheek")
        lines = bus.report().lines()
        assert any("'lip' lost torque 1×" in ln and "left limp" in ln for ln in lines)
        assert any("'jaw' lost torque 1×" in ln and "restored 1×" in ln for ln in lines)
    finally:
        bus.safe_shutdown()
        bus.close()


def test_servos_powered_off_while_the_port_was_gone_are_found_limp(tmp_path: Path) -> None:
    link = tmp_path / "ttyDXL"
    first = Emulator.with_servos("dynamixel", [1, 2, 3, 4], "XL330-M288", link_path=link).start()
    bus = DynamixelBus(head(str(link)), **FAST)
    bus.connect()
    try:
        bus.set_torque(True)
        first.stop()  # the adapter and the servos' power gone together…
        with pytest.raises(BusError, match="port lost"):
            bus.sync_read_state()
        with Emulator.with_servos("dynamixel", [1, 2, 3, 4], "XL330-M288", link_path=link) as back:
            time.sleep(0.06)
            bus.sync_read_state()  # …and back: the reconnect reads every servo's torque
            assert bus.torque_lost == {"jaw": 1, "lip": 1, "corner": 1, "cheek": 1}
            assert bus.torque_on == ()
            assert all(back.servo(i).get_register("torque_enable") == 0 for i in (1, 2, 3, 4))
    finally:
        bus.close()
        first.stop()


def test_a_drain_is_paid_only_when_the_next_request_comes_before_the_line_is_quiet(emu: Emulator) -> None:
    """A miss leaves the drain due; a retry at once waits it out, a request after the reply window
    has passed (a control loop's idle time) does not wait, and a probe of one missing servo fits a
    100 Hz cycle's budget at a 2 ms latency timer (wait, not wait + drain)."""
    with DynamixelBus(head(emu.port), **FAST) as bus:  # connected with waits a busy machine needs…
        bus.retries, bus.allowance_ms = 0, 2 * 2.0 + 1.0  # …then a 2 ms latency timer's, no retry
        c = bus._channels["lip"]
        assert bus._read_s([c]) < 0.7 * 0.01
        emu.set_silent(2)
        assert not bus.ping("lip")
        assert bus.link is not None and bus.link.quiet_left_s() > 0  # due now…
        assert bus._read_s([c]) > bus.link.quiet_left_s()  # …and counted in what a retry would cost
        time.sleep(0.05)
        assert bus.link.quiet_left_s() == 0.0  # the idle time drained it
        emu.set_silent(2, False)
        bus.allowance_ms = 150.0  # a busy machine's wait: this only checks the servo is heard again
        assert bus.ping("lip")
