"""Known-ahead playback: a whole track → the servo commands to send, cycle by cycle.

The plan runs on the audio clock (t = 0 when the sound starts). With compensation each servo's
commands start early by its latency, so the plan begins before t = 0 (a lead-in) — the sink
must start driving the servos that much before it starts the sound. On hardware the plan is
played by `controller.loop.ControlLoop` through `loop.trajectory_source`; in the sim by
`sim.session`.
"""

from __future__ import annotations

import csv
import math
from collections.abc import Iterable, Iterator
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from animaface.controller.profile import HeadProfile
from animaface.controller.arkit import ARKIT_NAMES
from animaface.controller.errors import TrackError
from animaface.controller.files import output_file
from animaface.controller.latency import servo_leads
from animaface.controller.retarget import Retargeter
from animaface.controller.safety import SafetyLimiter
from animaface.controller.track import Track


PLAN_CYCLES = 2048
"""Control cycles planned at a time: a plan of any length is made in constant memory."""


@dataclass(frozen=True, eq=False)
class ServoTrajectory:
    """Commands (degrees) per servo at control instants on the audio clock (a whole plan or a part)."""

    times: np.ndarray  # (T,) seconds
    names: tuple[str, ...]
    angles: np.ndarray  # (T, S) degrees

    def write_csv(self, path: str | Path, *, inputs: Iterable[str | Path | None] = ()) -> None:
        """One row per control cycle: time in seconds, then each servo's angle in degrees."""
        write_plan_csv([self], path, inputs=inputs)


def write_plan_csv(parts: Iterable[ServoTrajectory], path: str | Path, *,
                   inputs: Iterable[str | Path | None] = ()) -> tuple[int, float, tuple[str, ...]]:
    """A plan's parts, as they come, into one CSV (written whole or not at all); returns (cycles,
    first time, servo names)."""
    cycles, first, names = 0, math.nan, ()
    with output_file(path, inputs=inputs) as tmp, tmp.open("w", newline="", encoding="utf-8") as f:
        w = csv.writer(f)
        for part in parts:
            if cycles == 0:
                names, first = part.names, float(part.times[0]) if part.times.size else math.nan
                w.writerow(["time", *names])
            for t, row in zip(part.times, part.angles):
                w.writerow([f"{t:.4f}", *(f"{a:.3f}" for a in row)])
            cycles += part.times.size
    return cycles, first, names


def intended_angles(track: Track, profile: HeadProfile, times: np.ndarray) -> np.ndarray:
    """Where each servo should be at audio times `times`: the track retargeted with no lead."""
    return Retargeter(profile).angles(track.to_arkit52().sample(times))


def iter_plan(chunks: Iterable[Track], profile: HeadProfile, compensate: bool = True, tail_s: float = 0.0,
              cycles: int = PLAN_CYCLES, limiter: SafetyLimiter | None = None) -> Iterator[ServoTrajectory]:
    """The safe command stream that plays a track, given as consecutive chunks (a reader's), part by
    part of at most `cycles` cycles; memory stays constant however long the track.

    Servo i's command at control time τ is the track retargeted at τ + L_i (compensation) or at
    τ (none), then passed through the safety limiter starting from neutral. The plan starts
    max L_i before the track and ends `tail_s` after it (the track's last frame held). `limiter`:
    the safety stage to use (fresh, from neutral, by default), so a caller can read its report.
    """
    period = profile.control_period_s
    leads = servo_leads(profile) if compensate else np.zeros(len(profile.servos))
    lo, hi = float(leads.min()), float(leads.max())
    retarget = Retargeter(profile)
    limiter = limiter if limiter is not None else SafetyLimiter(profile, period)
    window: Track | None = None  # the frames the next cycles still sample
    k = None  # the next control cycle's index (time k · period)

    def part(k_end: int) -> ServoTrajectory:
        nonlocal k
        assert window is not None and k is not None
        times = np.arange(k, k_end) * period
        per_servo = np.stack([window.sample(times + lead) for lead in leads], axis=1)  # (T, S, 52)
        commands = np.stack([limiter.step(row) for row in retarget.angles_at(per_servo)])
        k = k_end
        return ServoTrajectory(times, profile.servo_names, commands)

    for chunk in chunks:
        full = chunk.to_arkit52()
        if window is None:
            window = full
            k = math.floor((full.times[0] - hi) / period + 1e-9)
        else:
            window = Track(np.concatenate([window.times, full.times]), ARKIT_NAMES,
                           np.concatenate([window.values, full.values]))
        assert k is not None
        # cycles whose every sample lies at or before the window's last frame are final now
        ready = math.floor((window.times[-1] - hi) / period + 1e-9) + 1
        while k < ready:
            yield part(min(ready, k + cycles))
        # keep the frames the next cycle's earliest sample (k·period + min lead) interpolates from
        keep = max(0, int(np.searchsorted(window.times, k * period + lo, side="right")) - 1)
        window = Track(window.times[keep:], ARKIT_NAMES, window.values[keep:])
    if window is None or k is None:
        raise TrackError("a track needs at least one frame to plan")
    end = math.ceil((window.times[-1] + tail_s) / period - 1e-9) + 1
    while k < end:
        yield part(min(end, k + cycles))


def plan_commands(track: Track, profile: HeadProfile, compensate: bool = True, tail_s: float = 0.0) -> ServoTrajectory:
    """The whole plan of a track held in memory (see `iter_plan`)."""
    parts = list(iter_plan([track], profile, compensate, tail_s))
    return ServoTrajectory(np.concatenate([p.times for p in parts]), profile.servo_names,
                           np.concatenate([p.angles for p in parts]))
