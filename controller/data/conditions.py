"""Real listening conditions for the evaluation: real recorded noise at set SNRs, and rooms.

A robot head hears a talker through a room, over the room's own noise. Each `Condition` turns
a clean recording into what such a microphone would pick up, keeping the sound where it was in
time so the recording's alignment still holds:

- noise: one of the evaluation's real recordings (`noises.eval_noises()`: ambient wind,
  babble of three talkers, machinery, music), from a point drawn per utterance, at an SNR of the
  speech's active level (the louder half of its 20 ms frames) over the noise's RMS;
- room: a shoebox room simulated by pyroomacoustics (image sources, the walls' absorption set
  so that the impulse response's measured RT60 is the condition's), talker 1.5 m from the
  microphone. The impulse response starts at its direct sound, so the 4 ms of flight is not
  counted as the model's lag. No measured room impulse response is reachable here (none ships
  in a Debian package or a wheel), so the rooms are simulated only.

Training rooms (`training_rir`) are drawn from other shapes, sizes and positions, from another
seed, and training noise comes from `noises.train_noises()`: nothing here trains.
"""

from __future__ import annotations

import functools
import logging
import zlib
from dataclasses import dataclass

import numpy as np
from scipy.signal import fftconvolve

from animaface.controller.audio import SAMPLE_RATE
from animaface.controller.data.noises import active_rms, eval_noises, mix_at_snr, noise_segment
from animaface.controller.errors import AnimafaceError

log = logging.getLogger(__name__)

#: The evaluation room: 7 × 5.5 × 3 m, talker and microphone 1.5 m apart at head height.
EVAL_ROOM_M = (7.0, 5.5, 3.0)
EVAL_TALKER_M = (2.5, 2.0, 1.6)
EVAL_MIC_M = (3.7, 2.9, 1.5)
NOISE_KINDS: tuple[str, ...] = ("ambient", "babble", "machine", "music")


@dataclass(frozen=True)
class Condition:
    """What the microphone hears: the room (RT60, s; 0 none), then a noise (kind) at `snr_db`.
    `targeted`: whether the issue's targets apply to it (down to 10 dB and RT60 0.5 s)."""

    name: str
    noise: str | None = None
    snr_db: float = 0.0
    rt60_s: float = 0.0
    targeted: bool = True


def real_conditions() -> tuple[Condition, ...]:
    """The evaluation's conditions: clean; four real noises at 20, 10, 5 dB; rooms of RT60
    0.3, 0.5, 0.8 s; babble at 10 dB in the 0.5 s room."""
    out = [Condition("clean")]
    out += [Condition(f"{kind} {snr} dB", kind, float(snr), targeted=snr >= 10)
            for kind in NOISE_KINDS for snr in (20, 10, 5)]
    out += [Condition(f"room {rt:g} s", rt60_s=rt, targeted=rt <= 0.5) for rt in (0.3, 0.5, 0.8)]
    out.append(Condition("room 0.5 s + babble 10 dB", "babble", 10.0, 0.5))
    return tuple(out)


def condition_by_name(name: str) -> Condition:
    """One of `real_conditions()` by name; a one-line error listing them otherwise."""
    for c in real_conditions():
        if c.name == name:
            return c
    raise AnimafaceError(f"condition {name!r}: use one of {', '.join(c.name for c in real_conditions())}")


def _shoebox_rir(dims: tuple[float, float, float], talker: tuple[float, float, float],
                 mic: tuple[float, float, float], absorption: float, max_order: int) -> np.ndarray:
    """A pyroomacoustics image-source impulse response, cut to start at its direct sound."""
    try:
        import pyroomacoustics as pra
    except ImportError:
        raise AnimafaceError("rooms need pyroomacoustics: pip install pyroomacoustics") from None
    room = pra.ShoeBox(list(dims), fs=SAMPLE_RATE, materials=pra.Material(absorption), max_order=max_order,
                       air_absorption=False)
    room.add_source(list(talker))
    room.add_microphone(list(mic))
    room.compute_rir()
    h = np.asarray(room.rir[0][0], np.float64)
    direct = int(np.argmax(np.abs(h[: int(0.05 * SAMPLE_RATE)])))
    h = h[direct:]
    return h / (np.abs(h[0]) + 1e-12)


def measured_rt60(h: np.ndarray) -> float:
    """RT60 from the impulse response's energy decay (Schroeder integral, −5 to −25 dB, ×3)."""
    e = np.cumsum(np.square(h)[::-1])[::-1]
    db = 10 * np.log10(e / e[0] + 1e-300)
    i5, i25 = int(np.argmax(db <= -5)), int(np.argmax(db <= -25))
    if i25 <= i5:
        return float("nan")
    return 3.0 * (i25 - i5) / SAMPLE_RATE


@functools.lru_cache(maxsize=8)
def eval_rir(rt60_s: float) -> np.ndarray:
    """The evaluation room's impulse response, its absorption searched until the measured RT60
    is within 2 % of `rt60_s` (Sabine's formula alone misses by 20–30 % in a shoebox)."""
    import pyroomacoustics as pra

    lo, hi = 0.01, 0.99
    order = int(min(80, np.ceil(343.0 * rt60_s * 1.3 / (min(EVAL_ROOM_M) / 2))))
    for _ in range(12):
        a = float(np.sqrt(lo * hi))
        h = _shoebox_rir(EVAL_ROOM_M, EVAL_TALKER_M, EVAL_MIC_M, a, order)
        rt = measured_rt60(h)
        if abs(rt - rt60_s) <= 0.02 * rt60_s:
            break
        lo, hi = (a, hi) if rt > rt60_s else (lo, a)
    log.info("evaluation room RT60 %.2f s: absorption %.3f (Sabine's: %.3f), measured %.3f s", rt60_s, a,
             pra.inverse_sabine(rt60_s, list(EVAL_ROOM_M))[0], rt)
    return h


def training_rir(rng: np.random.Generator, rt60_range: tuple[float, float] = (0.15, 1.0)) -> np.ndarray:
    """A random room for training: 3–10 × 3–8 × 2.4–4 m, talker 0.4–3 m from the microphone,
    absorption from Sabine's formula for an RT60 drawn from `rt60_range`."""
    import pyroomacoustics as pra

    dims = (float(rng.uniform(3, 10)), float(rng.uniform(3, 8)), float(rng.uniform(2.4, 4.0)))
    rt60 = float(rng.uniform(*rt60_range))
    try:
        absorption, order = pra.inverse_sabine(rt60, list(dims))
    except ValueError:  # a small room cannot be that reverberant: the most it can be
        absorption, order = 0.02, 60
    mic = np.array([rng.uniform(0.5, d - 0.5) for d in dims])
    for _ in range(100):
        direction = rng.normal(size=3)
        direction[2] *= 0.2
        talker = mic + direction / np.linalg.norm(direction) * rng.uniform(0.4, 3.0)
        if all(0.3 < t < d - 0.3 for t, d in zip(talker, dims)):
            break
    else:
        talker = np.array(dims) / 2
    return _shoebox_rir(dims, tuple(talker), tuple(mic), float(absorption), int(min(order, 40)))


def reverberate(audio: np.ndarray, h: np.ndarray) -> np.ndarray:
    """`audio` through impulse response `h` (direct sound at lag 0), same length and active level."""
    x = np.asarray(audio, np.float64)
    y = fftconvolve(x, h)[: x.size]
    return y * (active_rms(x) / (active_rms(y) + 1e-12))


def _seed(uid: str, cond: Condition) -> int:
    return zlib.crc32(f"{uid}|{cond.name}".encode())


def apply_condition(audio: np.ndarray, cond: Condition, uid: str) -> np.ndarray:
    """`audio` as heard in `cond`: room, then noise (its start point drawn from the utterance id and
    the condition name, so a condition always gives the same samples). float32, peak ≤ 0.99."""
    x = np.asarray(audio, np.float64)
    if cond.rt60_s > 0:
        x = reverberate(x, eval_rir(cond.rt60_s))
    if cond.noise is not None:
        bank = eval_noises()
        if cond.noise not in bank:
            raise AnimafaceError(f"condition {cond.name!r}: no {cond.noise} noise installed "
                                 "(scripts/setup.sh installs the packages the noise bank reads)")
        rng = np.random.default_rng(_seed(uid, cond))
        x = mix_at_snr(x, noise_segment(bank[cond.noise].audio(), x.size, rng), cond.snr_db)
    peak = float(np.max(np.abs(x))) if x.size else 0.0
    if peak > 0.99:
        x = x * (0.99 / peak)
    return x.astype(np.float32)
