"""Verify catches a swapped servo, a wrong limit and a wrong homing offset; a mismatched profile is refused."""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path

import pytest
from typer.testing import CliRunner

from animaface.calibration import ranges
from animaface.sim.workbench import VirtualHead
from animaface.calibration.busio import open_head
from animaface.calibration.cli import calibrate_group
from animaface.calibration.poses import set_poses
from animaface.controller.profile import HeadProfile, load_profile
from animaface.calibration.readback import refuse_if_disagrees
from animaface.calibration.store import save_profile
from conftest import REST, calibrate_on_bench, calibrated_bench
from animaface.calibration.verify import check_registers, verify
from animaface.controller.bus.tables import model as lookup_model
from animaface.controller.errors import ProfileError

@pytest.fixture()
def head() -> Iterator[tuple[VirtualHead, HeadProfile]]:
    yield from calibrated_bench("dynamixel_xl330")


@pytest.fixture(params=["dynamixel_xl330", "feetech_sts3215"])
def either_head(request: pytest.FixtureRequest) -> Iterator[tuple[VirtualHead, HeadProfile]]:
    """Both vendors (homing offsets are added on one, subtracted on the other)."""
    yield from calibrated_bench(request.param)


def _problems(profile: HeadProfile, vh: VirtualHead) -> dict[str, list[str]]:
    bus = open_head(profile, vh.port)
    try:
        found = check_registers(profile, bus)
    finally:
        bus.close()
    out: dict[str, list[str]] = {}
    for f in found:
        out.setdefault(f.servo, []).append(f.line())
    return out


def test_a_calibrated_head_verifies_and_moves_through_its_poses(either_head: tuple[VirtualHead, HeadProfile]) -> None:
    vh, profile = either_head
    bus = open_head(profile, vh.port)
    try:
        refuse_if_disagrees(profile, bus)  # no complaint
        report = verify(profile, bus, speed_dps=300.0)
    finally:
        bus.close()
    assert report.ok, [f.line() for f in report.findings]
    assert report.poses_checked == ["neutral", "jawOpen", "mouthSmileLeft"]


def test_swapped_servos_are_caught_and_the_profile_refused(either_head: tuple[VirtualHead, HeadProfile]) -> None:
    """The jaw's and the upper lip's servos traded IDs: each holds the other's calibration."""
    vh, profile = either_head
    emu = vh.emulator
    jaw, lip = emu.remove_servo(1), emu.remove_servo(2)
    jaw.set_register("id", 2)
    lip.set_register("id", 1)
    emu.add_servo(jaw)
    emu.add_servo(lip)
    problems = _problems(profile, vh)
    assert any("holds the calibration of lip_upper (ID 2), and ID 2 holds jaw's: the two servos were swapped"
               in p for p in problems["jaw"])
    assert any("holds the calibration of jaw" in p for p in problems["lip_upper"])
    bus = open_head(profile, vh.port)
    try:
        with pytest.raises(ProfileError, match=r"(?s)do not match this profile.*jaw: ID 1 holds the calibration of lip_upper"):
            refuse_if_disagrees(profile, bus, source="head.yaml")
        assert not verify(profile, bus).poses_checked  # nothing moved
    finally:
        bus.close()


def test_a_servo_on_another_linkage_reads_outside_its_range(head: tuple[VirtualHead, HeadProfile]) -> None:
    """IDs and EEPROM intact, but the jaw servo now drives the cheek linkage and vice versa."""
    vh, profile = head
    vh.servos["jaw"], vh.servos["cheek_right"] = vh.servos["cheek_right"], vh.servos["jaw"]
    problems = _problems(profile, vh)
    assert any("outside its calibrated" in p and "not on the joint the profile describes" in p for p in problems["jaw"])


def test_a_wrong_limit_is_caught_and_apply_fixes_it(head: tuple[VirtualHead, HeadProfile]) -> None:
    vh, profile = head
    vh.servos["lip_lower"].set_register("max_position_limit", 4095)
    problems = _problems(profile, vh)
    assert list(problems) == ["lip_lower"]
    assert "position limits in EEPROM are" in problems["lip_lower"][0] and "calibrate apply" in problems["lip_lower"][0]
    bus = open_head(profile, vh.port, ["lip_lower"])
    try:
        ranges.write_profile_calibration(bus, profile, ["lip_lower"])
    finally:
        bus.close()
    assert _problems(profile, vh) == {}


def test_a_wrong_homing_offset_is_caught(either_head: tuple[VirtualHead, HeadProfile]) -> None:
    vh, profile = either_head
    s = vh.servos["corner_right"]
    s.set_register("homing_offset", s.get_register("homing_offset") + 40)
    problems = _problems(profile, vh)
    assert list(problems) == ["corner_right"]
    assert "Homing Offset register reads" in problems["corner_right"][0]


def test_verify_cli_names_the_servo_and_the_fix(head: tuple[VirtualHead, HeadProfile], tmp_path: Path) -> None:
    vh, profile = head
    path = tmp_path / "head.yaml"
    save_profile(profile, path)
    runner = CliRunner()
    ok = runner.invoke(calibrate_group(), ["verify", "--head", str(path), "--port", vh.port, "--no-motion"])
    assert ok.exit_code == 0, ok.output
    assert "every servo matches" in ok.output
    vh.unplug("cheek_left")
    vh.servos["jaw"].set_register("min_position_limit", 0)
    bad = runner.invoke(calibrate_group(), ["verify", "--head", str(path), "--port", vh.port], terminal_width=200)
    assert bad.exit_code == 1, bad.output
    assert "cheek_left" in bad.output and "no answer at ID 6" in bad.output
    assert "jaw" in bad.output and "calibrate apply" in bad.output
    assert "no test motion" in bad.output
    refused = runner.invoke(calibrate_group(), ["pose", "--head", str(path), "--port", vh.port, "--capture", "x"])
    assert refused.exit_code != 0
