"""Live lip-sync in this process: the pieces (resampler, ring, pacing, sample formats) and the
`LipSync` API onto the servo emulator linked to the MuJoCo face, through the real dynamixel_sdk.

Nothing here asserts how fast anything is: runs that involve real time check what happened
(frames made, the jaw moved, the head left at neutral with torque off), with waits a busy
machine does not outlast.
"""

from __future__ import annotations

import time
from collections.abc import Iterator

import numpy as np
import pytest
from scipy.signal import resample_poly

from animaface.controller.audio import load_audio
from animaface.controller.bus.tables import model as lookup_model
from animaface.controller.bus.units import AngleMap
from animaface.controller.errors import AnimafaceError
from animaface.controller.listen import Pacer, PushInput, Ring, StreamResampler, as_mono_float
from animaface.controller.live import LipSync, LiveEngine
from animaface.controller.profile import HeadProfile, load_profile
from animaface.controller.samples import arctic_a0007
from animaface.sim.live_bench import JawTrace, emulated_head
from animaface.sim.live_render import LiveSimBus
from conftest import generous


@pytest.fixture(scope="module")
def speech() -> np.ndarray:
    return load_audio(arctic_a0007())


@pytest.mark.parametrize("rates", [(22050, 16000), (48000, 16000), (44100, 16000), (8000, 16000), (16000, 22050)])
def test_stream_resampler_is_resample_poly_block_by_block(rates: tuple[int, int], rng: np.random.Generator) -> None:
    x = rng.standard_normal(9000)
    r = StreamResampler(*rates)
    out, i = [], 0
    while i < x.size:
        n = int(rng.integers(1, 700))
        out.append(r.feed(x[i:i + n]))
        i += n
    y = np.concatenate(out)
    ref = resample_poly(x, r.up, r.down)
    assert ref.size - 25 <= y.size <= ref.size  # it holds back only the filter's half-length
    np.testing.assert_allclose(y, ref[:y.size], atol=1e-5)


def test_samples_in_any_format_become_mono_float() -> None:
    ints = np.array([0, 16384, -32768], np.int16)
    np.testing.assert_allclose(as_mono_float(ints), [0.0, 0.5, -1.0])
    np.testing.assert_allclose(as_mono_float(ints.tobytes(), "s16"), [0.0, 0.5, -1.0])
    np.testing.assert_allclose(as_mono_float(np.array([0.25, -0.5], "<f4").tobytes(), "f32"), [0.25, -0.5])
    np.testing.assert_allclose(as_mono_float(np.array([[0.5, -0.5], [1.0, 0.0]], np.float32)), [0.0, 0.5])
    np.testing.assert_allclose(as_mono_float(np.array([np.nan, 4.0], np.float32)), [0.0, 1.0])
    with pytest.raises(AnimafaceError, match="format"):
        as_mono_float(b"\x00\x00")


def test_ring_counts_an_overflow_drops_the_oldest_and_knows_arrivals() -> None:
    ring = Ring(1000, seconds=1.0)
    ring.write(np.arange(600, dtype=np.float32), t=10.0)
    ring.write(np.arange(600, 1200, dtype=np.float32), t=10.6)
    assert ring.overflows == 1 and ring.dropped == 200
    x, first = ring.read()
    assert first == 200 and x.size == 1000 and x[0] == 200 and x[-1] == 1199
    assert ring.arrival(1199) == pytest.approx(10.6)
    assert ring.arrival(600) == pytest.approx(10.6 - 599 / 1000)
    assert ring.arrival(5000) is None
    ring.write(np.zeros(5000, np.float32))  # more than it holds at once: the newest fit
    assert ring.read()[0].size == 1000


def test_pacer_holds_early_sound_and_counts_a_gap() -> None:
    slept: list[float] = []
    pacer = Pacer(1000, ahead_s=0.0, sleep=slept.append)
    pacer.hold(100)
    pacer.hold(100)
    # nothing really slept (the sleeps were only noted): each wait reaches the next block's due time
    assert slept == [pytest.approx(0.1, abs=0.05), pytest.approx(0.2, abs=0.05)]
    pacer.t0 -= 10.0  # as if the producer had been silent for 10 s
    pacer.hold(100)
    assert pacer.underflows == 1


# --- onto the emulated head --------------------------------------------------------------------

@pytest.fixture()
def xl330() -> HeadProfile:
    return generous(load_profile("dynamixel_xl330"))


def _neutral_goal_ticks(profile: HeadProfile) -> dict[int, int]:
    return {s.id: AngleMap.for_servo(s, lookup_model(s.model)).to_ticks(s.neutral_deg) for s in profile.servos}


def _safe(emu: object, profile: HeadProfile) -> None:
    for sid, ticks in _neutral_goal_ticks(profile).items():
        servo = emu.servo(sid)  # type: ignore[attr-defined]
        assert servo.get_register("torque_enable") == 0, f"servo {sid} still holds torque"
        assert abs(servo.get_register("goal_position") - ticks) <= 1, f"servo {sid} not sent to neutral"


def _push_in_chunks(lips: LipSync, x: np.ndarray, rate: int, rng: np.random.Generator, as_int16: bool) -> None:
    i = 0
    while i < x.size:
        n = int(rng.integers(40, 2000))
        part = x[i:i + n]
        lips.push((part * 32767).astype(np.int16) if as_int16 else part, rate=rate)
        i += n


@pytest.mark.slow
def test_lipsync_api_moves_the_emulated_face_then_relaxes_and_stops_safely(
        xl330: HeadProfile, speech: np.ndarray, rng: np.random.Generator) -> None:
    x22 = resample_poly(speech, 441, 320).astype(np.float32)  # the sound as a 22.05 kHz TTS gives it
    trace = JawTrace()
    with emulated_head(xl330, trace, latency_timer_ms=None) as (bus, emu):
        with LipSync(xl330, bus=bus) as lips:
            _push_in_chunks(lips, x22, 22050, rng, as_int16=True)
            lips.push(np.zeros(int(1.0 * 22050), np.float32), rate=22050)  # a second of silence
            time.sleep(0.3)
            report = lips.report()
            goals = dict(lips.stats.goals)
        jaw = np.array(trace.deg)
        _safe(emu, xl330)
    assert report["frames"] > 300 and report["input_overflows"] == 0
    assert report["seconds_of_sound"] == pytest.approx(5.0, abs=0.1)  # resampled to the ring's 16 kHz
    assert jaw.max() > 8.0, "the jaw never opened"
    assert abs(goals["jaw"]) < 1.5, f"after a second of silence the jaw goal is {goals['jaw']:.1f}°"
    assert np.isfinite(report["latency_ms_p50"])


@pytest.mark.slow
def test_no_sound_coming_in_relaxes_the_mouth_and_a_burst_overflows_but_survives(speech: np.ndarray) -> None:
    bus = LiveSimBus(load_profile("sim"))
    bus.connect()
    source = PushInput(16_000)
    engine = LiveEngine(bus.profile, bus, source)
    engine.start_inputs()
    import threading

    t = threading.Thread(target=engine.run, daemon=True)
    t.start()
    try:
        source.push(speech[:32000], 16_000)  # two seconds of speech in real time
        time.sleep(0.6)  # nothing more comes in: the path is fed neutral frames
        assert engine.stats.neutral_cycles > 0
        assert abs(engine.stats.goals["jaw"]) < 0.5
        engine.ring.write(np.tile(speech, 2))  # 8 s at once: more than the ring holds
        deadline = time.monotonic() + 30
        while engine.stats.samples_in < 32000 + 16000 and time.monotonic() < deadline:
            time.sleep(0.05)
        source.push(speech[:16000], 16_000)  # and it goes on
    finally:
        engine.stop()
        t.join(timeout=10)
        bus.safe_shutdown()
    assert engine.ring.overflows >= 1 and engine.report()["input_overflows"] >= 1
    assert engine.stats.samples_in >= 32000 + 32000 + 16000


def test_a_cycle_waits_a_moment_for_a_frame_that_is_due_but_not_when_none_are_coming(
        monkeypatch: pytest.MonkeyPatch) -> None:
    """A frame a little late goes out in its own cycle, not a period later; an idle input costs no wait."""
    import threading

    import animaface.controller.live as live

    monkeypatch.setattr(live, "FRAME_WAIT_S", 5.0)  # long, so the test does not hang on the machine's speed
    bus = LiveSimBus(load_profile("sim"))
    engine = LiveEngine(bus.profile, bus, PushInput(16_000))

    def queue(value: float) -> None:
        now = time.monotonic()
        with engine._lock:
            engine._frames.append(live._Frame(np.full(52, value, np.float32), now, 0.0, now))
            engine._ready.notify()

    queue(0.1)
    engine._next(0.0)  # it took a frame: frames are coming
    late = threading.Timer(0.05, queue, (0.2,))
    late.start()
    t0 = time.monotonic()
    engine._next(0.01)
    assert time.monotonic() - t0 < 4.0 and engine._held[0] == pytest.approx(0.2)  # waited for it, took it
    engine._last_frame_at -= 1.0  # none for a second: the input is idle
    t0 = time.monotonic()
    engine._next(0.02)
    assert time.monotonic() - t0 < 4.0  # no wait


def test_lipsync_refuses_the_sim_head_without_a_bus() -> None:
    with pytest.raises(AnimafaceError, match="sim face"):
        with LipSync("sim"):
            pass


def test_live_plan_with_a_speaker_delays_the_speaker_by_the_slowest_servo(xl330: HeadProfile) -> None:
    bus = LiveSimBus(load_profile("sim"))
    engine = LiveEngine(xl330, bus, PushInput(16_000), use_speaker=True)
    leads = {s.name: s.latency.total_s for s in xl330.servos}
    assert engine.plan.speaker_delay_s == pytest.approx(engine.model_latency_s + max(leads.values()))
    for name, delay in engine.plan.servo_delay_s.items():
        assert delay + engine.model_latency_s + leads[name] == pytest.approx(engine.plan.speaker_delay_s)
    assert 0.04 < engine.model_latency_s < 0.07  # lookahead 40 ms + a hop + the wait for a cycle


def test_the_live_view_shows_level_latency_misses_and_goals() -> None:
    import io

    from rich.console import Console

    from animaface.sim.live_cli import _view

    bus = LiveSimBus(load_profile("sim"))
    engine = LiveEngine(bus.profile, bus, PushInput(16_000))
    engine.stats.goals = {"jaw": 12.5, "lip_upper": -3.0}
    out = io.StringIO()
    console = Console(file=out, width=160)
    console.print(_view(console, engine).renderable)
    text = out.getvalue()
    for shown in ("dBFS", "voice", "latency", "deadline misses", "jaw +12.5", "lip_upper -3.0"):
        assert shown in text, text
