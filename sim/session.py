"""A track played into the simulated face: the control loop on sim time, rendered with its audio.

The plan (controller.playback) starts before the sound when compensation leads the servos;
the sim runs that lead-in first, then renders from audio time 0. While it runs it records
every servo's joint angle at each control cycle, so the summary can say how well the face
followed the track: RMS error per servo, and the jaw's lag by cross-correlation.
"""

from __future__ import annotations

import logging
import tempfile
from collections.abc import Iterable, Iterator
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import soundfile as sf
from rich.console import Console
from rich.progress import BarColumn, Progress, TextColumn, TimeRemainingColumn
from rich.table import Table

from typing import TYPE_CHECKING

from animaface.controller.profile import HeadProfile
from animaface.controller.errors import AnimafaceError
from animaface.controller.measure import rms, xcorr_lag_s
from animaface.controller.playback import ServoTrajectory, intended_angles, iter_plan
from animaface.controller.track import Track
from animaface.sim.render import FaceRenderer, Frame, write_mp4
from animaface.sim.simbus import SimBus

if TYPE_CHECKING:
    from animaface.controller.bake import Plan

log = logging.getLogger(__name__)


class Recording:
    """Per control cycle: audio-clock time, each servo's measured angle, lip aperture — kept as
    compact float32 blocks (a 2-hour run at 100 Hz with 8 servos holds about 30 MB)."""

    BLOCK = 4096

    def __init__(self) -> None:
        self._blocks: list[np.ndarray] = []
        self._row: list[list[float]] = []

    def add(self, t: float, angles: list[float], aperture_mm: float) -> None:
        self._row.append([t, aperture_mm, *angles])
        if len(self._row) == self.BLOCK:
            self._blocks.append(np.array(self._row, np.float64))
            self._row = []

    def _all(self) -> np.ndarray:
        rows = self._blocks + ([np.array(self._row, np.float64)] if self._row else [])
        return np.concatenate(rows) if rows else np.zeros((0, 2))

    @property
    def times(self) -> np.ndarray:
        return self._all()[:, 0]

    @property
    def aperture_mm(self) -> np.ndarray:
        return self._all()[:, 1]

    @property
    def angles(self) -> np.ndarray:
        return self._all()[:, 2:]


@dataclass(frozen=True)
class SimSummary:
    """What `animaface sim` reports after a run."""

    out: Path | None
    frames: int
    duration_s: float
    compensated: bool
    control_rate_hz: float
    rms_error_deg: dict[str, float]
    jaw_lag_ms: float
    aperture_mm: tuple[float, float]


def audio_duration_s(path: Path) -> float:
    """Length of a sound file; a one-line error when it cannot be read."""
    try:
        return float(sf.info(str(path)).duration)
    except (RuntimeError, OSError, sf.LibsndfileError) as err:
        raise AnimafaceError(f"{path}: cannot read audio ({err}); give a wav, flac, ogg or mp3 file") from None


def drive(bus: SimBus, plan: ServoTrajectory | Iterable[ServoTrajectory], frame_times: np.ndarray,
          renderer: FaceRenderer | None, rec: Recording) -> Iterator[Frame]:
    """Run the plan (whole, or its parts as `iter_plan` makes them) on sim time, yielding a rendered
    frame at each of `frame_times` (audio clock).

    Sim time and audio time differ by a constant: the sim starts at the plan's first cycle.
    """
    parts = [plan] if isinstance(plan, ServoTrajectory) else plan
    period = bus.profile.control_period_s
    offset: float | None = None  # audio time = sim time + offset
    fi = 0
    for part in parts:
        if offset is None and part.times.size:
            offset = float(part.times[0]) - bus.time_s
        for t, row in zip(part.times, part.angles):
            assert offset is not None
            bus.sync_write_goal(dict(zip(part.names, row.tolist())))
            state = bus.sync_read_state()
            rec.add(float(t), [state[n].position_deg for n in part.names], bus.face.lip_aperture_mm())
            t_next = float(t) + period
            while fi < frame_times.size and frame_times[fi] < t_next - 1e-9:
                ahead = frame_times[fi] - (bus.time_s + offset)
                if ahead > 0:
                    bus.advance(ahead)
                if renderer is not None:
                    yield renderer.render()
                fi += 1
            bus.advance(max(0.0, t_next - (bus.time_s + offset)))


def summarize(track: Track, profile: HeadProfile, rec: Recording, out: Path | None, frames: int,
              duration_s: float, compensated: bool) -> SimSummary:
    """Compare the recorded motion with where the track says each servo should be, on the audio clock."""
    times = np.array(rec.times)
    measured = np.array(rec.angles)
    keep = (times >= track.times[0]) & (times <= track.times[-1])
    ref = intended_angles(track, profile, times[keep])
    err = rms(measured[keep] - ref, axis=0)
    jaw = profile.servo_names.index("jaw") if "jaw" in profile.servo_names else 0
    lag = xcorr_lag_s(ref[:, jaw], measured[keep][:, jaw], profile.control_rate_hz)
    ap = np.array(rec.aperture_mm)[keep]
    return SimSummary(out, frames, duration_s, compensated, profile.control_rate_hz,
                      dict(zip(profile.servo_names, map(float, err))), lag * 1e3,
                      (float(ap.min()), float(ap.max())))


def run_sim(track: Track, profile: HeadProfile, out: Path | None, audio: np.ndarray | Path | None = None,
            compensate: bool = True, width: int = 640, height: int = 480, fps: int = 30,
            progress: bool = True, audio_rate: int = 16_000) -> SimSummary:
    """Play `track` into the sim face through retargeting and write `out` (MP4, with `audio`: mono
    samples at `audio_rate`, or a sound file).

    With `out` None nothing is rendered (fast: for tests and measurements).
    """
    if profile.bus.kind != "sim":
        log.info("playing %s's mapping on the sim face", profile.name)
    duration = track.times[-1]
    if isinstance(audio, np.ndarray):
        duration = max(duration, audio.size / audio_rate)
    elif audio is not None:
        duration = max(duration, audio_duration_s(audio))
    plan = iter_plan([track], profile, compensate=compensate, tail_s=duration - track.times[-1] + 0.05)
    frames, rec = _drive_and_film(profile, plan, duration, out, audio, audio_rate, width, height, fps, progress)
    return summarize(track, profile, rec, out, frames, duration, compensate)


def _drive_and_film(profile: HeadProfile, commands: ServoTrajectory | Iterable[ServoTrajectory], duration: float, out: Path | None,
                    sound: np.ndarray | Path | None, sound_rate: int, width: int, height: int, fps: int,
                    progress: bool) -> tuple[int, Recording]:
    """Drive the sim face with `commands` (what `drive` takes) for `duration` seconds, recording it,
    and film it into `out` with `sound` (mono samples at `sound_rate`, or a sound file); with `out`
    None nothing is rendered. Returns the frames written and the recording."""
    n_frames = int(np.floor(duration * fps)) + 1
    frame_times = np.arange(n_frames) / fps if out is not None else np.array([])
    rec = Recording()
    with SimBus(profile) as bus, tempfile.TemporaryDirectory() as tmp:
        if out is None:
            for _ in drive(bus, commands, frame_times, None, rec):
                pass
            return 0, rec
        path: Path | None = None
        if isinstance(sound, np.ndarray):  # the samples as heard, muxed from a temporary WAV
            if sound.size:
                path = Path(tmp) / "sound.wav"
                sf.write(path, sound, sound_rate, subtype="PCM_16")
        elif sound is not None:
            path = Path(sound)
        with FaceRenderer(bus.face, width, height) as cam:
            frames_iter = drive(bus, commands, frame_times, cam, rec)
            frames = (_with_progress(frames_iter, n_frames, out, fps, path) if progress
                      else write_mp4(frames_iter, fps, out, path))
    return frames, rec


def _with_progress(frames: Iterator[Frame], n_frames: int, out: Path, fps: int, audio: Path | None) -> int:
    columns = (TextColumn("rendering {task.fields[name]}"), BarColumn(), TextColumn("{task.completed}/{task.total} frames"),
               TimeRemainingColumn())
    with Progress(*columns, console=Console(stderr=True), transient=False) as bar:
        task = bar.add_task("render", total=n_frames, name=out.name)

        def counted() -> Iterator[Frame]:
            for frame in frames:
                yield frame
                bar.advance(task)

        return write_mp4(counted(), fps, out, audio)


def print_summary(summary: SimSummary, console: Console) -> None:
    """The run's numbers as a person reads them."""
    mode = "with latency compensation" if summary.compensated else "without latency compensation"
    if summary.out is not None:
        console.print(f"wrote {summary.out}: {summary.frames} frames, {summary.duration_s:.2f} s, {mode}")
    table = Table(title="tracking error")
    table.add_column("servo")
    table.add_column("RMS error °", justify="right")
    for name, err in summary.rms_error_deg.items():
        table.add_row(name, f"{err:.2f}")
    console.print(table)
    console.print(f"jaw lag behind the track: {summary.jaw_lag_ms:+.1f} ms (cross-correlation; "
                  f"control period {1e3 / summary.control_rate_hz:.0f} ms)")
    console.print(f"lip aperture: {summary.aperture_mm[0]:.1f}–{summary.aperture_mm[1]:.1f} mm")


def render_plan(plan: "Plan", out: Path, width: int = 640, height: int = 480, fps: int = 30,
                progress: bool = True) -> SimSummary:
    """A baked show played into the sim face on sim time and written as an MP4 with its sound; the
    summary compares the face with where the plan meant each servo to be."""
    traj = ServoTrajectory(plan.times, plan.names, plan.commands.astype(np.float64))
    duration = max(plan.sound_s, plan.cues[-1].end_s if plan.cues else 0.0)
    frames, rec = _drive_and_film(plan.head, traj, duration, out, plan.sound, plan.sound_rate, width, height, fps,
                                  progress)
    keep = (rec.times >= 0.0) & (rec.times <= duration)
    rows = np.searchsorted(plan.times, rec.times[keep] - 1e-9)
    ref = plan.intended[np.clip(rows, 0, len(plan.times) - 1)].astype(np.float64)
    measured = rec.angles[keep]
    names = plan.names
    jaw = names.index("jaw") if "jaw" in names else 0
    lag = xcorr_lag_s(ref[:, jaw], measured[:, jaw], plan.head.control_rate_hz)
    ap = rec.aperture_mm[keep]
    return SimSummary(out, frames, duration, True, plan.head.control_rate_hz,
                      dict(zip(names, map(float, rms(measured - ref, axis=0)))), lag * 1e3,
                      (float(ap.min()), float(ap.max())))
