"""Live lip-sync onto the simulated face: the face in real time, a recording of what the live path
sent and heard, and its MP4 — the face replayed on sim time through the same servo dynamics from
the goals sent live, with the sound as it was heard (delayed by the speaker delay with --speaker).

Rendering after the run, not during it, keeps the renderer's tens of milliseconds per frame out of
the real-time loop; the video shows the motion the goals make, with the timing they were sent with.
"""

from __future__ import annotations

import logging
import tempfile
import threading
import time
from collections.abc import Mapping
from pathlib import Path

import numpy as np
import soundfile as sf

from animaface.controller.bus.base import ServoState
from animaface.controller.playback import ServoTrajectory
from animaface.controller.profile import HeadProfile
from animaface.sim.simbus import SimBus

log = logging.getLogger(__name__)


class LiveSimBus(SimBus):
    """The sim face on the wall clock: before each transaction the sim catches up with real time."""

    def connect(self) -> None:
        super().connect()
        self._wall0 = time.monotonic() - self.time_s

    def _catch_up(self) -> None:
        behind = time.monotonic() - self._wall0 - self.time_s
        if behind > 0:
            self.advance(min(behind, 1.0))  # after a long stall, do not simulate the whole gap
            if behind > 1.0:
                self._wall0 = time.monotonic() - self.time_s

    def sync_write_goal(self, targets_deg: Mapping[str, float]) -> None:
        self._catch_up()
        super().sync_write_goal(targets_deg)

    def sync_read_state(self) -> dict[str, ServoState]:
        self._catch_up()
        return super().sync_read_state()


class LiveRecording:
    """What a live run sent (goals per cycle, monotonic time) and heard (sound as it arrived), bounded
    by `max_s` seconds (older rows are dropped: a render covers the last `max_s`)."""

    def __init__(self, names: tuple[str, ...], rate: int, max_s: float = 1800.0) -> None:
        self.names = names
        self.rate = int(rate)
        self.max_rows = int(max_s * 200)
        self._lock = threading.Lock()
        self.times: list[float] = []
        self.rows: list[np.ndarray] = []
        self.sound: list[np.ndarray] = []
        self.sound_n = 0
        self.sound_first: float | None = None  # arrival of the first sample
        self.max_samples = int(max_s * self.rate)

    def on_cycle(self, t: float, commands: np.ndarray) -> None:
        with self._lock:
            self.times.append(t)
            self.rows.append(np.asarray(commands, np.float32).copy())
            if len(self.times) > self.max_rows:
                del self.times[: self.max_rows // 10], self.rows[: self.max_rows // 10]

    def on_sound(self, samples: np.ndarray, t_last: float) -> None:
        with self._lock:
            if self.sound_first is None:
                self.sound_first = t_last - (samples.size - 1) / self.rate
            if self.sound_n + samples.size <= self.max_samples:
                self.sound.append(samples.copy())
                self.sound_n += samples.size


def render_live(rec: LiveRecording, profile: HeadProfile, out: Path, *, sound_delay_s: float = 0.0,
                width: int = 640, height: int = 480, fps: int = 30) -> int:
    """The recorded run as an MP4: goals replayed on the sim face (sim time), the sound placed where
    it was heard (arrival + `sound_delay_s`). Returns the frames written."""
    from animaface.controller.errors import AnimafaceError
    from animaface.sim.render import FaceRenderer, write_mp4
    from animaface.sim.session import Recording, drive

    if len(rec.times) < 2:
        raise AnimafaceError(f"--render {out}: the run was too short to render (no control cycles)")
    t0 = rec.times[0]
    times = np.array(rec.times) - t0
    rows = np.array(rec.rows)
    period = profile.control_period_s
    grid = np.arange(0.0, times[-1] + 1e-9, period)
    idx = np.clip(np.searchsorted(times, grid, side="right") - 1, 0, len(times) - 1)
    plan = ServoTrajectory(grid, rec.names, rows[idx])
    n_frames = int(np.floor(grid[-1] * fps)) + 1
    frame_times = np.arange(n_frames) / fps
    with tempfile.TemporaryDirectory() as tmp:
        sound_path: Path | None = None
        if rec.sound and rec.sound_first is not None:
            start = rec.sound_first + sound_delay_s - t0  # where the first sample is heard, video time
            x = np.concatenate(rec.sound)
            lead = int(round(start * rec.rate))
            x = np.concatenate([np.zeros(lead, np.float32), x]) if lead >= 0 else x[-lead:]
            sound_path = Path(tmp) / "live.wav"
            sf.write(sound_path, x[: int((grid[-1] + 1.0 / fps) * rec.rate)], rec.rate)
        with SimBus(profile) as bus, FaceRenderer(bus.face, width, height) as cam:
            return write_mp4(drive(bus, plan, frame_times, cam, Recording()), fps, out, sound_path)
