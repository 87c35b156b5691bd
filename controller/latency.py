"""Latency compensation: when to send each servo's command so the mouth meets the sound.

Each servo i lags its command by L_i = dead time + time constant (the profile's latency model;
for a first-order lag the time constant is the delay seen by slow, smooth motion). Two cases:

* Known ahead (files, scripts, TTS): the command for audio time t is sent at t − L_i, i.e. at
  control time τ the servo is given the track's value at τ + L_i. `ServoPlan` does this.
* Live: the future is unknown. If the voice is replayed through the robot's speaker, delay the
  speaker by max_i(D + L_i) and each servo by the remainder, so they meet (`LivePlan`,
  `DelayLine`). If listeners hear the talker directly, nothing can be delayed: D is kept small
  and the model may be trained to predict ahead.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass

import numpy as np

from animaface.controller.profile import HeadProfile


def servo_leads(profile: HeadProfile) -> np.ndarray:
    """L_i for each servo, seconds, in profile order."""
    return np.array([s.latency.total_s for s in profile.servos])


def control_times(start_s: float, end_s: float, period_s: float) -> np.ndarray:
    """Control instants k·period covering [start_s, end_s] on the audio clock (t = 0 at audio start)."""
    k0 = math.floor(start_s / period_s + 1e-9)
    k1 = math.ceil(end_s / period_s - 1e-9)
    return np.arange(k0, k1 + 1) * period_s


@dataclass(frozen=True)
class LivePlan:
    """Delays for live input: the speaker's, and each servo's command delay (seconds)."""

    speaker_delay_s: float
    servo_delay_s: dict[str, float]
    model_latency_s: float

    def servo_delay_cycles(self, period_s: float) -> dict[str, int]:
        """Each servo's delay as whole control cycles (what a DelayLine takes)."""
        return {n: int(round(d / period_s)) for n, d in self.servo_delay_s.items()}


def live_plan(profile: HeadProfile, model_latency_s: float, replay_through_speaker: bool) -> LivePlan:
    """The causal path's delays, given the speech model's algorithmic latency D.

    With replay: speaker delayed by max_i(D + L_i), servo i by max_i(D + L_i) − D − L_i, so every
    servo's motion and the sound come out together. Without replay: no delays; the residual
    lateness is D + L_i, which the model's trained lead time can hide in part.
    """
    leads = dict(zip(profile.servo_names, servo_leads(profile).tolist()))
    if not replay_through_speaker:
        return LivePlan(0.0, {n: 0.0 for n in leads}, model_latency_s)
    speaker = max(model_latency_s + lead for lead in leads.values())
    return LivePlan(speaker, {n: speaker - model_latency_s - lead for n, lead in leads.items()}, model_latency_s)


class DelayLine:
    """A fixed delay of `cycles` control periods for one stream of commands; starts at `fill`."""

    def __init__(self, cycles: int, fill: float) -> None:
        if cycles < 0:
            raise ValueError("a delay cannot be negative")
        self._buf: deque[float] = deque([fill] * cycles)

    def push(self, value: float) -> float:
        """Put this cycle's value in, get the value from `cycles` cycles ago out."""
        self._buf.append(value)
        return self._buf.popleft()


class CausalPath:
    """The live path: one blendshape frame in per control cycle, safe servo commands out.

    Frames are retargeted as they come (no lookahead), each servo's angle goes through its
    DelayLine from the LivePlan, and the safety limiter has the last word on what is sent.
    """

    def __init__(self, profile: HeadProfile, model_latency_s: float, replay_through_speaker: bool) -> None:
        from animaface.controller.retarget import Retargeter
        from animaface.controller.safety import SafetyLimiter

        self.plan = live_plan(profile, model_latency_s, replay_through_speaker)
        period = profile.control_period_s
        cycles = self.plan.servo_delay_cycles(period)
        self._retarget = Retargeter(profile)
        self._limit = SafetyLimiter(profile, period)
        self._delays = [DelayLine(cycles[s.name], s.neutral_deg) for s in profile.servos]

    def step(self, frame: np.ndarray) -> np.ndarray:
        """One cycle: a 52-channel ARKit frame → this cycle's commands (degrees, profile order)."""
        angles = self._retarget.angles(frame)[0]
        delayed = np.array([line.push(float(a)) for line, a in zip(self._delays, angles)])
        return self._limit.step(delayed)
