"""The sim's servos respond like the profile says: dead time, time constant, speed limit.

The dynamic tests run the real MuJoCo face through SimBus and fit the response from the joint
trajectory, the way the calibration CLI measures a real servo.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from animaface.controller.profile import HeadProfile, load_profile
from animaface.sim.servo import ServoDynamics
from animaface.sim.simbus import SimBus

SAMPLE_S = 0.001


@pytest.fixture(scope="module")
def profile() -> HeadProfile:
    return load_profile("sim")


def _trajectory(bus: SimBus, name: str, duration_s: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Sample time (from now), joint angle and velocity every millisecond of sim time."""
    start = bus.time_s
    ts, qs, vs = [], [], []
    for _ in range(int(round(duration_s / SAMPLE_S))):
        bus.advance(SAMPLE_S)
        ts.append(bus.time_s - start)
        qs.append(bus.face.joint_deg(name))
        vs.append(bus.face.joint_dps(name))
    return np.array(ts), np.array(qs), np.array(vs)


def _settle(bus: SimBus, name: str, deg: float) -> None:
    bus.sync_write_goal({name: deg})
    bus.advance(0.4)
    assert bus.face.joint_deg(name) == pytest.approx(deg, abs=0.02)


@pytest.mark.parametrize("name", load_profile("sim").servo_names)
def test_step_response_matches_profile_latency(profile: HeadProfile, name: str) -> None:
    servo = profile.servo(name)
    step = 4.0  # small: step/tau stays below max speed, so the lag, not the slew limit, shapes it
    assert step / servo.latency.time_constant_s < servo.max_speed_dps
    start = servo.neutral_deg if servo.neutral_deg + step <= servo.max_deg else servo.neutral_deg - step
    with SimBus(profile) as bus:
        _settle(bus, name, start)
        bus.sync_write_goal({name: start + step})
        t, q, _ = _trajectory(bus, name, 0.3)
    rise = np.abs(q - start)
    dead = t[np.argmax(rise > 0.02 * step)]  # time since the command of the first sample past 2 %
    t63 = t[np.argmax(rise > (1 - math.exp(-1)) * step)]
    tau = t63 - dead
    assert dead == pytest.approx(servo.latency.dead_time_s, rel=0.10)
    assert tau == pytest.approx(servo.latency.time_constant_s, rel=0.10)
    assert q[-1] == pytest.approx(start + step, abs=0.02)


@pytest.mark.parametrize("name", ["cheek_left", "lip_upper", "corner_right_up"])
def test_big_step_moves_at_max_speed(profile: HeadProfile, name: str) -> None:
    servo = profile.servo(name)
    lo, hi = servo.min_deg, servo.max_deg
    with SimBus(profile) as bus:
        _settle(bus, name, lo)
        bus.sync_write_goal({name: hi})
        t, q, v = _trajectory(bus, name, 0.4)
    frac = (q - lo) / (hi - lo)
    middle = (frac > 0.1) & (frac < 0.4)  # well inside the speed-limited part of the move
    assert middle.sum() > 10
    slope = np.polyfit(t[middle], q[middle], 1)[0]
    assert slope == pytest.approx(servo.max_speed_dps, rel=0.10)
    assert v.max() <= servo.max_speed_dps * 1.05  # the actuator overshoots the ramp start by <4 %
    assert q[-1] == pytest.approx(hi, abs=0.05)


# ---- ServoDynamics on its own -----------------------------------------------------------------


def _dyn(**kw: float) -> ServoDynamics:
    args = dict(dead_time_s=0.01, time_constant_s=0.02, max_speed_dps=1e6, dt_s=0.001)
    args.update(kw)
    return ServoDynamics(**args)


def test_dead_time_is_exact_and_lag_is_first_order() -> None:
    dyn = _dyn()
    dyn.command(0.0, 10.0)
    out = [dyn.step(k * 0.001) for k in range(60)]
    assert all(y == 0.0 for y in out[:10])  # nothing before one dead time
    alpha = -math.expm1(-0.001 / 0.02)
    for n in (1, 10, 40):
        assert out[9 + n] == pytest.approx(10.0 * (1 - (1 - alpha) ** n), rel=1e-9)


def test_plant_lag_shortens_the_delay() -> None:
    dyn = _dyn(plant_lag_s=0.002)
    assert dyn.delay_s == pytest.approx(0.008)
    assert _dyn(dead_time_s=0.001, plant_lag_s=0.002).delay_s == 0.0


def test_zero_time_constant_is_a_pure_delay_with_slew() -> None:
    dyn = _dyn(time_constant_s=0.0, dead_time_s=0.0, max_speed_dps=1000.0)
    dyn.command(0.0, 5.0)
    assert [round(dyn.step(k * 0.001), 9) for k in range(6)] == [1.0, 2.0, 3.0, 4.0, 5.0, 5.0]


def test_commands_must_be_finite_and_in_time_order() -> None:
    dyn = _dyn()
    dyn.command(0.5, 1.0)
    with pytest.raises(ValueError):
        dyn.command(0.4, 1.0)
    with pytest.raises(ValueError):
        dyn.command(0.6, float("nan"))


def test_hold_forgets_pending_commands() -> None:
    dyn = _dyn()
    dyn.command(0.0, 10.0)
    dyn.hold(0.001, 3.0)
    assert [dyn.step(k * 0.001) for k in range(1, 40)] == [3.0] * 39
    assert dyn.goal_deg == 3.0


@settings(max_examples=60, deadline=None)
@given(
    tau=st.floats(0.0, 0.1),
    dead=st.floats(0.0, 0.05),
    speed=st.floats(10.0, 2000.0),
    goals=st.lists(st.floats(-90.0, 90.0), min_size=1, max_size=8),
)
def test_output_stays_between_goals_and_under_speed(tau: float, dead: float, speed: float, goals: list[float]) -> None:
    dt = 0.001
    dyn = _dyn(time_constant_s=tau, dead_time_s=dead, max_speed_dps=speed)
    lo, hi = min(goals + [0.0]), max(goals + [0.0])
    prev = 0.0
    k = 0
    for goal in goals:
        dyn.command(k * dt, goal)
        for _ in range(15):
            y = dyn.step(k * dt)
            assert lo - 1e-9 <= y <= hi + 1e-9
            assert abs(y - prev) <= speed * dt * (1 + 1e-9)
            prev = y
            k += 1


def test_same_inputs_give_the_same_trajectory() -> None:
    def run() -> list[float]:
        dyn = _dyn()
        out = []
        for k in range(200):
            if k % 17 == 0:
                dyn.command(k * 0.001, math.sin(k))
            out.append(dyn.step(k * 0.001))
        return out

    assert run() == run()
