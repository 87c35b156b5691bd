"""Latency compensation arithmetic: known-ahead leads and the live (causal) path's delays."""

from __future__ import annotations

import numpy as np
import pytest

from animaface.controller.profile import HeadProfile
from animaface.controller.latency import DelayLine, control_times, live_plan, servo_leads


def test_leads_are_dead_time_plus_time_constant(sim_profile: HeadProfile) -> None:
    leads = servo_leads(sim_profile)
    jaw = sim_profile.servo("jaw").latency
    assert leads[0] == pytest.approx(jaw.dead_time_s + jaw.time_constant_s)
    assert np.all(leads > 0)


def test_control_times_cover_range() -> None:
    t = control_times(-0.07, 1.0, 0.01)
    assert t[0] == pytest.approx(-0.07) and t[-1] == pytest.approx(1.0)
    np.testing.assert_allclose(np.diff(t), 0.01)


def test_live_replay_aligns_every_servo_with_the_speaker(sim_profile: HeadProfile) -> None:
    d = 0.045
    plan = live_plan(sim_profile, d, replay_through_speaker=True)
    leads = dict(zip(sim_profile.servo_names, servo_leads(sim_profile)))
    assert plan.speaker_delay_s == pytest.approx(d + max(leads.values()))
    for name, delay in plan.servo_delay_s.items():
        assert delay >= 0
        # sound leaves the speaker at speaker_delay; servo motion at D + delay + L_i: the same instant
        assert d + delay + leads[name] == pytest.approx(plan.speaker_delay_s)
    slowest = max(leads, key=leads.get)
    assert plan.servo_delay_s[slowest] == pytest.approx(0.0)


def test_live_direct_has_no_delays(sim_profile: HeadProfile) -> None:
    plan = live_plan(sim_profile, 0.03, replay_through_speaker=False)
    assert plan.speaker_delay_s == 0 and set(plan.servo_delay_s.values()) == {0.0}


def test_delay_line_is_causal_and_exact() -> None:
    line = DelayLine(3, fill=0.0)
    out = [line.push(float(v)) for v in range(1, 8)]
    assert out == [0.0, 0.0, 0.0, 1.0, 2.0, 3.0, 4.0]
    with pytest.raises(ValueError):
        DelayLine(-1, 0.0)


def test_delay_cycles_round(sim_profile: HeadProfile) -> None:
    plan = live_plan(sim_profile, 0.04, replay_through_speaker=True)
    cycles = plan.servo_delay_cycles(sim_profile.control_period_s)
    for name, c in cycles.items():
        assert c == round(plan.servo_delay_s[name] / sim_profile.control_period_s)
