"""Audio augmentation: make clean TTS sound like speech picked up by a real microphone.

Each effect keeps the sound where it was in time (no added delay), so the phone times and the
teacher track stay right: reverberation starts with the direct sound at lag 0, filters are
minimum-length biquads (sub-millisecond group delay), resampling uses linear-phase filters.
What to apply is drawn once per utterance into an `AugmentSpec` (recorded in the manifest);
applying a spec is deterministic.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass

import numpy as np
from scipy.signal import fftconvolve, lfilter, resample_poly

NOISE_KINDS: tuple[str, ...] = ("white", "pink", "brown", "hum")
RESAMPLE_RATES: tuple[int, ...] = (8000, 11025, 12000)


@dataclass(frozen=True)
class EqBand:
    """One peaking filter (RBJ cookbook): centre frequency, gain, Q."""

    freq_hz: float
    gain_db: float
    q: float


@dataclass(frozen=True)
class AugmentSpec:
    """The effects for one utterance; None or 0 means that effect is off."""

    seed: int
    noise: str | None = None
    snr_db: float = 0.0
    rt60_s: float = 0.0
    wet: float = 0.0  # reverberant energy relative to the direct sound
    eq: tuple[EqBand, ...] = ()
    highpass_hz: float = 0.0
    lowpass_hz: float = 0.0
    resample_hz: int = 0  # down to this rate and back up: band limit and aliasing of cheap paths
    gain_db: float = 0.0
    clip: float = 0.0  # hard-clip at this fraction of the peak (0: no clipping)

    def to_dict(self) -> dict[str, object]:
        return asdict(self)


def draw_spec(rng: np.random.Generator, p_clean: float = 0.2) -> AugmentSpec | None:
    """A random spec; None (clean) with probability `p_clean`."""
    if rng.random() < p_clean:
        return None
    seed = int(rng.integers(2**31))
    noise = str(rng.choice(NOISE_KINDS)) if rng.random() < 0.7 else None
    snr = float(rng.uniform(5.0, 40.0)) if noise else 0.0
    rt60 = float(rng.uniform(0.15, 0.8)) if rng.random() < 0.5 else 0.0
    wet = float(rng.uniform(0.05, 0.6)) if rt60 else 0.0
    eq = tuple(EqBand(float(np.exp(rng.uniform(np.log(150), np.log(6000)))), float(rng.uniform(-9, 9)),
                      float(rng.uniform(0.5, 2.5))) for _ in range(int(rng.integers(0, 4))))
    hp = float(rng.uniform(60, 300)) if rng.random() < 0.3 else 0.0
    lp = float(rng.uniform(3400, 7000)) if rng.random() < 0.25 else 0.0
    rs = int(rng.choice(RESAMPLE_RATES)) if rng.random() < 0.15 else 0
    gain = float(rng.uniform(-20.0, 6.0))
    clip = float(rng.uniform(0.3, 0.8)) if rng.random() < 0.05 else 0.0
    return AugmentSpec(seed, noise, snr, rt60, wet, eq, hp, lp, rs, gain, clip)


def _peaking(x: np.ndarray, rate: int, band: EqBand) -> np.ndarray:
    a = 10 ** (band.gain_db / 40)
    w0 = 2 * math.pi * min(band.freq_hz, 0.45 * rate) / rate
    alpha = math.sin(w0) / (2 * band.q)
    b = [1 + alpha * a, -2 * math.cos(w0), 1 - alpha * a]
    den = [1 + alpha / a, -2 * math.cos(w0), 1 - alpha / a]
    return lfilter(b, den, x)


def _second_order(x: np.ndarray, rate: int, freq: float, kind: str) -> np.ndarray:
    w0 = 2 * math.pi * min(freq, 0.45 * rate) / rate
    alpha = math.sin(w0) / (2 * 0.7071)
    c = math.cos(w0)
    if kind == "low":
        b = [(1 - c) / 2, 1 - c, (1 - c) / 2]
    else:
        b = [(1 + c) / 2, -(1 + c), (1 + c) / 2]
    return lfilter(b, [1 + alpha, -2 * c, 1 - alpha], x)


def _noise(kind: str, n: int, rate: int, rng: np.random.Generator) -> np.ndarray:
    if kind == "hum":
        t = np.arange(n) / rate
        f0 = 50.0 if rng.random() < 0.5 else 60.0
        hum = sum(np.sin(2 * np.pi * f0 * k * t + rng.uniform(0, 2 * np.pi)) / k for k in range(1, 6))
        return hum + 0.1 * rng.standard_normal(n)
    white = rng.standard_normal(n)
    if kind == "white":
        return white
    spec = np.fft.rfft(white)
    f = np.fft.rfftfreq(n, 1.0 / rate)
    f[0] = f[1] if n > 1 else 1.0
    spec /= np.sqrt(f) if kind == "pink" else f
    return np.fft.irfft(spec, n)


def _rir(rate: int, rt60: float, wet: float, rng: np.random.Generator) -> np.ndarray:
    """A room: the direct sound at lag 0, then exponentially decaying diffuse reflections from 3 ms."""
    n = int(rate * min(rt60, 1.0))
    t = np.arange(n) / rate
    tail = rng.standard_normal(n) * np.exp(-6.9078 * t / rt60)
    tail[: int(0.003 * rate)] = 0.0
    energy = float(np.sum(tail**2)) or 1.0
    h = tail * math.sqrt(wet / energy)
    h[0] = 1.0
    return h


def _speech_rms(x: np.ndarray, rate: int) -> float:
    """RMS over the louder half of 20 ms frames (speech, not the pauses)."""
    hop = max(1, int(0.02 * rate))
    n = x.size // hop
    if n == 0:
        return float(np.sqrt(np.mean(x**2)) + 1e-12)
    frames = np.sqrt(np.mean(x[: n * hop].reshape(n, hop) ** 2, axis=1))
    return float(np.mean(np.sort(frames)[n // 2:]) + 1e-12)


def apply(audio: np.ndarray, rate: int, spec: AugmentSpec | None) -> np.ndarray:
    """The augmented audio, same length and timing, float32 within [−1, 1]."""
    x = np.asarray(audio, dtype=np.float64).copy()
    if spec is None or x.size == 0:
        return np.clip(x, -1.0, 1.0).astype(np.float32)
    rng = np.random.default_rng(spec.seed)
    if spec.rt60_s > 0:
        x = fftconvolve(x, _rir(rate, spec.rt60_s, spec.wet, rng))[: x.size]
    for band in spec.eq:
        x = _peaking(x, rate, band)
    if spec.highpass_hz > 0:
        x = _second_order(x, rate, spec.highpass_hz, "high")
    if spec.lowpass_hz > 0:
        x = _second_order(x, rate, spec.lowpass_hz, "low")
    if spec.resample_hz:
        g = math.gcd(rate, spec.resample_hz)
        low = resample_poly(x, spec.resample_hz // g, rate // g)
        x = resample_poly(low, rate // g, spec.resample_hz // g)[: x.size]
        x = np.pad(x, (0, max(0, audio.size - x.size)))
    if spec.noise:
        noise = _noise(spec.noise, x.size, rate, rng)
        scale = _speech_rms(x, rate) / (float(np.sqrt(np.mean(noise**2))) + 1e-12) / 10 ** (spec.snr_db / 20)
        x = x + noise * scale
    x = x * 10 ** (spec.gain_db / 20)
    peak = float(np.max(np.abs(x))) or 1.0
    if spec.clip > 0:
        x = np.clip(x, -spec.clip * peak, spec.clip * peak)
        peak = spec.clip * peak
    if peak > 0.99:
        x = x * (0.99 / peak)
    return x.astype(np.float32)
