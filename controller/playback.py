"""Known-ahead playback: a whole track → the servo commands to send, cycle by cycle.

The plan runs on the audio clock (t = 0 when the sound starts). With compensation each servo's
commands start early by its latency, so the plan begins before t = 0 (a lead-in) — the sink
must start driving the servos that much before it starts the sound. On hardware the plan is
played by `controller.loop.ControlLoop` through `loop.trajectory_source`; in the sim by
`sim.session`.
"""

from __future__ import annotations

import csv
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from animaface.calibration.profile import HeadProfile
from animaface.controller.latency import control_times, servo_leads
from animaface.controller.retarget import Retargeter, SafetyLimiter
from animaface.controller.track import Track


@dataclass(frozen=True, eq=False)
class ServoTrajectory:
    """Commands (degrees) per servo at control instants on the audio clock."""

    times: np.ndarray  # (T,) seconds
    names: tuple[str, ...]
    angles: np.ndarray  # (T, S) degrees

    def write_csv(self, path: str | Path) -> None:
        """One row per control cycle: time in seconds, then each servo's angle in degrees."""
        p = Path(path)
        p.parent.mkdir(parents=True, exist_ok=True)
        with p.open("w", newline="", encoding="utf-8") as f:
            w = csv.writer(f)
            w.writerow(["time", *self.names])
            for t, row in zip(self.times, self.angles):
                w.writerow([f"{t:.4f}", *(f"{a:.3f}" for a in row)])


def intended_angles(track: Track, profile: HeadProfile, times: np.ndarray) -> np.ndarray:
    """Where each servo should be at audio times `times`: the track retargeted with no lead."""
    return Retargeter(profile).angles(track.to_arkit52().sample(times))


def plan_commands(track: Track, profile: HeadProfile, compensate: bool = True, tail_s: float = 0.0) -> ServoTrajectory:
    """The safe command stream that plays `track` on `profile`'s servos.

    Servo i's command at control time τ is the track retargeted at τ + L_i (compensation) or at
    τ (none), then passed through the safety limiter starting from neutral.
    """
    period = profile.control_period_s
    leads = servo_leads(profile) if compensate else np.zeros(len(profile.servos))
    times = control_times(track.times[0] - float(leads.max()), track.times[-1] + tail_s, period)
    full = track.to_arkit52()
    per_servo = np.stack([full.sample(times + lead) for lead in leads], axis=1)  # (T, S, 52)
    desired = Retargeter(profile).angles_at(per_servo)
    limiter = SafetyLimiter(profile, period)
    commands = np.stack([limiter.step(row) for row in desired])
    return ServoTrajectory(times, profile.servo_names, commands)
