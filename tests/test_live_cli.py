"""`animaface live` as a user runs it (`python -m animaface.sim live …`), with real PortAudio on
ALSA devices made of plugins (tests/alsa.py: a `file` PCM serving a real recording as a
microphone, a pipe-fed one that can be unplugged, `null` as a speaker) — no mock of sounddevice —
onto the servo emulator linked to the MuJoCo face in this process, through the real dynamixel_sdk.

Nothing asserts speed: the runs check what happened, with waits a busy machine does not outlast.
The measured offsets of both modes are checked loosely (a loaded machine shifts them a little;
their figures are benchmarks: `animaface bench live`, docs/benchmarks.md).
"""

from __future__ import annotations

import json
import signal
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest
from alsa import FIFO_MIC, MIC, NULL, FifoMic, alsa_config, use, wait_for
from conftest import generous

from animaface.calibration.store import save_profile
from animaface.controller.audio import load_audio
from animaface.controller.bus.tables import model as lookup_model
from animaface.controller.bus.units import AngleMap
from animaface.controller.profile import HeadProfile, load_profile
from animaface.controller.samples import arctic_a0007
from animaface.sim.emulator import EmulatedServo, Emulator
from animaface.sim.facelink import FaceLink

pytestmark = pytest.mark.emulated  # in-process emulators answer against the wall clock: `make test` runs these apart

CLI = [sys.executable, "-m", "animaface.sim", "live"]


@pytest.fixture(scope="module")
def speech() -> np.ndarray:
    return load_audio(arctic_a0007())


@pytest.fixture()
def head(tmp_path: Path) -> Iterator[tuple[Emulator, FaceLink, HeadProfile, Path]]:
    """The XL330 head's servos on an emulator linked to the face; its profile as a file."""
    profile = generous(load_profile("dynamixel_xl330"))
    path = tmp_path / "head.yaml"
    save_profile(profile, path)
    face = FaceLink(profile)
    servos = [EmulatedServo(lookup_model(s.model), s.id, baud=profile.bus.baud) for s in profile.servos]
    with Emulator("dynamixel", servos) as emu:
        emu.link(face, rate_hz=200.0)
        yield emu, face, profile, path


def _neutral(profile: HeadProfile) -> dict[int, int]:
    return {s.id: AngleMap.for_servo(s, lookup_model(s.model)).to_ticks(s.neutral_deg) for s in profile.servos}


def _jaw_goal_deg(emu: Emulator, profile: HeadProfile) -> float:
    s = next(s for s in profile.servos if s.name == "jaw")
    return AngleMap.for_servo(s, lookup_model(s.model)).to_degrees(emu.servo(s.id).get_register("goal_position"))


def _torque(emu: Emulator, profile: HeadProfile) -> bool:
    return any(emu.servo(s.id).get_register("torque_enable") for s in profile.servos)


def _assert_safe(emu: Emulator, profile: HeadProfile) -> None:
    for sid, ticks in _neutral(profile).items():
        servo = emu.servo(sid)
        assert servo.get_register("torque_enable") == 0, f"servo {sid} still holds torque"
        assert abs(servo.get_register("goal_position") - ticks) <= 1, f"servo {sid} not sent to neutral"


def _run(args: list[str], env: dict[str, str], timeout_s: float = 120.0, stdin: bytes | None = None
         ) -> subprocess.CompletedProcess:
    return subprocess.run([*CLI, *args], env=env, input=stdin, capture_output=True, timeout=timeout_s)


def _report(proc: subprocess.CompletedProcess) -> dict:
    err = proc.stderr.decode(errors="replace")
    assert proc.returncode == 0, err[-1500:]
    assert "Traceback" not in err
    return json.loads(proc.stdout)


@pytest.mark.slow
def test_live_from_a_portaudio_microphone_moves_the_emulated_face(
        tmp_path: Path, head: tuple[Emulator, FaceLink, HeadProfile, Path], speech: np.ndarray) -> None:
    emu, face, profile, path = head
    env = alsa_config(tmp_path / "alsa", mic_samples=speech, rate=16_000)
    jaw_max = [0.0]

    def watch() -> None:
        while not done:
            with face.lock:
                jaw_max[0] = max(jaw_max[0], face.bus.face.joint_deg("jaw"))
            time.sleep(0.01)

    import threading

    done = False
    t = threading.Thread(target=watch, daemon=True)
    t.start()
    proc = _run(["--head", str(path), "--port", emu.port, "--input", MIC, "--input-rate", "16000",
                 "--seconds", "6", "--no-view", "--json"], env)
    done = True
    r = _report(proc)
    assert r["input"] == MIC and r["input_rate_hz"] == 16000
    assert r["frames"] > 300 and r["input_overflows"] == 0 and r["input_lost"] == 0
    assert jaw_max[0] > 8.0, "the face's jaw never opened"
    assert r["latency_ms_p50"] > 40.0  # never less than the model's lookahead
    _assert_safe(emu, profile)


@pytest.mark.slow
def test_live_from_stdin_at_22050_hz(tmp_path: Path, head: tuple[Emulator, FaceLink, HeadProfile, Path],
                                     speech: np.ndarray) -> None:
    from scipy.signal import resample_poly

    emu, _face, profile, path = head
    pcm = (resample_poly(speech, 441, 320) * 32767).astype("<i2").tobytes()
    proc = _run(["--head", str(path), "--port", emu.port, "--stdin", "--rate", "22050", "--sample-format", "s16",
                 "--no-view", "--json"], alsa_config(tmp_path / "alsa"), stdin=pcm)
    r = _report(proc)
    assert r["input"] == "stdin" and r["input_rate_hz"] == 22050
    assert r["seconds_of_sound"] == pytest.approx(len(pcm) / 2 / 22050, abs=0.02)
    assert r["frames"] >= 390
    assert r["residual_lateness_ms"]["jaw"] > r["model_latency_ms"]  # without a speaker: reported, not hidden
    _assert_safe(emu, profile)


@pytest.mark.slow
@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM], ids=lambda s: s.name)
def test_live_stops_on_a_signal_with_the_head_safe(tmp_path: Path, head: tuple[Emulator, FaceLink, HeadProfile, Path],
                                                   speech: np.ndarray, sig: signal.Signals) -> None:
    emu, _face, profile, path = head
    env = alsa_config(tmp_path / "alsa", mic_samples=np.tile(speech, 10), rate=16_000)
    proc = subprocess.Popen([*CLI, "--head", str(path), "--port", emu.port, "--input", MIC, "--input-rate", "16000",
                             "--no-view"], env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    try:
        wait_for("the jaw moving", lambda: proc.poll() is not None or _jaw_goal_deg(emu, profile) > 3.0)
        assert proc.poll() is None, proc.stderr.read().decode(errors="replace")[-1500:]  # type: ignore[union-attr]
        proc.send_signal(sig)
        code = proc.wait(timeout=60)
        err = proc.stderr.read().decode(errors="replace")  # type: ignore[union-attr]
    finally:
        proc.kill()
    assert code == 128 + sig, err[-1500:]
    assert "Traceback" not in err and f"stopped ({sig.name})" in err, err[-1500:]
    _assert_safe(emu, profile)


@pytest.mark.slow
def test_an_unplugged_microphone_relaxes_the_mouth_and_is_reopened(
        tmp_path: Path, head: tuple[Emulator, FaceLink, HeadProfile, Path], speech: np.ndarray) -> None:
    emu, _face, profile, path = head
    env = alsa_config(tmp_path / "alsa", fifo=True)
    mic = FifoMic(tmp_path / "alsa")
    mic.play(speech)
    proc = subprocess.Popen([*CLI, "--head", str(path), "--port", emu.port, "--input", FIFO_MIC, "--input-rate",
                             "16000", "--no-view", "--json"], env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    lines: list[str] = []

    def read_err() -> None:
        for raw in proc.stderr:  # type: ignore[union-attr]
            lines.append(raw.decode(errors="replace"))

    import threading

    threading.Thread(target=read_err, daemon=True).start()
    try:
        wait_for("the jaw moving", lambda: proc.poll() is not None or _jaw_goal_deg(emu, profile) > 3.0)
        mic.unplug()
        wait_for("the loss noticed", lambda: proc.poll() is not None or any("unplugged" in ln for ln in lines))
        assert proc.poll() is None, "".join(lines)[-1500:]
        time.sleep(0.5)
        assert abs(_jaw_goal_deg(emu, profile)) < 1.0, "the mouth did not go to neutral while the input was gone"
        assert _torque(emu, profile), "the head must keep holding neutral, not go limp"
        mic.play(speech)  # plugged back in
        wait_for("the input back", lambda: proc.poll() is not None or any("is back" in ln for ln in lines))
        wait_for("the jaw moving again", lambda: proc.poll() is not None or _jaw_goal_deg(emu, profile) > 3.0)
        proc.send_signal(signal.SIGINT)
        code = proc.wait(timeout=60)
    finally:
        proc.kill()
        mic.close()
    err = "".join(lines)
    assert code == 130 and "Traceback" not in err, err[-1500:]
    assert sum("unplugged" in ln for ln in lines) == 1, err[-1500:]  # one line, not one per retry
    _assert_safe(emu, profile)


@pytest.mark.slow
def test_both_modes_measured_offsets(tmp_path: Path, speech: np.ndarray) -> None:
    """The bench's measurement, short: without a speaker the jaw follows the sound by about D + L;
    with one, it meets the speaker's sound (the issue's target is within 15 ms; loosely here)."""
    from animaface.sim.live_bench import run_once

    use(alsa_config(tmp_path / "alsa"))
    profile = generous(load_profile("dynamixel_xl330"))
    plain = run_once(speech, 16_000, 6.0, profile, None, latency_timer_ms=None)  # the generous profile's waits
    replay = run_once(speech, 16_000, 6.0, profile, NULL, latency_timer_ms=None)
    assert replay["speaker"] == NULL and replay["speaker_held_to_real_time"]
    assert plain["jaw_offset_ms"] == pytest.approx(plain["jaw_offset_expected_ms"], abs=50.0)
    assert abs(replay["jaw_offset_ms"]) < 40.0, replay
    shift = plain["jaw_offset_ms"] - replay["jaw_offset_ms"]
    assert shift == pytest.approx(replay["speaker_delay_ms"], abs=40.0)  # the speaker delay took the lateness
    for r in (plain, replay):
        assert r["frames"] > 500 and r["rss_mb_end"] > 0


def test_user_errors_are_one_line(tmp_path: Path) -> None:
    env = alsa_config(tmp_path / "alsa")
    cases = [
        (["--head", "sim", "--stdin", "--file", "x.wav"], "give one input"),
        (["--head", "sim", "--input", "no such mic"], "--input 'no such mic'"),
        (["--head", "sim", "--file", str(tmp_path / "missing.wav")], "not found"),
        (["--head", "sim", "--file", "x.wav", "--render", str(tmp_path / "x.gif")], ".mp4"),
        (["--head", "sim", "--stdin", "--rate", "10"], "--rate 10"),
    ]
    for args, expected in cases:
        proc = _run(args, env, stdin=b"")
        err = proc.stderr.decode(errors="replace")
        assert proc.returncode == 2, (args, err)
        assert expected in err and "Traceback" not in err, (args, err)
        assert len(err.strip().splitlines()) == 1, err


@pytest.mark.slow
@pytest.mark.render
def test_live_on_the_sim_face_renders_with_the_sound(tmp_path: Path) -> None:
    from animaface.sim.render import check_mp4

    out = tmp_path / "live.mp4"
    proc = _run(["--head", "sim", "--file", str(arctic_a0007()), "--speaker", NULL, "--render", str(out),
                 "--width", "160", "--height", "120", "--no-view", "--json"], alsa_config(tmp_path / "alsa"), timeout_s=300)
    r = _report(proc)
    assert r["speaker_delay_ms"] > 50
    check_mp4(out)
    probe = subprocess.run([_ffmpeg(), "-hide_banner", "-i", str(out)], capture_output=True, text=True)
    assert "Video:" in probe.stderr and "Audio:" in probe.stderr


def _ffmpeg() -> str:
    import imageio_ffmpeg

    return imageio_ffmpeg.get_ffmpeg_exe()
