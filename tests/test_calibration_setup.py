"""Servo set-up from factory state (and from anywhere), on the real SDKs against the emulator."""

from __future__ import annotations

import pytest

from animaface.calibration.busio import BusOptions
from animaface.controller.profile import HeadProfile, load_profile, parse_profile
from animaface.calibration.setup import SetupError, setup_servo
from animaface.sim.emulator import EmulatedServo, Emulator

IDS = range(0, 12)  # search fewer IDs than a real set-up does (0-252), so the tests are quick
# generous: the machine may be busy (an in-process emulator then answers late); misses cost the scan only
OPTIONS = BusOptions(scan_timeout_ms=20.0, probe_timeout_ms=100.0, timeout_ms=200.0, latency_timer_ms=50.0)


def _head(name: str, **bus: object) -> HeadProfile:
    data = load_profile(name).model_dump(mode="json", exclude_none=True)
    data["bus"].update(bus)
    return parse_profile(data, name)


def test_dynamixel_from_factory_state() -> None:
    """ID 1 at 57 600 baud, Return Delay 500 µs → the lip's ID 2 at 1 Mbps, Return Delay 0, position mode."""
    head = load_profile("dynamixel_xl330")
    factory = EmulatedServo("XL330-M288", 1, baud=57_600, registers={"operating_mode": 1})  # velocity mode
    with Emulator("dynamixel", [factory]) as emu:
        result = setup_servo(head, "lip_upper", emu.port, ids=IDS, options=OPTIONS)
        assert (result.found_id, result.found_baud, result.id, result.baud) == (1, 57_600, 2, 1_000_000)
        assert "ID 1 → 2" in result.summary() and "baud 57600 → 1000000" in result.summary()
        emu.power_cycle(2)  # what set-up wrote is in EEPROM
        s = emu.servo(2)
        assert (s.id, s.baud, s.get_register("return_delay_time"), s.get_register("operating_mode")) == (2, 1_000_000, 0, 3)
        again = setup_servo(head, "lip_upper", emu.port, ids=IDS, options=OPTIONS)
        assert again.changes == []  # nothing left to do


def test_feetech_from_factory_state_and_a_baud_change() -> None:
    """ID 1 at 1 Mbps → ID 3 at 500 kbps; the EEPROM writes are saved (Lock 0 … Lock 1) and locked again."""
    head = _head("feetech_sts3215", baud=500_000)
    with Emulator("feetech", [EmulatedServo("STS3215", 1, baud=1_000_000, registers={"return_delay_time": 20})]) as emu:
        result = setup_servo(head, "lip_lower", emu.port, ids=IDS, options=OPTIONS)
        assert (result.found_id, result.id, result.baud) == (1, 3, 500_000)
        s = emu.servo(3)
        assert s.get_register("lock") == 1
        emu.power_cycle(3)
        s = emu.servo(3)
        assert (s.id, s.baud, s.get_register("return_delay_time"), s.get_register("operating_mode")) == (3, 500_000, 0, 0)


def test_a_servo_is_found_at_any_id_and_baud() -> None:
    head = load_profile("dynamixel_xl330")
    with Emulator("dynamixel", [EmulatedServo("XL330-M288", 9, baud=115_200)]) as emu:
        result = setup_servo(head, "jaw", emu.port, ids=IDS, options=OPTIONS)
        assert (result.found_id, result.found_baud) == (9, 115_200)
        assert (emu.servo(1).id, emu.servo(1).baud) == (1, 1_000_000)
    with Emulator("feetech", [EmulatedServo("STS3215", 11, baud=115_200)]) as emu:
        result = setup_servo(load_profile("feetech_sts3215"), "cheek_left", emu.port, ids=IDS, options=OPTIONS)
        assert (result.found_id, result.found_baud, emu.servo(6).baud) == (11, 115_200, 1_000_000)


def test_more_than_one_servo_is_refused_and_named() -> None:
    head = load_profile("dynamixel_xl330")
    left_on = EmulatedServo("XL330-M288", 7, baud=1_000_000)  # cheek_right, set up earlier and still connected
    with Emulator("dynamixel", [EmulatedServo("XL330-M288", 1, baud=57_600), left_on]) as emu:
        with pytest.raises(SetupError, match=r"more than one servo answers: ID 1 at 57600 baud.*ID 7 at 1000000.*"
                                             r"connect only the lip_upper servo"):
            setup_servo(head, "lip_upper", emu.port, ids=IDS, options=OPTIONS)
        assert emu.servo(1).baud == 57_600  # nothing was changed


def test_two_servos_sharing_an_id_are_explained() -> None:
    """Two servos with one ID answer at once: the adapter reads garbage (emulated as corrupt replies)."""
    head = load_profile("dynamixel_xl330")
    with Emulator("dynamixel", [EmulatedServo("XL330-M288", 1, baud=57_600)]) as emu:
        emu.corrupt_replies(1, 10_000)
        with pytest.raises(SetupError, match=r"ID 1 at 57600 baud come back garbled: two or more servos share that ID"):
            setup_servo(head, "jaw", emu.port, ids=IDS, options=OPTIONS)


def test_an_id_already_taken_is_not_given_twice() -> None:
    head = load_profile("dynamixel_xl330")
    other = EmulatedServo("XL330-M288", 2, baud=1_000_000)
    with Emulator("dynamixel", [EmulatedServo("XL330-M288", 1, baud=57_600), other]) as emu:
        with pytest.raises(SetupError, match=r"ID 2 is already taken.*two servos would share it"):
            setup_servo(head, "lip_upper", emu.port, ids=[1], bauds=[57_600], options=OPTIONS)
        assert emu.servo(1).id == 1


def test_wrong_model_and_wrong_family_are_explained() -> None:
    head = load_profile("dynamixel_xl330")
    with Emulator("dynamixel", [EmulatedServo("XL430-W250", 1, baud=57_600)]) as emu:
        with pytest.raises(SetupError, match=r"XL430-W250, but the profile says jaw is a XL330-M288"):
            setup_servo(head, "jaw", emu.port, ids=IDS, bauds=[57_600, 1_000_000], options=OPTIONS)
    with Emulator("feetech", [EmulatedServo("STS3215", 1, baud=1_000_000)]) as emu:
        with pytest.raises(SetupError, match=r"Feetech .*STS3215.*on a dynamixel bus"):
            setup_servo(head, "jaw", emu.port, ids=IDS, bauds=[57_600, 1_000_000], options=OPTIONS)
    with Emulator("dynamixel", []) as emu:
        with pytest.raises(SetupError, match=r"no servo answers.*only the jaw servo is connected.*power"):
            setup_servo(head, "jaw", emu.port, ids=IDS, bauds=[57_600, 1_000_000], options=OPTIONS)
