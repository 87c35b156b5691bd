"""Retargeting: the mapping does what the profile says, and no input can make a servo unsafe."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from animaface.controller.profile import HeadProfile, load_profile
from animaface.controller.arkit import ARKIT_INDEX, ARKIT_NAMES
from animaface.controller.latency import control_times, servo_leads
from animaface.controller.retarget import Retargeter, frame_from_mapping
from animaface.controller.safety import SafetyLimiter
from animaface.controller.playback import iter_plan, plan_commands
from animaface.controller.track import Track

PROFILES = {name: load_profile(name) for name in ("sim", "dynamixel_xl330", "feetech_sts3215")}


def test_jaw_follows_curve(sim_profile: HeadProfile) -> None:
    rt = Retargeter(sim_profile)
    jaw = sim_profile.servo_names.index("jaw")
    for value, deg in [(0.0, 0.0), (0.5, 13.0), (1.0, 24.0), (0.25, 6.5)]:
        assert rt.angles(frame_from_mapping({"jawOpen": value}))[0, jaw] == pytest.approx(deg)


def test_pucker_and_smile_move_corners_opposite_ways(sim_profile: HeadProfile) -> None:
    rt = Retargeter(sim_profile)
    names = sim_profile.servo_names
    pucker = rt.angles(frame_from_mapping({"mouthPucker": 1.0}))[0]
    smile = rt.angles(frame_from_mapping({"mouthSmileLeft": 1.0}))[0]
    assert pucker[names.index("corner_left_wide")] < 0 < smile[names.index("corner_left_up")]
    assert smile[names.index("corner_right_up")] == 0.0


def test_missing_channels_and_nan_are_neutral(sim_profile: HeadProfile) -> None:
    rt = Retargeter(sim_profile)
    neutral = np.array([s.neutral_deg for s in sim_profile.servos])
    np.testing.assert_allclose(rt.angles(np.full(52, np.nan))[0], neutral)
    np.testing.assert_allclose(rt.angles(frame_from_mapping({}))[0], neutral)


def test_limiter_reaches_target_and_respects_speed(sim_profile: HeadProfile) -> None:
    dt = sim_profile.control_period_s
    lim = SafetyLimiter(sim_profile, dt)
    target = np.array([s.max_deg for s in sim_profile.servos])
    prev = lim.position.copy()
    for _ in range(200):
        cmd = lim.step(target)
        assert np.all(np.abs(cmd - prev) <= lim.vmax * dt * (1 + 1e-9))
        prev = cmd
    np.testing.assert_allclose(prev, target, atol=1e-6)


finite_or_wild = st.one_of(
    st.floats(allow_nan=True, allow_infinity=True),
    st.floats(min_value=-3, max_value=4),
)


@settings(max_examples=150, deadline=None)
@given(
    name=st.sampled_from(sorted(PROFILES)),
    frames=arrays(np.float64, st.tuples(st.integers(1, 40), st.just(52)), elements=finite_or_wild),
    start=arrays(np.float64, 16, elements=st.floats(allow_nan=True, allow_infinity=True)),
)
def test_no_input_leaves_limits_or_exceeds_speed(name: str, frames: np.ndarray, start: np.ndarray) -> None:
    """Property: any frames (NaN, inf, huge), any starting point → commands in limits, never too fast."""
    profile = PROFILES[name]
    n = len(profile.servos)
    dt = profile.control_period_s
    rt = Retargeter(profile)
    lim = SafetyLimiter(profile, dt, start_deg=start[:n] if n <= 16 else None)
    prev = lim.position.copy()
    assert np.all((prev >= lim.lower) & (prev <= lim.upper))
    for desired in rt.angles(frames):
        cmd = lim.step(desired)
        assert np.all(np.isfinite(cmd))
        assert np.all((cmd >= lim.lower) & (cmd <= lim.upper))
        assert np.all(np.abs(cmd - prev) <= lim.vmax * dt * (1 + 1e-9) + 1e-12)
        prev = cmd


@settings(max_examples=100, deadline=None)
@given(targets=arrays(np.float64, st.tuples(st.integers(1, 30), st.just(9)),
                      elements=st.floats(allow_nan=True, allow_infinity=True)))
def test_limiter_alone_is_safe_for_raw_angles(targets: np.ndarray) -> None:
    """The limiter is safe even when fed angles directly (a source that bypasses the mapping)."""
    profile = PROFILES["sim"]
    lim = SafetyLimiter(profile, profile.control_period_s)
    prev = lim.position.copy()
    for row in targets:
        cmd = lim.step(row)
        assert np.all((cmd >= lim.lower) & (cmd <= lim.upper))
        assert np.all(np.abs(cmd - prev) <= lim.vmax * profile.control_period_s * (1 + 1e-9) + 1e-12)
        prev = cmd


def test_named_step_holds_missing_servo(sim_profile: HeadProfile) -> None:
    lim = SafetyLimiter(sim_profile, sim_profile.control_period_s)
    out = lim.step_named({"jaw": 10.0, "bogus": 5.0})
    assert out["jaw"] > 0 and out["lip_upper"] == 0.0


def test_plan_with_compensation_leads_each_servo(sim_profile: HeadProfile) -> None:
    """A single jaw step: compensated commands start L_jaw earlier than uncompensated ones."""
    times = np.arange(0, 1.0, 0.01)
    values = np.zeros((times.size, 52), np.float32)
    values[times >= 0.5, ARKIT_INDEX["jawOpen"]] = 0.5
    track = Track(times, ARKIT_NAMES, values)
    jaw = sim_profile.servo_names.index("jaw")
    lead = sim_profile.servo("jaw").latency.total_s
    comp = plan_commands(track, sim_profile, compensate=True)
    plain = plan_commands(track, sim_profile, compensate=False)
    first_move = lambda tr: float(tr.times[np.argmax(tr.angles[:, jaw] > 0.01)])  # noqa: E731
    assert first_move(plain) == pytest.approx(0.5, abs=0.011)
    assert first_move(comp) == pytest.approx(0.5 - lead, abs=0.011)
    assert comp.times[0] <= -max(s.latency.total_s for s in sim_profile.servos) + 1e-9


@pytest.mark.parametrize("rows,cycles", [(1, 3), (7, 2048), (64, 5), (10_000, 2048)])
def test_a_plan_made_part_by_part_equals_the_whole_plan(sim_profile: HeadProfile, rows: int, cycles: int) -> None:
    """iter_plan on a track given in chunks (as the readers stream it) gives exactly the plan of the
    whole track: same cycles, same commands, the limiter's state carried across the parts."""
    rng = np.random.default_rng(3)
    times = np.cumsum(rng.uniform(0.005, 0.03, 300))  # uneven frames, not on the control grid
    values = rng.uniform(0, 1, (times.size, 52)).astype(np.float32)
    track = Track(times, ARKIT_NAMES, values)
    whole = plan_commands(track, sim_profile, compensate=True, tail_s=0.2)
    # the plan as a formula on the whole track: every cycle sampled at its servo's lead, then limited
    leads = servo_leads(sim_profile)
    period = sim_profile.control_period_s
    ref_times = control_times(times[0] - leads.max(), times[-1] + 0.2, period)
    per_servo = np.stack([track.sample(ref_times + lead) for lead in leads], axis=1)
    limiter = SafetyLimiter(sim_profile, period)
    ref = np.stack([limiter.step(row) for row in Retargeter(sim_profile).angles_at(per_servo)])
    np.testing.assert_allclose(whole.times, ref_times, atol=1e-12)
    np.testing.assert_allclose(whole.angles, ref, atol=1e-9)
    chunks = [Track(times[i:i + rows], ARKIT_NAMES, values[i:i + rows]) for i in range(0, times.size, rows)]
    parts = list(iter_plan(chunks, sim_profile, compensate=True, tail_s=0.2, cycles=cycles))
    assert all(p.times.size <= cycles for p in parts)
    np.testing.assert_array_equal(np.concatenate([p.times for p in parts]), whole.times)
    np.testing.assert_allclose(np.concatenate([p.angles for p in parts]), whole.angles, atol=1e-9)
