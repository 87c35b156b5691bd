"""SimBus keeps the Bus contract on the real MuJoCo face, and never lets a joint leave its limits."""

from __future__ import annotations

import logging
import math

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from animaface.controller.profile import HeadProfile, load_profile
from animaface.controller.bus.base import Bus, ServoState
from animaface.controller.errors import BusError
from animaface.sim.face import FaceModel
from animaface.sim.simbus import REGISTERS, SimBus

LIMIT_TOL_DEG = 0.05  # the joint may sit a hair past a limit it is pressed against, no more


@pytest.fixture(scope="module")
def profile() -> HeadProfile:
    return load_profile("sim")


@pytest.fixture
def bus(profile: HeadProfile) -> SimBus:
    b = SimBus(profile)
    b.connect()
    return b


def _within_limits(bus: SimBus, profile: HeadProfile) -> None:
    for s in profile.servos:
        q = bus.face.joint_deg(s.name)
        assert s.min_deg - LIMIT_TOL_DEG <= q <= s.max_deg + LIMIT_TOL_DEG, (s.name, q)


def test_is_a_bus(bus: SimBus, profile: HeadProfile) -> None:
    assert isinstance(bus, Bus)
    assert bus.servo_names == profile.servo_names
    assert all(bus.ping(n) for n in bus.servo_names)


def test_sync_write_then_sync_read(bus: SimBus, profile: HeadProfile) -> None:
    goals = {s.name: 0.5 * (s.min_deg + s.max_deg) for s in profile.servos}
    bus.sync_write_goal(goals)
    bus.advance(0.5)
    state = bus.sync_read_state()
    assert set(state) == set(goals)
    for name, goal in goals.items():
        assert isinstance(state[name], ServoState)
        assert state[name].position_deg == pytest.approx(goal, abs=0.05)
        assert abs(state[name].velocity_dps) < 1.0
        assert not state[name].faulted
    assert bus.time_s == pytest.approx(0.5)


def test_goal_is_late_by_the_dead_time(bus: SimBus, profile: HeadProfile) -> None:
    jaw = profile.servo("jaw")
    bus.sync_write_goal({"jaw": 10.0})
    bus.advance(jaw.latency.dead_time_s * 0.8)
    assert abs(bus.face.joint_deg("jaw")) < 0.01
    bus.advance(0.3)
    assert bus.face.joint_deg("jaw") == pytest.approx(10.0, abs=0.05)


def test_partial_advance_adds_up(bus: SimBus) -> None:
    for _ in range(7):
        bus.advance(1 / 3 * 0.01)
    assert bus.time_s == pytest.approx(0.023, abs=1e-12)  # 7/300 s rounds to 23 whole steps
    bus.advance(1 / 3 * 0.01 * 2)
    assert bus.time_s == pytest.approx(0.030, abs=1e-12)
    with pytest.raises(ValueError):
        bus.advance(float("nan"))


def test_registers_round_trip(bus: SimBus, profile: HeadProfile) -> None:
    bus.write("lip_upper", "goal_position", 1234)  # 12.34 degrees
    assert bus.read("lip_upper", "goal_position") == 1234
    bus.advance(0.3)
    assert bus.read("lip_upper", "present_position") == pytest.approx(1234, abs=3)
    assert bus.read("lip_upper", "moving") == 0
    assert bus.read("lip_upper", "id") == profile.servo("lip_upper").id
    assert bus.read("jaw", "max_position_limit") == 2500
    assert bus.read("jaw", "min_position_limit") == -200
    assert bus.read("jaw", "torque_enable") == 1
    assert bus.read("jaw", "hardware_error_status") == 0
    for reg in REGISTERS:
        assert isinstance(bus.read("cheek_left", reg), int)


def test_register_errors(bus: SimBus) -> None:
    with pytest.raises(BusError, match="no register 'speed'"):
        bus.read("jaw", "speed")
    with pytest.raises(BusError, match="read-only"):
        bus.write("jaw", "present_position", 0)
    with pytest.raises(BusError, match="0 or 1"):
        bus.write("jaw", "torque_enable", 2)


@pytest.mark.parametrize(
    "call",
    [
        lambda b: b.sync_write_goal({"jaw": 1.0, "nose": 2.0}),
        lambda b: b.ping("nose"),
        lambda b: b.read("nose", "present_position"),
        lambda b: b.write("nose", "goal_position", 0),
        lambda b: b.set_torque(False, ("nose",)),
    ],
)
def test_unknown_servo_is_a_clear_bus_error(bus: SimBus, call: object) -> None:
    with pytest.raises(BusError) as info:
        call(bus)  # type: ignore[operator]
    message = str(info.value)
    assert "'nose'" in message and "jaw" in message and "\n" not in message
    assert bus.read("jaw", "goal_position") == 0  # nothing of the bad write got through


def test_not_connected_is_a_bus_error(profile: HeadProfile) -> None:
    with pytest.raises(BusError, match="connect"):
        SimBus(profile).sync_read_state()


def test_bad_goals_are_clamped_and_logged(bus: SimBus, profile: HeadProfile, caplog: pytest.LogCaptureFixture) -> None:
    caplog.set_level(logging.WARNING, logger="animaface.sim.simbus")
    bus.sync_write_goal({"jaw": 1e9, "lip_lower": -math.inf, "cheek_left": math.inf, "lip_upper": 5.0})
    bus.sync_write_goal({"lip_upper": math.nan})
    for _ in range(40):
        bus.advance(0.01)
        _within_limits(bus, profile)
    assert bus.face.joint_deg("jaw") == pytest.approx(profile.servo("jaw").max_deg, abs=LIMIT_TOL_DEG)
    assert bus.face.joint_deg("lip_lower") == pytest.approx(profile.servo("lip_lower").min_deg, abs=LIMIT_TOL_DEG)
    assert bus.face.joint_deg("cheek_left") == pytest.approx(profile.servo("cheek_left").max_deg, abs=LIMIT_TOL_DEG)
    assert bus.face.joint_deg("lip_upper") == pytest.approx(5.0, abs=0.05)  # NaN kept the last goal
    text = caplog.text
    assert "'jaw'" in text and "clamped" in text and "NaN" in text
    n = len(caplog.records)
    bus.sync_write_goal({"jaw": 1e9})  # the same fault again is not logged again at WARNING
    assert len(caplog.records) == n


@settings(max_examples=25, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(
    st.lists(
        st.tuples(
            st.sampled_from(load_profile("sim").servo_names),
            st.one_of(
                st.floats(allow_nan=True, allow_infinity=True),
                st.floats(-60.0, 60.0),
            ),
        ),
        min_size=1,
        max_size=12,
    )
)
def test_no_goal_ever_moves_a_joint_outside_its_limits(profile: HeadProfile, writes: list[tuple[str, float]]) -> None:
    bus = SimBus(profile)
    bus.connect()
    logging.getLogger("animaface.sim.simbus").disabled = True
    try:
        for name, deg in writes:
            bus.sync_write_goal({name: deg})
            for _ in range(3):
                bus.advance(0.008)
                _within_limits(bus, profile)
    finally:
        logging.getLogger("animaface.sim.simbus").disabled = False


def test_torque_off_means_no_force(bus: SimBus) -> None:
    bus.sync_write_goal({"jaw": 10.0})
    bus.advance(0.3)
    bus.set_torque(False, ("jaw",))
    assert bus.read("jaw", "torque_enable") == 0
    bus.sync_write_goal({"jaw": 20.0, "lip_upper": 10.0})
    bus.advance(0.3)
    assert bus.face.actuator_force_nm("jaw") == 0.0
    assert bus.face.joint_deg("jaw") == pytest.approx(10.0, abs=0.2)  # limp: it stays where it was
    assert bus.face.joint_deg("lip_upper") == pytest.approx(10.0, abs=0.05)  # the others still drive
    bus.write("jaw", "torque_enable", 1)  # torque back on holds the present angle, no jump
    here = bus.face.joint_deg("jaw")
    bus.advance(0.3)
    assert bus.face.joint_deg("jaw") == pytest.approx(here, abs=0.05)
    assert bus.read("jaw", "goal_position") == pytest.approx(round(here * 100), abs=1)


def test_safe_shutdown_returns_to_neutral_then_releases(bus: SimBus, profile: HeadProfile) -> None:
    bus.sync_write_goal({s.name: s.max_deg for s in profile.servos})
    bus.advance(0.4)
    start = bus.time_s
    bus.safe_shutdown()
    assert bus.time_s - start <= 0.5 + 1e-9
    for s in profile.servos:
        assert bus.face.joint_deg(s.name) == pytest.approx(s.neutral_deg, abs=0.5)
        assert bus.read(s.name, "torque_enable") == 0
        assert bus.face.actuator_force_nm(s.name) == 0.0


def test_context_manager_shuts_down(profile: HeadProfile) -> None:
    face = FaceModel(profile)
    with SimBus(profile, face) as bus:
        bus.sync_write_goal({"jaw": 20.0, "corner_left_up": 15.0})
        bus.advance(0.3)
        assert face.joint_deg("jaw") > 19.0
    assert abs(face.joint_deg("jaw")) < 0.5 and abs(face.joint_deg("corner_left_up")) < 0.5
    assert not face.torque_enabled("jaw")
    with pytest.raises(BusError):
        bus.sync_write_goal({"jaw": 1.0})
    bus.safe_shutdown()  # after close: a no-op, never raises


def test_profile_servo_without_joint_is_a_bus_error(profile: HeadProfile) -> None:
    data = profile.model_dump()
    data["servos"][0]["name"] = "ear_wiggle"
    odd = HeadProfile.model_validate(data)
    with pytest.raises(BusError, match="ear_wiggle"):
        SimBus(odd).connect()


@pytest.mark.parametrize(
    ("joint", "site", "axis", "sign"),
    [
        ("jaw", "lip_lower_mid", 2, -1),  # + opens: the lower lip goes down
        ("lip_upper", "lip_upper_mid", 2, +1),  # + raises the upper lip
        ("lip_lower", "lip_lower_mid", 2, -1),  # + drops the lower lip
        ("corner_left_wide", "corner_left", 0, +1),  # + stretches outward: toward the subject's left, +x
        ("corner_right_wide", "corner_right", 0, -1),
        ("corner_left_up", "corner_left", 2, +1),  # + smiles: the corner goes up
        ("corner_right_up", "corner_right", 2, +1),
        ("cheek_left", "cheek_left", 2, +1),  # + raises the cheek
        ("cheek_right", "cheek_right", 2, +1),
    ],
)
def test_joint_signs_follow_the_profile_conventions(joint: str, site: str, axis: int, sign: int) -> None:
    face = FaceModel(load_profile("sim"))
    before = face.site_pos_m(site)[axis]
    face.set_pose_deg({joint: 10.0})
    moved_mm = (face.site_pos_m(site)[axis] - before) * 1000.0
    assert sign * moved_mm > 2.0, f"{joint} +10 deg moved {site} by {moved_mm:+.1f} mm along axis {axis}"


def test_front_camera_shows_the_subjects_left_on_the_image_right() -> None:
    face = FaceModel()
    cam = face.data.camera("front")
    image_right = cam.xmat.reshape(3, 3)[:, 0]  # the camera's x axis, in world coordinates
    left_corner = face.site_pos_m("corner_left") - face.site_pos_m("corner_right")
    assert float(image_right @ left_corner) > 0.03


def test_lips_meet_at_neutral_and_part_when_the_jaw_opens() -> None:
    face = FaceModel(load_profile("sim"))
    assert face.lip_aperture_mm() < 3.0
    face.set_pose_deg({"jaw": 20.0})
    assert face.lip_aperture_mm() > 25.0
