"""`animaface bench live`: a real recording, paced as a microphone, through the live path onto the
servo emulator linked to the MuJoCo face (the real dynamixel_sdk over a pty, in this process).

Measured per run (with and without a speaker):
* latency: each frame's sample arrival → the end of the bus write that first carries it;
* the jaw's offset: the face's jaw joint (as the emulator's link moves it) against the jaw the
  model's frames ask for, on the sound's timeline — the input's arrival timeline without a
  speaker, the speaker's output timeline (when each sample was heard) with one;
* CPU of the live path (the process, less the emulator's serving thread, which stands for the
  servos and the face) and of the whole process, as % of one core; deadline misses; RSS at the
  start and the end; how long a stop takes to neutral, torque off.
"""

from __future__ import annotations

import gc
from array import array
import logging
import os
import resource
import threading
import time
from collections.abc import Callable, Iterator, Mapping
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from animaface.controller.bus.dynamixel import DynamixelBus
from animaface.controller.bus.tables import model as lookup_model
from animaface.controller.profile import HeadProfile, load_profile
from animaface.sim.emulator import EmulatedServo, Emulator
from animaface.sim.facelink import FaceLink

log = logging.getLogger(__name__)

JAW = "jaw"


@dataclass
class JawTrace:
    """The face's jaw angle by monotonic time, as the emulator's link moves it (compact arrays)."""

    times: array = field(default_factory=lambda: array("d"))
    deg: array = field(default_factory=lambda: array("d"))


class RecordingLink:
    """A FaceLink that also notes the jaw joint's angle at every step."""

    def __init__(self, face: FaceLink, joint: str, trace: JawTrace) -> None:
        self.face, self.joint, self.trace = face, joint, trace

    def __call__(self, goals: Mapping[int, int], dt: float) -> dict[int, int]:
        out = self.face(goals, dt)
        with self.face.lock:
            deg = self.face.bus.face.joint_deg(self.joint)
        self.trace.times.append(time.monotonic())
        self.trace.deg.append(deg)
        return out


@contextmanager
def emulated_head(profile: HeadProfile, trace: JawTrace | None = None, latency_timer_ms: float | None = 2.0
                  ) -> Iterator[tuple[DynamixelBus, Emulator]]:
    """The profile's Dynamixel servos on an emulator linked to the MuJoCo face, and the real driver
    on its pty (connected; `latency_timer_ms` None: the profile's); the emulator is stopped on the way out."""
    face = FaceLink(profile)
    servos = [EmulatedServo(lookup_model(s.model), s.id, baud=profile.bus.baud) for s in profile.servos]
    joint = next(s.joint for s in profile.servos if s.name == JAW)
    with Emulator("dynamixel", servos) as emu:
        emu.link(RecordingLink(face, joint, trace) if trace is not None else face, rate_hz=200.0)
        options = {"latency_timer_ms": latency_timer_ms} if latency_timer_ms is not None else {}
        bus = DynamixelBus(profile, port=emu.port, retries=2, **options)
        bus.connect()
        yield bus, emu


def _thread_cpu_s(native_id: int | None) -> float:
    """CPU seconds (user + system) of one thread of this process, from /proc."""
    if native_id is None:
        return 0.0
    try:
        fields = Path(f"/proc/self/task/{native_id}/stat").read_text().rsplit(")", 1)[1].split()
    except OSError:
        return 0.0
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def _rss_mb() -> float:
    return int(Path("/proc/self/statm").read_text().split()[1]) * os.sysconf("SC_PAGE_SIZE") / 2**20


def _jaw_offset_s(audio: np.ndarray, want: np.ndarray, trace: JawTrace, heard: Callable[[float], float],
                  rate_hz: float = 100.0) -> float:
    """How late the face's jaw follows the jaw the frames ask for (`want` at audio times `audio`), on
    the timeline `heard(audio_s)` → monotonic time the sound at audio_s was heard (cross-correlation,
    ms resolution)."""
    from animaface.controller.measure import xcorr_lag_s

    keep = audio >= 0
    audio, want = audio[keep], want[keep]
    grid = np.arange(audio[0] + 0.5, audio[-1] - 0.5, 1.0 / rate_hz)
    ref = np.interp(grid, audio, want)
    when = np.array([heard(a) for a in grid], np.float64)
    ok = np.isfinite(when)
    t, d = np.array(trace.times), np.array(trace.deg)
    measured = np.interp(when[ok], t, d)
    return xcorr_lag_s(ref[ok], measured, rate_hz, max_lag_s=0.4)


def run_once(samples: np.ndarray, rate: int, seconds: float, profile: HeadProfile, speaker: str | int | None,
             model: Path | None = None, latency_timer_ms: float | None = 2.0) -> dict[str, Any]:
    """One run of `seconds` (the recording repeated, half a second of silence between) with or
    without a speaker; the figures as JSON-friendly numbers (`latency_timer_ms` None: the profile's
    waits, for a busy machine)."""
    from animaface.controller.listen import SamplesInput
    from animaface.controller.live import LiveEngine
    from animaface.controller.stopping import driving

    trace = JawTrace()
    repeat = int(np.ceil(seconds / (samples.size / rate + 0.5)))
    source = SamplesInput(samples, rate, name="recording", repeat=repeat, gap_s=0.5)
    from animaface.controller.retarget import Retargeter

    retarget = Retargeter(profile)
    jaw = profile.servo_names.index(JAW)
    wanted_t, wanted_deg = array("d"), array("d")  # audio time, the jaw angle its frame asks for
    arrivals_n, arrivals_t = array("d"), array("d")  # samples in so far, arrival of the last
    counted = [0]

    def on_sound(x: np.ndarray, t_last: float) -> None:
        counted[0] += x.size
        arrivals_n.append(counted[0])
        arrivals_t.append(t_last)

    def on_frames(audio_s: np.ndarray, values: np.ndarray) -> None:
        wanted_t.extend(audio_s.tolist())
        wanted_deg.extend(retarget.angles(values)[:, jaw].tolist())

    rss: dict[str, float] = {}

    by_minute: list[float] = []
    running = threading.Event()
    running.set()

    def note_rss() -> None:  # once the run is warm (models loaded, buffers made), then every minute
        time.sleep(min(2.0, seconds / 4))
        rss["start"] = _rss_mb()
        while running.is_set():
            by_minute.append(round(_rss_mb(), 1))
            for _ in range(600):
                if not running.is_set():
                    return
                time.sleep(0.1)

    with emulated_head(profile, trace, latency_timer_ms) as (bus, emu), driving(bus, connect=False):
        engine = LiveEngine(profile, bus, source, model=model, speaker=speaker, on_sound=on_sound,
                            on_frames=on_frames, heard_log_s=seconds + 10)
        serving = getattr(emu, "_thread", None)
        serve_id = serving.native_id if serving is not None else None
        gc.collect()
        threading.Thread(target=note_rss, daemon=True).start()
        cpu0, emu_cpu0, wall0 = time.process_time(), _thread_cpu_s(serve_id), time.monotonic()
        engine.run(duration_s=seconds)
        wall = time.monotonic() - wall0
        cpu = time.process_time() - cpu0
        emu_cpu = _thread_cpu_s(serve_id) - emu_cpu0
        rss["end"] = _rss_mb()
        running.clear()
        buffers_mb = 8 * (len(trace.times) * 2 + len(wanted_t) * 2 + len(arrivals_n) * 2) / 2**20
        t_stop = time.monotonic()
    stop_s = time.monotonic() - t_stop
    report = engine.report()

    if engine.speaker is not None:
        idx, when = engine.speaker.heard_log()

        def heard(audio_s: float) -> float:
            i = int(np.searchsorted(idx, audio_s * rate, side="right")) - 1
            return float("nan") if i < 0 else float(when[i] + (audio_s * rate - idx[i]) / rate)
    else:
        heard = _arrival_timeline(np.array(arrivals_n), np.array(arrivals_t), rate)
    offset = _jaw_offset_s(np.array(wanted_t), np.array(wanted_deg), trace, heard)
    jaw_lead = next(s.latency.total_s for s in profile.servos if s.name == JAW)
    report.update(
        speaker=engine.speaker.device.name if engine.speaker is not None else None,
        seconds=wall,
        jaw_offset_ms=offset * 1e3,
        jaw_offset_expected_ms=0.0 if engine.speaker is not None else (engine.model_latency_s + jaw_lead) * 1e3,
        cpu_live_percent_of_one_core=100.0 * (cpu - emu_cpu) / wall,
        cpu_process_percent_of_one_core=100.0 * cpu / wall,
        rss_mb_start=rss.get("start"),
        rss_mb_end=rss.get("end"),
        bench_buffers_mb=buffers_mb,
        rss_mb_by_minute=by_minute,
        stop_to_torque_off_ms=stop_s * 1e3,
        loop=engine.loop_stats.summary() if engine.loop_stats is not None else {},
    )
    return report


def _arrival_timeline(ns: np.ndarray, ts: np.ndarray, rate: int) -> Callable[[float], float]:
    """audio_s → when the sample at audio_s arrived, from the arrival log (binary search)."""

    def heard(audio_s: float) -> float:
        idx = audio_s * rate
        i = int(np.searchsorted(ns, idx, side="right"))
        if i >= ns.size:
            return float("nan")
        return float(ts[i] - (ns[i] - 1 - idx) / rate)

    return heard


def run_bench(seconds: float = 30.0, speaker: str | int | None = None, head: str = "dynamixel_xl330",
              audio: Path | None = None, model: Path | None = None, both: bool = True) -> dict[str, Any]:
    """Without a speaker, then (when `both`) with `speaker` (an output device; the default one when None)."""
    from animaface.controller.samples import arctic_a0007
    from animaface.controller.sound import read_sound

    profile = load_profile(head)
    samples, rate = read_sound(audio or arctic_a0007())
    out: dict[str, Any] = {"head": profile.name, "recording": str(audio or "CMU ARCTIC a0007 (repeated)"),
                           "seconds_per_run": seconds, "cpus": os.cpu_count(),
                           "load_average_1min_before": os.getloadavg()[0]}
    out["without_speaker"] = run_once(samples, rate, seconds, profile, None, model)
    if both:
        out["with_speaker"] = run_once(samples, rate, seconds, profile, speaker if speaker is not None else "", model)
    out["peak_rss_mb"] = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    return out
