"""Range of motion: the offset/limit solution, and recording from scripted 'hand' motion on the emulator."""

from __future__ import annotations

import math
import time
from collections.abc import Iterator

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from animaface.calibration import ranges
from animaface.sim.workbench import VirtualHead, present_ticks
from animaface.calibration.busio import open_head
from animaface.controller.profile import HeadProfile, load_profile
from conftest import generous
from animaface.calibration.ranges import RangeError, Track, solve
from animaface.controller.bus.tables import model as lookup_model
from animaface.controller.bus.units import AngleMap

STS = lookup_model("STS3215")
XL = lookup_model("XL330-M288")
SCS = lookup_model("SCS0009")


def _track(model: object, readings: list[int]) -> Track:
    t = Track(model.resolution, wraps=model.family != "scs")  # type: ignore[attr-defined]
    for r in readings:
        t.update(r)
    return t


def test_track_unwraps_across_the_encoder_wrap() -> None:
    t = _track(XL, [4000, 4090, 10, 200, 4050, 3900])
    assert (t.lo, t.hi, t.current) == (3900, 4096 + 200, 3900)


@pytest.mark.parametrize("model", [XL, STS], ids=["dynamixel", "sts"])
def test_neutral_goes_to_the_middle_of_the_turn(model: object) -> None:
    m = model
    t = _track(m, [1000, 800, 1300, 1100])
    sol = solve("jaw", t, 1100, m, 1, margin_deg=0.0)
    assert sol.centred_on == "neutral" and sol.homing_offset == 0
    shift = sol.register_offset if m.family == "dynamixel" else -sol.register_offset  # type: ignore[attr-defined]
    assert 1100 + shift == 2048
    amap = AngleMap(m.deg_per_tick, 2048, sol.homing_offset, 1)  # type: ignore[attr-defined]
    assert sol.min_deg == pytest.approx(amap.to_degrees(800 + shift), abs=0.01)
    assert sol.max_deg == pytest.approx(amap.to_degrees(1300 + shift), abs=0.01)
    assert sol.limits == amap.tick_range(sol.min_deg, sol.max_deg)


def test_feetech_offset_stays_within_2047_and_the_tick_goes_to_software() -> None:
    """Neutral at encoder 0 needs a shift of 2048, which bit 11 cannot hold: 2047 in the register, 1 in software."""
    t = _track(STS, [0, 4000, 100, 0])  # down across the wrap to 4000 (unwrapped −96), up to 100, back
    sol = solve("lip", t, 0, STS, 1, margin_deg=0.0)
    assert abs(sol.register_offset) <= 2047
    assert STS.table["homing_offset"].in_range(sol.register_offset)
    assert sol.homing_offset in (1, -1)
    # every recorded reading lands inside the turn, away from the wrap
    lo, hi = sol.limits
    assert 0 < lo < 2048 < hi < 4095


def test_a_wide_range_is_centred_instead_of_neutral() -> None:
    """Neutral near one end of a 300° range: centring neutral would cross the wrap, so the range is centred."""
    t = _track(XL, [*range(500, 3901, 100), *range(3900, 599, -100)])
    sol = solve("wide", t, 600, XL, -1, margin_deg=0.0)
    assert sol.centred_on == "range"
    assert sol.min_deg <= 0.0 <= sol.max_deg
    assert sol.limits[0] >= ranges.EDGE_MARGIN_TICKS and sol.limits[1] <= 4095 - ranges.EDGE_MARGIN_TICKS
    assert sol.max_deg - sol.min_deg == pytest.approx(3400 * XL.deg_per_tick, abs=0.2)


def test_unusable_ranges_are_explained() -> None:
    with pytest.raises(RangeError, match="moved only"):
        solve("jaw", _track(XL, [1000, 1010]), 1000, XL, 1)
    with pytest.raises(RangeError, match="nearly a whole turn"):
        solve("jaw", _track(XL, [k % 4096 for k in range(0, 4096 + 200, 100)]), 1000, XL, 1)
    with pytest.raises(RangeError, match="re-mount the horn"):  # a potentiometer servo has no offset register
        solve("jaw", _track(SCS, [3, 400, 200]), 200, SCS, 1)
    ok = solve("jaw", _track(SCS, [300, 700, 500]), 520, SCS, 1)
    assert ok.register_offset is None and ok.homing_offset == 520 - 512


@settings(max_examples=150, deadline=None)
@given(start=st.integers(0, 4095), span=st.integers(60, 3600), at=st.floats(0.0, 1.0),
       model=st.sampled_from([XL, STS]), direction=st.sampled_from([1, -1]))
def test_any_assembly_angle_gives_a_range_inside_one_turn(start: int, span: int, at: float, model: object,
                                                          direction: int) -> None:
    """Wherever the linkage put the shaft (across the wrap included), the solved range reads without a
    wrap, the register holds its value, and the limits are exactly the ticks of the range."""
    m = model
    r = m.resolution  # type: ignore[attr-defined]
    readings = [(start + k * span // 10) % r for k in range(11)]
    neutral_unwrapped = start + int(at * span)
    t = _track(m, readings)
    sol = solve("j", t, neutral_unwrapped, m, direction, margin_deg=0.5)
    reg = m.table["homing_offset"]  # type: ignore[attr-defined]
    assert reg.in_range(sol.register_offset)
    shift = sol.register_offset * (1 if m.family == "dynamixel" else -1)  # type: ignore[attr-defined]
    present = [(start + k * span // 10 + shift) % r for k in range(11)]
    assert max(present) - min(present) == pytest.approx(span, abs=span // 10 + 1)  # no reading wrapped
    amap = AngleMap(m.deg_per_tick, m.center_tick, sol.homing_offset, direction)  # type: ignore[attr-defined]
    assert amap.to_degrees((neutral_unwrapped + shift) % r) == pytest.approx(0.0, abs=1e-9)  # joint zero at rest
    assert sol.min_deg <= sol.neutral_deg <= sol.max_deg
    lo, hi = sol.limits
    assert 0 <= lo <= hi <= r - 1
    assert math.isclose(sol.max_deg - sol.min_deg, span * m.deg_per_tick - 1.0, abs_tol=0.03)  # type: ignore[attr-defined]


# --- recording on the emulator ------------------------------------------------------------------

@pytest.fixture(params=["dynamixel_xl330", "feetech_sts3215"])
def bench(request: pytest.FixtureRequest) -> Iterator[tuple[VirtualHead, HeadProfile]]:
    profile = generous(load_profile(request.param))  # waits a loaded machine keeps
    with VirtualHead(profile, factory=False, link_rate_hz=300.0) as vh:
        vh.plug_all()
        yield vh, profile


def test_range_from_hand_motion_sets_offsets_limits_and_profile(bench: tuple[VirtualHead, HeadProfile]) -> None:
    vh, profile = bench
    wraps = profile.servos[1].name  # the bench assembles this linkage across the encoder's wrap
    lk = vh.linkages[wraps]
    assert (lk.raw_at(lk.lo_deg) // 4096) != (lk.raw_at(lk.hi_deg) // 4096)
    bus = open_head(profile, vh.port)
    try:
        ranges.release_for_recording(bus, bus.servo_names)
        recorder = ranges.Recorder(bus, bus.servo_names)
        hands = vh.sweep_in_background(duration_s=1.0)
        while hands.is_alive():
            recorder.poll()
        time.sleep(0.05)
        recorder.poll()
        solutions = {n: solve(n, recorder.tracks[n], recorder.tracks[n].current, lookup_model(profile.servo(n).model),
                              profile.servo(n).direction, margin_deg=1.0) for n in bus.servo_names}
        for n, sol in solutions.items():
            ranges.write_solution(bus, n, sol)
    finally:
        bus.close()
    new, _ = ranges.apply_to_profile(profile, solutions)
    for s in new.servos:
        truth = vh.linkages[s.name]
        assert s.min_deg == pytest.approx(truth.lo_deg + 1.0, abs=0.3)  # the hand reached the stops; 1° margin
        assert s.max_deg == pytest.approx(truth.hi_deg - 1.0, abs=0.3)
        assert s.neutral_deg == 0.0  # the bench's joints rest inside their range
        emu = vh.servos[s.name]
        assert (emu.get_register("min_position_limit"), emu.get_register("max_position_limit")) == \
            AngleMap.for_servo(s, lookup_model(s.model)).tick_range(s.min_deg, s.max_deg)
        assert emu.get_register("homing_offset") == s.eeprom_homing_offset
    # the calibrated profile drives the joints where it says, the one across the wrap included
    bus = open_head(new, vh.port)
    try:
        at_rest = bus.sync_read_state()
        assert all(abs(st.position_deg) < 0.2 for st in at_rest.values())
        bus.set_torque(True)
        bus.sync_write_goal({"jaw": 20.0, wraps: -10.0})
        time.sleep(0.6)
        assert vh.joint_deg("jaw") == pytest.approx(20.0, abs=0.3)
        assert vh.joint_deg(wraps) == pytest.approx(-10.0, abs=0.3)
    finally:
        bus.safe_shutdown()
        bus.close()


def test_the_bench_encoder_reads_what_a_servo_would() -> None:
    """The emulated encoder: Homing Offset added (Dynamixel) or subtracted (Feetech), wrapped into one turn."""
    from animaface.sim.emulator import EmulatedServo

    dx = EmulatedServo("XL330-M288", 1, registers={"homing_offset": -100})
    ft = EmulatedServo("STS3215", 1, registers={"homing_offset": -100})
    assert present_ticks(dx, 50) == (50 - 100) % 4096
    assert present_ticks(ft, 4050) == (4050 + 100) % 4096


def test_a_mapping_curve_is_clipped_in_degrees_from_the_new_neutral() -> None:
    """The curve holds degrees from neutral: a range that moved neutral off 0 clips it relative to neutral."""
    profile = load_profile("dynamixel_xl330")
    jaw = profile.servos[0]
    assert jaw.mapping is not None and max(d for _, d in jaw.mapping.curve) == 28.0
    sol = ranges.RangeSolution(jaw.name, None, 0, jaw.direction, min_deg=1.0, max_deg=28.97, neutral_deg=1.0,
                               limits=(0, 4095), span_deg=29.97, centred_on="range")
    new, notes = ranges.apply_to_profile(profile, {jaw.name: sol})
    curve = new.servo(jaw.name).mapping.curve
    assert max(d for _, d in curve) == pytest.approx(27.97)  # neutral 1° + 27.97° = the new max
    assert min(d for _, d in curve) == 0.0
    assert any("clipped" in n for n in notes)
    # a range that still holds the whole curve leaves it as it was, with no note
    roomy = ranges.RangeSolution(jaw.name, None, 0, jaw.direction, min_deg=-5.0, max_deg=40.0, neutral_deg=2.0,
                                 limits=(0, 4095), span_deg=45.0, centred_on="range")
    new, notes = ranges.apply_to_profile(profile, {jaw.name: roomy})
    assert new.servo(jaw.name).mapping.curve == jaw.mapping.curve and not any("clipped" in n for n in notes)
