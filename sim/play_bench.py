"""`animaface bench play`: playback measured on the emulator linked to the MuJoCo face.

* A/V offset: a show of several cues (TTS lines, a real recording, a capture with its sound,
  pauses) played through the real dynamixel_sdk onto emulated servos that move the face; the
  face's jaw, sampled as the emulator steps it, is put on the show clock the sound card gave each
  cycle and cross-correlated with where the jaw should be when that sound is heard — in 3 s windows
  (the p99 of |offset|) and per cue (drift: first vs last cue).
* Start: from spawning `animaface play` to its first sound, for a baked plan, an unbaked 10-cue
  show (the bake) and the same show again (from the cache).
* Stop: SIGINT to a playing `animaface play` → sound off, every joint at neutral, torque off.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import soundfile as sf

from animaface.controller.bake import Plan, bake, save_plan
from animaface.controller.bus import open_bus
from animaface.controller.bus.tables import model as lookup_model
from animaface.controller.measure import xcorr_lag_s
from animaface.controller.player import Cycle, PlayResult, play_plan
from animaface.controller.profile import HeadProfile, load_profile
from animaface.controller.show import load_show
from animaface.controller.stopping import driving
from animaface.sim.emulator import EmulatedServo, Emulator
from animaface.sim.facelink import FaceLink

HEAD = "dynamixel_xl330"
LINES = ("Welcome to the museum.", "This head moves its jaw, lips and cheeks with the voice.",
         "Please step a little closer.", "Thank you for visiting, and goodbye.")


def write_show(folder: Path, seconds: float, head: str = HEAD, max_cues: int | None = None) -> Path:
    """A show of several cue kinds, about `seconds` long (or of `max_cues` cues), made of the shipped
    recording, TTS lines and the demo's capture; returns the script's path."""
    from animaface.controller.sample import demo_sample
    from animaface.controller.samples import arctic_a0007
    from animaface.controller.track import Track
    from animaface.controller.trackio import write_track

    folder.mkdir(parents=True, exist_ok=True)
    sound, rate, track = demo_sample()
    keep = track.times <= 4.0
    write_track(Track(track.times[keep], track.names, track.values[keep]), folder / "take.csv")
    sf.write(folder / "take.wav", sound[: int(4.0 * rate)], rate)
    sf.write(folder / "arctic.wav", *sf.read(arctic_a0007()))
    cues: list[str] = []
    total, i = 0.0, 0
    pattern = ("say", "audio", "pause", "track", "say", "audio")
    lengths = {"say": 2.5, "audio": 3.3, "pause": 0.6, "track": 4.0}
    while total < seconds and (max_cues is None or len(cues) < max_cues):
        kind = pattern[i % len(pattern)]
        if kind == "say":
            cues.append(f"  - say: {json.dumps(LINES[(i // 3) % len(LINES)])}")
        elif kind == "audio":
            cues.append("  - audio: arctic.wav" + ("\n    gain_db: -6" if i % 2 else ""))
        elif kind == "pause":
            cues.append("  - pause: 0.6")
        else:
            cues.append("  - track: take.csv\n    audio: take.wav")
        total += lengths[kind]
        i += 1
    script = folder / "show.yaml"
    script.write_text(f"head: {head}\ndefaults:\n  voice: espeak:en-us\ncues:\n" + "\n".join(cues) + "\n",
                      encoding="utf-8")
    return script


class JawRecorder:
    """Wraps the face link: after each emulator step, the jaw joint's angle and when it was."""

    def __init__(self, face: FaceLink, joint: str) -> None:
        self.face, self.joint = face, joint
        self.rows: list[tuple[float, float]] = []

    def __call__(self, goals: dict[int, int], dt: float) -> dict[int, int]:
        out = self.face(goals, dt)
        self.rows.append((time.monotonic(), self.face.bus.face.joint_deg(self.joint)))
        return out


def _emulator(profile: HeadProfile) -> tuple[Emulator, FaceLink]:
    face = FaceLink(profile)
    servos = [EmulatedServo(lookup_model(s.model), s.id, baud=profile.bus.baud) for s in profile.servos]
    return Emulator("dynamixel", servos), face


def _offsets(plan: Plan, cycles: list[tuple[float, float]], jaw: list[tuple[float, float]]) -> dict[str, object]:
    """Jaw motion against the sound, on the show clock."""
    j = plan.names.index("jaw")
    due = np.array(cycles)  # (show time, monotonic instant it was heard)
    order = np.argsort(due[:, 1])
    rows = np.array(jaw)
    show_t = np.interp(rows[:, 0], due[order, 1], due[order, 0])
    grid = np.arange(max(0.0, show_t[0]), show_t[-1], 0.002)  # 500 Hz on the show clock
    measured = np.interp(grid, show_t, rows[:, 1])
    ref = np.interp(grid, plan.times, plan.intended[:, j].astype(np.float64))

    def lag(a: float, b: float) -> float:
        k = (grid >= a) & (grid < b)
        if k.sum() < 200 or np.ptp(ref[k]) < 2.0:
            return float("nan")
        return xcorr_lag_s(ref[k], measured[k], 500.0, max_lag_s=0.15) * 1e3

    windows = [lag(a, a + 3.0) for a in np.arange(0.0, grid[-1] - 3.0, 1.0)]
    windows = [w for w in windows if np.isfinite(w)]
    per_cue = [(c.label, lag(c.start_s, c.end_s)) for c in plan.cues if c.kind != "pause"]
    per_cue = [(label, v) for label, v in per_cue if np.isfinite(v)]
    w = np.abs(np.array(windows)) if windows else np.array([np.nan])
    return {
        "windows": len(windows),
        "offset_ms_p50": float(np.median(windows)) if windows else None,
        "abs_offset_ms_p99": float(np.percentile(w, 99)),
        "per_cue_ms": {label: round(v, 1) for label, v in per_cue},
        "drift_first_to_last_cue_ms": (per_cue[-1][1] - per_cue[0][1]) if len(per_cue) >= 2 else None,
    }


def av_offset(plan: Plan, audio_device: str | None) -> dict[str, object]:
    """Play the plan on the emulator linked to the face and measure the jaw against the sound."""
    profile = plan.head
    emu, face = _emulator(profile)
    rec = JawRecorder(face, profile.servo("jaw").joint)
    cycles: list[tuple[float, float]] = []

    def on_cycle(c: Cycle) -> None:
        cycles.append((c.show_s, c.due_monotonic))

    with emu:
        emu.link(rec, rate_hz=500.0)
        bus = open_bus(profile, emu.port)
        result = PlayResult()
        with driving(bus, connect=False):
            play_plan(plan, bus, audio_device=audio_device, on_cycle=on_cycle, result=result)
        report = bus.report()
    out = _offsets(plan, cycles, rec.rows)
    out.update(show_s=round(plan.end_s, 1), cues=len(plan.cues), loop=result.loop_stats[0], sound=result.sound,
               bus=report.stats)
    return out


def _spawn_play(args: list[str], env: dict[str, str]) -> tuple[subprocess.Popen, float]:
    t = time.monotonic()
    p = subprocess.Popen([sys.executable, "-m", "animaface.sim", "play", *args], env=env,
                         stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    return p, t


def _first_sound(args: list[str], env: dict[str, str], report: Path) -> float:
    p, t = _spawn_play([*args, "--report", str(report)], env)
    _, err = p.communicate(timeout=600)
    if p.returncode != 0:
        raise RuntimeError(f"play failed: {err.strip()[-500:]}")
    return json.loads(report.read_text())["first_sound_monotonic"] - t


def start_times(script: Path, plan_path: Path, port: str, audio: list[str], tmp: Path) -> dict[str, float]:
    """Seconds from spawning `play` to its first sound: baked plan; unbaked show (fresh cache); cached."""
    env = dict(os.environ, ANIMAFACE_CACHE=str(tmp / "cache"))
    report = tmp / "report.json"
    return {
        "baked_plan_s": _first_sound([str(plan_path), "--port", port, *audio], env, report),
        "unbaked_show_s": _first_sound([str(script), "--port", port, *audio], env, report),
        "cached_show_s": _first_sound([str(script), "--port", port, *audio], env, report),
    }


def stop_time(plan_path: Path, profile: HeadProfile, audio: list[str], tmp: Path) -> dict[str, float | None]:
    """SIGINT 3 s into a play; until every joint is at neutral and every servo's torque is off."""
    emu, face = _emulator(profile)
    report = tmp / "stop.json"
    with emu:
        emu.link(face, rate_hz=500.0)
        p, _ = _spawn_play([str(plan_path), "--port", emu.port, *audio, "--report", str(report)], dict(os.environ))
        time.sleep(3.0)
        neutral_at = torque_at = None
        sent = time.monotonic()
        p.send_signal(signal.SIGINT)
        while time.monotonic() - sent < 5.0 and (neutral_at is None or torque_at is None):
            now = time.monotonic()
            with face.lock:
                at = [abs(face.bus.face.joint_deg(s.joint) - s.neutral_deg) < 1.5 for s in profile.servos]
            if neutral_at is None and all(at):
                neutral_at = now
            if torque_at is None and all(emu.servo(s.id).get_register("torque_enable") == 0 for s in profile.servos):
                torque_at = now
            time.sleep(0.001)
        p.communicate(timeout=30)
    data = json.loads(report.read_text()) if report.is_file() else {}
    closed = data.get("sound_closed_monotonic")
    return {
        "exit_code": p.returncode,
        "sound_off_ms": (closed - sent) * 1e3 if closed else None,
        "neutral_ms": (neutral_at - sent) * 1e3 if neutral_at else None,
        "torque_off_ms": (torque_at - sent) * 1e3 if torque_at else None,
    }


def run_bench(seconds: float, audio_device: str | None) -> dict[str, object]:
    """Every playback figure, JSON-friendly."""
    profile = load_profile(HEAD)
    audio = ["--audio-device", audio_device] if audio_device else []
    with tempfile.TemporaryDirectory() as d:
        tmp = Path(d)
        script = write_show(tmp / "show", seconds)
        t = time.perf_counter()
        plan = bake(load_show(script), profile)
        bake_s = time.perf_counter() - t
        save_plan(plan, tmp / "show.plan")
        ten = write_show(tmp / "ten", 1e9, max_cues=10)
        av = av_offset(plan, audio_device)
        emu, face = _emulator(profile)
        with emu:
            emu.link(face, rate_hz=200.0)
            starts = start_times(ten, tmp / "show.plan", emu.port, audio, tmp)
        stop = stop_time(tmp / "show.plan", profile, audio, tmp)
    return {"head": HEAD, "show_bake_s": round(bake_s, 2), "av": av, "start": starts, "stop": stop}
