"""Playback into the real MuJoCo face: latency compensation measured, known-ahead and live."""

from __future__ import annotations

import numpy as np
import pytest

from animaface.controller.profile import HeadProfile
from animaface.controller.latency import CausalPath
from animaface.controller.measure import xcorr_lag_s
from animaface.controller.playback import intended_angles
from animaface.controller.sample import synthesize_track
from animaface.controller.track import Track
from animaface.sim.session import run_sim
from animaface.sim.simbus import SimBus


@pytest.fixture(scope="module")
def babble() -> Track:
    return synthesize_track()


def test_compensated_lag_within_one_control_period(sim_profile: HeadProfile, babble: Track) -> None:
    summary = run_sim(babble, sim_profile, None, compensate=True)
    assert abs(summary.jaw_lag_ms) <= max(10.0, 1e3 * sim_profile.control_period_s)
    assert summary.rms_error_deg["jaw"] < 1.5


def test_uncompensated_lag_is_the_servo_latency(sim_profile: HeadProfile, babble: Track) -> None:
    summary = run_sim(babble, sim_profile, None, compensate=False)
    latency_ms = 1e3 * sim_profile.servo("jaw").latency.total_s
    assert summary.jaw_lag_ms == pytest.approx(latency_ms, rel=0.2)
    compensated = run_sim(babble, sim_profile, None, compensate=True)
    assert compensated.rms_error_deg["jaw"] < 0.5 * summary.rms_error_deg["jaw"]


def _live_run(profile: HeadProfile, track: Track, model_latency_s: float, replay: bool) -> tuple[np.ndarray, np.ndarray]:
    """Stream `track` causally: at control time t the model has only produced the frame for t − D."""
    period = profile.control_period_s
    path = CausalPath(profile, model_latency_s, replay)
    full = track.to_arkit52()
    times = np.arange(0.0, track.times[-1] + 0.3, period)
    jaw = profile.servo_names.index("jaw")
    measured = []
    with SimBus(profile) as bus:
        for t in times:
            cmd = path.step(full.sample(t - model_latency_s)[0])
            bus.sync_write_goal(dict(zip(profile.servo_names, cmd.tolist())))
            measured.append(bus.sync_read_state()["jaw"].position_deg)
            bus.advance(period)
    # the sound a listener hears: the speaker plays audio time t at t + speaker_delay
    heard = intended_angles(track, profile, times - path.plan.speaker_delay_s)[:, jaw]
    return heard, np.array(measured)


def test_live_with_speaker_delay_meets_the_sound(sim_profile: HeadProfile, babble: Track) -> None:
    heard, measured = _live_run(sim_profile, babble, model_latency_s=0.04, replay=True)
    lag = xcorr_lag_s(heard, measured, sim_profile.control_rate_hz)
    assert abs(lag) <= max(0.010, sim_profile.control_period_s)


def test_live_direct_is_late_by_model_plus_servo(sim_profile: HeadProfile, babble: Track) -> None:
    d = 0.04
    heard, measured = _live_run(sim_profile, babble, model_latency_s=d, replay=False)
    lag = xcorr_lag_s(heard, measured, sim_profile.control_rate_hz)
    assert lag == pytest.approx(d + sim_profile.servo("jaw").latency.total_s, rel=0.2)


def test_lips_close_on_bilabials_and_open_on_a(sim_profile: HeadProfile, babble: Track) -> None:
    """Through retargeting and servo dynamics, the sim's lips meet on /p b m/ and part on /a/."""
    from animaface.controller.playback import plan_commands
    from animaface.controller.sample import DEMO_SCRIPT
    from animaface.sim.session import Recording, drive

    rec = Recording()
    with SimBus(sim_profile) as bus:
        for _ in drive(bus, plan_commands(babble, sim_profile), np.array([]), None, rec):
            pass
    times, aperture = np.array(rec.times), np.array(rec.aperture_mm)
    t = 0.0
    for phone, dur in DEMO_SCRIPT:
        mid = aperture[np.argmin(np.abs(times - (t + dur / 2)))]
        if phone in "pbm":
            assert mid <= 0.5, f"/{phone}/ at {t:.2f} s: lips {mid:.1f} mm apart"
        if phone == "a":
            assert mid >= 15.0, f"/a/ at {t:.2f} s: lips only {mid:.1f} mm apart"
        t += dur


@pytest.mark.parametrize("head", ["dynamixel_xl330", "feetech_sts3215"])
def test_hardware_profiles_play_on_the_sim_face(head: str, babble: Track) -> None:
    """A hardware head's mapping and latencies, played on the sim joints its servos stand for."""
    from animaface.controller.profile import load_profile

    profile = load_profile(head)
    summary = run_sim(babble, profile, None)
    late = run_sim(babble, profile, None, compensate=False)
    assert set(summary.rms_error_deg) == set(profile.servo_names)
    # slower servos (the STS3215's 270 °/s) add slew lag that no lead can hide completely
    assert abs(summary.jaw_lag_ms) <= 20.0 and abs(summary.jaw_lag_ms) < 0.25 * late.jaw_lag_ms
    assert summary.aperture_mm[1] > 15.0
