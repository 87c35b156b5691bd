"""The demo's sample: a babble of syllables synthesised as sound and as a mouth track together.

Until the speech model exists (it will replace this), the demo needs audio and a blendshape
track that belong together. This builds both from one phone script: a source-filter vowel
synthesiser (glottal pulses through formant resonators) for the sound, and keyframed ARKit
poses (open jaw on /a/, spread on /i/, round on /u o w/, closed lips on /p b m/) for the track.
It is a test signal, not speech recognition: the track is exact by construction.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.signal import lfilter

from animaface.controller.arkit import ARKIT_INDEX, ARKIT_NAMES
from animaface.controller.track import Track

SAMPLE_RATE = 16_000
TRACK_FPS = 60.0


@dataclass(frozen=True)
class Phone:
    """One sound: formants (Hz), voicing level, noise level, and the mouth pose it asks for."""

    formants: tuple[float, float, float]
    voice: float
    noise: float
    pose: dict[str, float]


_SPREAD = {"mouthSmileLeft": 0.45, "mouthSmileRight": 0.45, "mouthStretchLeft": 0.35, "mouthStretchRight": 0.35}
_BILABIAL = {"jawOpen": 0.06, "mouthClose": 0.06, "mouthPressLeft": 0.35, "mouthPressRight": 0.35}

PHONES: dict[str, Phone] = {
    "a": Phone((730, 1090, 2440), 1.0, 0.0, {"jawOpen": 0.8, "mouthLowerDownLeft": 0.35, "mouthLowerDownRight": 0.35,
                                             "mouthUpperUpLeft": 0.2, "mouthUpperUpRight": 0.2}),
    "e": Phone((530, 1840, 2480), 1.0, 0.0, {"jawOpen": 0.4, "mouthStretchLeft": 0.3, "mouthStretchRight": 0.3,
                                             "mouthSmileLeft": 0.15, "mouthSmileRight": 0.15}),
    "i": Phone((270, 2290, 3010), 1.0, 0.0, {"jawOpen": 0.15, **_SPREAD}),
    "o": Phone((570, 840, 2410), 1.0, 0.0, {"jawOpen": 0.45, "mouthFunnel": 0.6, "mouthPucker": 0.35}),
    "u": Phone((300, 870, 2240), 1.0, 0.0, {"jawOpen": 0.12, "mouthPucker": 0.9, "mouthFunnel": 0.3}),
    "w": Phone((300, 700, 2200), 0.5, 0.0, {"jawOpen": 0.08, "mouthPucker": 1.0, "mouthFunnel": 0.4}),
    "m": Phone((250, 1200, 2200), 0.12, 0.0, _BILABIAL),
    "b": Phone((250, 1000, 2200), 0.05, 0.0, _BILABIAL),
    "p": Phone((250, 1000, 2200), 0.0, 0.0, _BILABIAL),
    "_": Phone((500, 1500, 2500), 0.0, 0.0, {}),
}

#: The demo script: phone and duration in seconds.
DEMO_SCRIPT: tuple[tuple[str, float], ...] = (
    ("_", 0.30), ("m", 0.09), ("a", 0.20), ("m", 0.08), ("a", 0.28), ("_", 0.18),
    ("p", 0.09), ("a", 0.18), ("p", 0.09), ("a", 0.26), ("_", 0.20),
    ("w", 0.09), ("i", 0.30), ("_", 0.14), ("w", 0.10), ("u", 0.32), ("_", 0.20),
    ("b", 0.08), ("o", 0.22), ("b", 0.08), ("e", 0.26), ("_", 0.16),
    ("m", 0.08), ("i", 0.18), ("m", 0.08), ("o", 0.30), ("_", 0.35),
)


def _segments(script: tuple[tuple[str, float], ...]) -> list[tuple[Phone, float, float, str]]:
    out, t = [], 0.0
    for name, dur in script:
        out.append((PHONES[name], t, t + dur, name))
        t += dur
    return out


def synthesize_audio(script: tuple[tuple[str, float], ...] = DEMO_SCRIPT, seed: int = 0) -> np.ndarray:
    """The script as 16 kHz mono float32 sound: pulses at ~120 Hz through three formant resonators."""
    segs = _segments(script)
    n = int(round(segs[-1][2] * SAMPLE_RATE))
    t = np.arange(n) / SAMPLE_RATE
    centres = np.array([(a + b) / 2 for _, a, b, _ in segs])
    formants = np.stack([np.interp(t, centres, [p.formants[k] for p, *_ in segs]) for k in range(3)])
    voice = np.zeros(n)
    noise_gain = np.zeros(n)
    for p, a, b, name in segs:
        i0, i1 = int(a * SAMPLE_RATE), int(b * SAMPLE_RATE)
        voice[i0:i1] = p.voice
        if name == "p":  # a burst as the lips part
            noise_gain[max(i1 - 160, i0):i1] = 0.6
    ramp = np.ones(160) / 160  # 10 ms fades between segments
    voice = np.convolve(voice, ramp, mode="same")
    f0 = 120.0 * (1 + 0.08 * np.sin(2 * np.pi * 0.7 * t))
    phase = np.cumsum(f0 / SAMPLE_RATE)
    source = (np.diff(np.floor(phase), prepend=0.0) > 0).astype(float)
    source = lfilter([1.0], [1.0, -0.95], source)  # glottal pulse shape, −6 dB/octave tilt
    rng = np.random.default_rng(seed)
    source = source * voice + rng.normal(0, 1, n) * noise_gain
    out = np.zeros(n)
    block = 80  # 5 ms: formants change slowly enough to update per block
    zi = [np.zeros(2) for _ in range(3)]
    for i0 in range(0, n, block):
        x = source[i0:i0 + block]
        for k, bw in enumerate((80.0, 100.0, 150.0)):
            f = formants[k, i0]
            r = np.exp(-np.pi * bw / SAMPLE_RATE)
            a = [1.0, -2 * r * np.cos(2 * np.pi * f / SAMPLE_RATE), r * r]
            x, zi[k] = lfilter([sum(a)], a, x, zi=zi[k])
        out[i0:i0 + block] = x
    out = out / (np.max(np.abs(out)) + 1e-9) * 0.5
    return out.astype(np.float32)


def synthesize_track(script: tuple[tuple[str, float], ...] = DEMO_SCRIPT, fps: float = TRACK_FPS) -> Track:
    """The script's mouth track: each phone's pose held over its middle, blended between phones.

    Bilabials hold closure over their whole duration (the lips must meet), other phones reach
    their pose at their centre; a cosine blend joins keyframes so the jaw moves smoothly.
    """
    segs = _segments(script)
    key_t: list[float] = []
    key_v: list[np.ndarray] = []
    for p, a, b, name in segs:
        pose = np.zeros(len(ARKIT_NAMES))
        for ch, v in p.pose.items():
            pose[ARKIT_INDEX[ch]] = v
        if name in "pbm":
            key_t += [a + 0.01, b - 0.01]
            key_v += [pose, pose]
        else:
            key_t.append((a + b) / 2)
            key_v.append(pose)
    kt, kv = np.array(key_t), np.stack(key_v)
    n = int(round(segs[-1][2] * fps)) + 1
    times = np.arange(n) / fps
    idx = np.clip(np.searchsorted(kt, times) - 1, 0, len(kt) - 2)
    u = np.clip((times - kt[idx]) / (kt[idx + 1] - kt[idx]), 0.0, 1.0)
    w = (0.5 - 0.5 * np.cos(np.pi * u))[:, None]
    values = (1 - w) * kv[idx] + w * kv[idx + 1]
    return Track(times, ARKIT_NAMES, np.clip(values, 0, 1).astype(np.float32))


def demo_sample() -> tuple[np.ndarray, int, Track]:
    """(audio, sample rate, track) for the demo."""
    return synthesize_audio(), SAMPLE_RATE, synthesize_track()
