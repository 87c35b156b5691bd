"""Checks that an engine's phone times agree with its audio, from the sound alone.

Two landmarks that any listener can find in a waveform: the onset of voicing when a vowel
follows a pause (the energy rises out of silence), and the closure of a /p/ between vowels (a
silent gap before the burst). They need no model of the voice, so they test every engine
the same way.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from animaface.controller.data.phonemes import VOWELS, Segment

HOP_S = 0.0025
WINDOW_S = 0.010


def energy_db(audio: np.ndarray, rate: int, hop_s: float = HOP_S, window_s: float = WINDOW_S) -> tuple[np.ndarray, np.ndarray]:
    """(frame centre times, short-time energy in dB) with a centred window."""
    hop, win = max(1, int(round(hop_s * rate))), max(2, int(round(window_s * rate)))
    x = np.asarray(audio, dtype=np.float64)
    pad = np.pad(x * x, (win // 2, win - win // 2))
    csum = np.concatenate([[0.0], np.cumsum(pad)])
    starts = np.arange(0, x.size, hop)
    power = (csum[starts + win] - csum[starts]) / win
    return starts / rate, 10.0 * np.log10(power + 1e-12)


@dataclass(frozen=True)
class Landmark:
    """One comparison: what the phones say, what the audio shows (seconds)."""

    kind: str  # "onset" or "closure"
    phone: str
    expected: float
    measured: float

    @property
    def error(self) -> float:
        return self.measured - self.expected


def closures(audio: np.ndarray, rate: int, segs: list[Segment], margin_s: float = 0.03) -> list[Landmark]:
    """For each /p/ between vowels: its centre vs the centre of the quietest 20 ms near it."""
    times, e = energy_db(audio, rate)
    out: list[Landmark] = []
    span = max(1, int(round(0.02 / HOP_S)))
    for k in range(1, len(segs) - 1):
        s = segs[k]
        if s.phone != "P" or segs[k - 1].phone not in VOWELS or segs[k + 1].phone not in VOWELS:
            continue
        lo, hi = max(s.start - margin_s, segs[k - 1].centre), min(s.end + margin_s, segs[k + 1].centre)
        sel = np.flatnonzero((times >= lo) & (times <= hi))
        if sel.size <= span:
            continue
        smooth = np.convolve(e[sel], np.ones(span) / span, mode="valid")
        j = int(np.argmin(smooth))
        centre = float(times[sel[j]] + 0.5 * (span - 1) * HOP_S)
        out.append(Landmark("closure", s.phone, s.centre, centre))
    return out


def inside(landmark: Landmark, segs: list[Segment], tolerance_s: float) -> bool:
    """Whether a closure's quietest point lies within its /p/ segment (± tolerance)."""
    for s in segs:
        if s.phone == landmark.phone and abs(s.centre - landmark.expected) < 1e-9:
            return s.start - tolerance_s <= landmark.measured <= s.end + tolerance_s
    return False
