"""Audio augmentation: make clean TTS sound like speech picked up by a real microphone.

Each effect keeps the sound where it was in time (no added delay), so the phone times and the
teacher track stay right: reverberation starts with the direct sound at lag 0, filters are
minimum-length biquads (sub-millisecond group delay), resampling uses linear-phase filters.
What to apply is drawn once per utterance into an `AugmentSpec` (recorded in the manifest);
applying a spec is deterministic.

Two profiles draw specs. `v1` (`draw_spec`): synthetic noise (white, pink, brown, mains hum)
and a synthetic room tail. `rooms` (`draw_spec_rooms`, for speech in real rooms): mostly real
recorded noise from the training half of the noise bank (`noises.train_noises()`; never the
evaluation's) at 0–30 dB SNR, rooms simulated by pyroomacoustics (RT60 0.15–1.0 s), silence
padded before and after the speech (`lead_s`, `trail_s`: the noise then fills it, and the mouth
must rest there) with breaths, clicks and other sounds in it (`events`); `nonspeech_audio`
makes the utterances with no speech at all.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import asdict, dataclass

import numpy as np
from scipy.signal import fftconvolve, lfilter, resample_poly

from animaface.controller.data.noises import active_rms, noise_by_name, noise_segment

NOISE_KINDS: tuple[str, ...] = ("white", "pink", "brown", "hum")
RESAMPLE_RATES: tuple[int, ...] = (8000, 11025, 12000)
PROFILES: tuple[str, ...] = ("v1", "rooms")
#: Sounds of the `events` field besides the bank's noises: synthetic breaths and clicks.
SYNTH_EVENTS: tuple[str, ...] = ("breath", "click")
#: Babble of the other utterances of the same shard (synthetic voices, wideband): see `apply`.
TTS_BABBLE = "babble:tts"
#: How often each kind of real noise is drawn (then a noise of that kind, uniformly): talkers are
#: the hardest noise to tell from the speech the mouth follows, so babble comes most often.
REAL_NOISE_WEIGHTS: dict[str, float] = {"babble": 0.35, "music": 0.15, "traffic": 0.12, "machine": 0.12,
                                        "ambient": 0.05, "nature": 0.04, "crowd": 0.04, "events": 0.13}


def draw_real_noise(rng: np.random.Generator, noise_names: Sequence[str]) -> str:
    """A training noise by kind (`REAL_NOISE_WEIGHTS`); half of the babble is `TTS_BABBLE`."""
    by_kind: dict[str, list[str]] = {}
    for name in noise_names:
        by_kind.setdefault(name.partition(":")[0], []).append(name)
    by_kind.setdefault("babble", []).append(TTS_BABBLE)
    kinds = sorted(k for k in by_kind if k in REAL_NOISE_WEIGHTS)
    p = np.array([REAL_NOISE_WEIGHTS[k] for k in kinds])
    kind = kinds[int(rng.choice(len(kinds), p=p / p.sum()))]
    pool = by_kind[kind]
    if kind == "babble" and len(pool) > 1:  # the recorded talkers and the synthetic ones, half each
        return TTS_BABBLE if rng.random() < 0.5 else str(pool[int(rng.integers(len(pool) - 1))])
    return str(pool[int(rng.integers(len(pool)))])


@dataclass(frozen=True)
class Event:
    """A non-speech sound placed at `start_s` for `dur_s`, `level_db` relative to the speech's
    active level: 'breath', 'click' or a bank noise name."""

    sound: str
    start_s: float
    dur_s: float
    level_db: float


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
    real_noise: str | None = None  # a training noise of the bank (noises.py), mixed at snr_db
    room_rt60_s: float = 0.0  # a pyroomacoustics room with about this RT60 (0: none)
    lead_s: float = 0.0  # silence added before the speech (the corpus pads it before the teacher)
    trail_s: float = 0.0  # and after it
    events: tuple[Event, ...] = ()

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
    eq, hp, lp, rs, gain, clip = _draw_channel(rng, 4, 0.25, 0.15, 0.05)
    return AugmentSpec(seed, noise, snr, rt60, wet, eq, hp, lp, rs, gain, clip)


def _draw_channel(rng: np.random.Generator, max_bands: int, p_lowpass: float, p_resample: float, p_clip: float
                  ) -> tuple[tuple[EqBand, ...], float, float, int, float, float]:
    """The microphone and its path: EQ bands, high-pass, low-pass, resampling, gain, clipping."""
    eq = tuple(EqBand(float(np.exp(rng.uniform(np.log(150), np.log(6000)))), float(rng.uniform(-9, 9)),
                      float(rng.uniform(0.5, 2.5))) for _ in range(int(rng.integers(0, max_bands))))
    hp = float(rng.uniform(60, 300)) if rng.random() < 0.3 else 0.0
    lp = float(rng.uniform(3400, 7000)) if rng.random() < p_lowpass else 0.0
    rs = int(rng.choice(RESAMPLE_RATES)) if rng.random() < p_resample else 0
    gain = float(rng.uniform(-20.0, 6.0))
    clip = float(rng.uniform(0.3, 0.8)) if rng.random() < p_clip else 0.0
    return eq, hp, lp, rs, gain, clip


def draw_spec_rooms(rng: np.random.Generator, noise_names: Sequence[str], p_clean: float = 0.15) -> AugmentSpec | None:
    """A random spec of the `rooms` profile (module docstring); `noise_names`: the training bank."""
    if rng.random() < p_clean:
        return None
    seed = int(rng.integers(2**31))
    noise: str | None = None
    real: str | None = None
    snr = 0.0
    if rng.random() < 0.85:
        snr = float(rng.uniform(0.0, 30.0))
        if rng.random() < 0.7:
            real = draw_real_noise(rng, noise_names)
        else:
            noise = str(rng.choice(NOISE_KINDS))
    rt60 = wet = room = 0.0
    if rng.random() < 0.55:
        if rng.random() < 0.75:
            room = float(rng.uniform(0.15, 1.0))
        else:
            rt60, wet = float(rng.uniform(0.15, 0.8)), float(rng.uniform(0.05, 0.6))
    eq, hp, lp, rs, gain, clip = _draw_channel(rng, 3, 0.2, 0.1, 0.03)
    lead = trail = 0.0
    events: list[Event] = []
    if rng.random() < 0.6:
        lead, trail = float(rng.uniform(0.1, 1.2)), float(rng.uniform(0.1, 1.2))
        for _ in range(int(rng.integers(0, 3))):
            events.append(_draw_event(rng, noise_names, lead, trail))
    return AugmentSpec(seed, noise, snr, rt60, wet, eq, hp, lp, rs, gain, clip, real, room, lead, trail,
                       tuple(e for e in events if e is not None))


def _draw_event(rng: np.random.Generator, noise_names: Sequence[str], lead: float, trail: float) -> Event | None:
    """A breath, click or bank sound inside the lead (negative start: from the end, in the trail)."""
    sound = str(rng.choice(SYNTH_EVENTS)) if (not noise_names or rng.random() < 0.6) else \
        str(noise_names[int(rng.integers(len(noise_names)))])
    in_lead = bool(rng.random() < 0.5)
    where = lead if in_lead else trail
    dur = float(min(where * rng.uniform(0.3, 0.8), {"breath": 0.7, "click": 0.06}.get(sound, 1.0)))
    if dur < 0.02:
        return None
    start = float(rng.uniform(0.0, where - dur))
    level = float(rng.uniform(-25.0, 0.0))
    return Event(sound, start if in_lead else -(start + dur), dur, level)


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
    return active_rms(x, max(1, int(0.02 * rate))) + 1e-12


def _breath(n: int, rate: int, rng: np.random.Generator) -> np.ndarray:
    """An inhalation: noise band-passed to 300–2500 Hz under a rise-and-fall envelope."""
    x = _second_order(_second_order(rng.standard_normal(n), rate, 300.0, "high"), rate, 2500.0, "low")
    t = np.linspace(0.0, 1.0, n)
    return x * np.sin(np.pi * t ** 0.7) ** 2


def _click(n: int, rate: int, rng: np.random.Generator) -> np.ndarray:
    """A mouth or desk click: one to three decaying bursts of a few milliseconds."""
    out = np.zeros(n)
    for _ in range(int(rng.integers(1, 4))):
        k = int(rng.integers(0, max(1, n - int(0.005 * rate))))
        m = min(n - k, int(rng.uniform(0.002, 0.008) * rate))
        out[k:k + m] += rng.standard_normal(m) * np.exp(-np.arange(m) / (0.0015 * rate))
    return _second_order(out, rate, float(rng.uniform(1500, 7000)), "low")


def event_sound(sound: str, n: int, rate: int, rng: np.random.Generator) -> np.ndarray:
    """`n` samples of an event's sound at unit active level."""
    if sound == "breath":
        x = _breath(n, rate, rng)
    elif sound == "click":
        x = _click(n, rate, rng)
    else:
        x = noise_segment(noise_by_name(sound).audio(), n, rng)
    return x / (active_rms(x, max(1, int(0.02 * rate))) + 1e-12)


def _add_events(x: np.ndarray, rate: int, events: Sequence[Event], level: float, rng: np.random.Generator) -> None:
    for ev in events:
        n = int(ev.dur_s * rate)
        k = int(ev.start_s * rate) if ev.start_s >= 0 else x.size + int(ev.start_s * rate)
        k = max(0, min(k, x.size - n))
        if n > 0:
            x[k:k + n] += event_sound(ev.sound, n, rate, rng) * level * 10 ** (ev.level_db / 20)


def nonspeech_audio(duration_s: float, rate: int, rng: np.random.Generator, noise_names: Sequence[str]) -> np.ndarray:
    """An utterance with no speech: a bank noise (half the time) with breaths, clicks and other
    bank sounds in it, at −50 … −12 dBFS, or near silence."""
    n = int(duration_s * rate)
    x = np.zeros(n)
    level = 10 ** (rng.uniform(-50.0, -12.0) / 20)
    if noise_names and rng.random() < 0.6:
        name = draw_real_noise(rng, noise_names)
        if name == TTS_BABBLE:  # no other voices here: the recorded talkers, if the corpus has them
            name = "babble:train" if "babble:train" in noise_names else ""
        if name:
            bed = noise_segment(noise_by_name(name).audio(), n, rng)
            x += bed / (float(np.sqrt(np.mean(bed**2))) + 1e-12) * level
    events = [e for e in (_draw_event(rng, noise_names, duration_s, duration_s) for _ in range(int(rng.integers(0, 4))))
              if e is not None]
    _add_events(x, rate, events, level * 2.0, rng)
    x += rng.standard_normal(n) * 10 ** (rng.uniform(-75.0, -55.0) / 20)
    return x


def tts_babble(pool: Sequence[np.ndarray], n: int, rng: np.random.Generator, talkers: int = 4) -> np.ndarray:
    """`talkers` of the `pool`'s utterances at once, each at unit active level, looped to `n` samples."""
    out = np.zeros(n)
    for k in rng.choice(len(pool), size=min(talkers, len(pool)), replace=False):
        x = np.asarray(pool[int(k)], np.float64)
        out += noise_segment(x / (active_rms(x) + 1e-12), n, rng)
    return out


def apply(audio: np.ndarray, rate: int, spec: AugmentSpec | None, babble_pool: Sequence[np.ndarray] = ()) -> np.ndarray:
    """The augmented audio, same length and timing, float32 within [−1, 1]. `babble_pool`: the
    other utterances `TTS_BABBLE` sums (without two of them it falls back to the bank's babble)."""
    x = np.asarray(audio, dtype=np.float64).copy()
    if spec is None or x.size == 0:
        return np.clip(x, -1.0, 1.0).astype(np.float32)
    rng = np.random.default_rng(spec.seed)
    lead, trail = int(spec.lead_s * rate), int(spec.trail_s * rate)
    speech = x[lead:x.size - trail] if x.size > lead + trail else x
    level = _speech_rms(speech, rate)  # the speech's level, not the padding's
    if spec.events:
        _add_events(x, rate, spec.events, level, np.random.default_rng([spec.seed, 1]))
    if spec.room_rt60_s > 0:
        from animaface.controller.data.conditions import reverberate, training_rir

        x = reverberate(x, training_rir(np.random.default_rng([spec.seed, 2]), (spec.room_rt60_s, spec.room_rt60_s)))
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
    if spec.noise or spec.real_noise:
        if spec.real_noise == TTS_BABBLE and len(babble_pool) >= 2:
            noise = tts_babble(babble_pool, x.size, rng)
        elif spec.real_noise:
            name = "babble:train" if spec.real_noise == TTS_BABBLE else spec.real_noise
            noise = noise_segment(noise_by_name(name).audio(), x.size, rng)
        else:
            noise = _noise(str(spec.noise), x.size, rate, rng)
        speech = x[lead:x.size - trail] if x.size > lead + trail else x
        scale = _speech_rms(speech, rate) / (float(np.sqrt(np.mean(noise**2))) + 1e-12) / 10 ** (spec.snr_db / 20)
        x = x + noise * scale
    x = x * 10 ** (spec.gain_db / 20)
    peak = float(np.max(np.abs(x))) or 1.0
    if spec.clip > 0:
        x = np.clip(x, -spec.clip * peak, spec.clip * peak)
        peak = spec.clip * peak
    if peak > 0.99:
        x = x * (0.99 / peak)
    return x.astype(np.float32)
