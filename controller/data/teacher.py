"""The teacher: timed phonemes → ARKit blendshape tracks, by dominance-function coarticulation.

Cohen and Massaro's model (1993): every phone has a target for each articulator and a
dominance that rises towards the phone's centre and decays away from it, faster after it
(carry-over) than before it (anticipation). The face at time t is the dominance-weighted mean
of the targets of all phones: low-dominance phones (/h/, /t/, /k/ for the lips) take their
shape from their neighbours, high-dominance ones (/p b m/ for the lips, vowels for the jaw)
impose theirs. One change to the original: the dominance is flat over the middle of the phone
(`plateau`), so long vowels hold their shape instead of peaking for an instant.

Speech also has hard requirements that a weighted mean alone does not guarantee, so after
blending: the lips close on /p b m/ (mouthClose = jawOpen, ARKit's "lips together" whatever the
jaw does, plus press), /f v/ tuck the lower lip under the upper teeth, /u w/ reach rounding;
and the jaw moves like a jaw: speed limited, then smoothed, which bounds its acceleration.

All parameters are in the tables below (`VISEMES`, the `Dominance` presets and
`TeacherParams`) so a reader can check them against phonetics.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np
from scipy.ndimage import gaussian_filter1d

from animaface.controller.arkit import ARKIT_INDEX, ARKIT_NAMES
from animaface.controller.data.phonemes import ARPABET, SILENCE, Segment, check_segments
from animaface.controller.track import Track

GROUPS: tuple[str, ...] = ("jaw", "round", "spread", "lips")

#: Short target names used in the table → the ARKit channels they drive (pairs move together).
CHANNELS: dict[str, tuple[str, ...]] = {
    "jaw": ("jawOpen",),
    "funnel": ("mouthFunnel",),
    "pucker": ("mouthPucker",),
    "smile": ("mouthSmileLeft", "mouthSmileRight"),
    "stretch": ("mouthStretchLeft", "mouthStretchRight"),
    "rollLower": ("mouthRollLower",),
    "rollUpper": ("mouthRollUpper",),
    "press": ("mouthPressLeft", "mouthPressRight"),
    "lowerDown": ("mouthLowerDownLeft", "mouthLowerDownRight"),
    "upperUp": ("mouthUpperUpLeft", "mouthUpperUpRight"),
    "shrugLower": ("mouthShrugLower",),
    "shrugUpper": ("mouthShrugUpper",),
    "puff": ("cheekPuff",),
    "tongue": ("tongueOut",),
}
#: Which dominance group governs each short target.
TARGET_GROUP: dict[str, str] = {
    "jaw": "jaw", "funnel": "round", "pucker": "round", "smile": "spread", "stretch": "spread",
    "rollLower": "lips", "rollUpper": "lips", "press": "lips", "lowerDown": "lips", "upperUp": "lips",
    "shrugLower": "lips", "shrugUpper": "lips", "puff": "lips", "tongue": "lips",
}
#: The channels the teacher drives (mouthClose comes from the closure constraint).
DRIVEN: tuple[str, ...] = tuple(ch for t in CHANNELS for ch in CHANNELS[t]) + ("mouthClose",)


@dataclass(frozen=True)
class Dominance:
    """How strongly a phone imposes its target on each articulator group (Cohen–Massaro α)."""

    jaw: float
    round: float
    spread: float
    lips: float

    def by_group(self) -> tuple[float, float, float, float]:
        return (self.jaw, self.round, self.spread, self.lips)


#                         jaw   round spread lips
VOWEL = Dominance(        1.00, 0.60, 0.60, 0.50)
ROUNDED_VOWEL = Dominance(1.00, 1.00, 0.70, 0.50)
BILABIAL = Dominance(     0.70, 0.30, 0.30, 1.00)  # lips are the articulator
LABIODENTAL = Dominance(  0.80, 0.30, 0.30, 1.00)
DENTAL = Dominance(       0.70, 0.15, 0.20, 0.60)  # tongue between the teeth: jaw near closed
ALVEOLAR = Dominance(     0.50, 0.08, 0.15, 0.20)  # tongue tip: lips free to coarticulate
SIBILANT = Dominance(     0.90, 0.10, 0.30, 0.30)  # /s z/ need the teeth close together
POSTALVEOLAR = Dominance( 0.90, 0.80, 0.30, 0.60)  # English /sh zh ch jh/ protrude the lips
VELAR = Dominance(        0.30, 0.05, 0.10, 0.10)
LATERAL = Dominance(      0.40, 0.10, 0.20, 0.20)
RHOTIC = Dominance(       0.50, 0.70, 0.30, 0.30)  # English /r/ is lip-rounded
GLIDE_W = Dominance(      0.70, 1.00, 0.60, 0.50)
GLIDE_Y = Dominance(      0.60, 0.30, 0.80, 0.30)
GLOTTAL = Dominance(      0.05, 0.05, 0.05, 0.05)  # /h/ takes the shape of the next vowel
PAUSE = Dominance(        0.60, 0.50, 0.50, 0.50)  # silence: the face relaxes to neutral


@dataclass(frozen=True)
class Viseme:
    """One phone's mouth: targets (short names, 0..1), dominance, constraint and glide."""

    phone: str
    example: str
    dominance: Dominance
    targets: dict[str, float]
    constraint: str | None = None  # "closure", "labiodental" or "rounding"
    jaw_max: float | None = None  # the jaw must be at most this open at the phone's core
    glide: str | None = None  # diphthongs: the phone whose targets the second part moves to


def _v(phone: str, example: str, dominance: Dominance, constraint: str | None = None,
       jaw_max: float | None = None, glide: str | None = None, **targets: float) -> Viseme:
    unknown = set(targets) - set(CHANNELS)
    assert not unknown, f"{phone}: unknown target names {unknown}"
    return Viseme(phone, example, dominance, targets, constraint, jaw_max, glide)


#: The viseme table. Jaw openings follow vowel height (open /aa/ most, close /iy uw/ least);
#: spread on front vowels, rounding on back rounded vowels and /w r/, closure on bilabials,
#: lower lip under the teeth on labiodentals, lip protrusion on postalveolars, tongue tip
#: between the teeth on dentals. Unlisted channels are 0 (neutral).
VISEMES: dict[str, Viseme] = {v.phone: v for v in (
    # vowels
    _v("AA", "father", VOWEL, jaw=.60, lowerDown=.30, upperUp=.10),
    _v("AE", "cat", VOWEL, jaw=.50, stretch=.30, smile=.10, lowerDown=.30, upperUp=.15),
    _v("AH", "but", VOWEL, jaw=.40, lowerDown=.15),
    _v("AX", "about", VOWEL, jaw=.25, lowerDown=.08),
    _v("AO", "thought", ROUNDED_VOWEL, jaw=.50, funnel=.45, pucker=.15, lowerDown=.10),
    _v("EH", "bed", VOWEL, jaw=.35, stretch=.25, smile=.10, lowerDown=.15),
    _v("ER", "bird", ROUNDED_VOWEL, jaw=.25, funnel=.25, pucker=.20, shrugUpper=.10),
    _v("IH", "bit", VOWEL, jaw=.20, stretch=.25, smile=.20),
    _v("IY", "beat", VOWEL, jaw=.12, smile=.45, stretch=.35),
    _v("UH", "book", ROUNDED_VOWEL, "rounding", jaw=.20, pucker=.45, funnel=.35),
    _v("UW", "boot", ROUNDED_VOWEL, "rounding", jaw=.12, pucker=.85, funnel=.35),
    # diphthongs: the first part's targets, gliding to the second phone's
    _v("AW", "cow", VOWEL, glide="UH", jaw=.55, lowerDown=.25, upperUp=.10),
    _v("AY", "bite", VOWEL, glide="IY", jaw=.55, lowerDown=.25, upperUp=.10),
    _v("EY", "bait", VOWEL, glide="IY", jaw=.35, stretch=.25, smile=.15, lowerDown=.10),
    _v("OW", "boat", ROUNDED_VOWEL, glide="UW", jaw=.40, funnel=.55, pucker=.30),
    _v("OY", "boy", ROUNDED_VOWEL, glide="IY", jaw=.45, funnel=.45, pucker=.20),
    # consonants
    _v("P", "pie", BILABIAL, "closure", jaw_max=.08, jaw=.05, press=.40, puff=.10, rollLower=.10, rollUpper=.05),
    _v("B", "buy", BILABIAL, "closure", jaw_max=.08, jaw=.05, press=.30, puff=.08, rollLower=.08),
    _v("M", "my", BILABIAL, "closure", jaw_max=.08, jaw=.05, press=.20),
    _v("F", "fee", LABIODENTAL, "labiodental", jaw_max=.14, jaw=.08, rollLower=.55, upperUp=.20),
    _v("V", "vee", LABIODENTAL, "labiodental", jaw_max=.14, jaw=.08, rollLower=.50, upperUp=.18),
    _v("TH", "thin", DENTAL, jaw=.12, tongue=.30, lowerDown=.10),
    _v("DH", "this", DENTAL, jaw=.12, tongue=.20, lowerDown=.08),
    _v("T", "tie", ALVEOLAR, jaw=.15),
    _v("D", "die", ALVEOLAR, jaw=.15),
    _v("N", "nigh", ALVEOLAR, jaw=.15),
    _v("S", "sigh", SIBILANT, jaw=.07, stretch=.15, smile=.10),
    _v("Z", "zoo", SIBILANT, jaw=.07, stretch=.12, smile=.08),
    _v("SH", "shy", POSTALVEOLAR, jaw=.12, funnel=.45, pucker=.25, shrugUpper=.20, shrugLower=.20, upperUp=.20, lowerDown=.20),
    _v("ZH", "vision", POSTALVEOLAR, jaw=.12, funnel=.40, pucker=.22, shrugUpper=.18, shrugLower=.18, upperUp=.18, lowerDown=.18),
    _v("CH", "chin", POSTALVEOLAR, jaw=.12, funnel=.40, pucker=.25, shrugUpper=.20, shrugLower=.20, upperUp=.15, lowerDown=.15),
    _v("JH", "gin", POSTALVEOLAR, jaw=.12, funnel=.38, pucker=.22, shrugUpper=.18, shrugLower=.18, upperUp=.15, lowerDown=.15),
    _v("K", "kite", VELAR, jaw=.20),
    _v("G", "guy", VELAR, jaw=.20),
    _v("NG", "sing", VELAR, jaw=.18),
    _v("L", "lie", LATERAL, jaw=.20, lowerDown=.05),
    _v("R", "rye", RHOTIC, jaw=.15, pucker=.35, funnel=.30),
    _v("W", "why", GLIDE_W, "rounding", jaw=.08, pucker=.95, funnel=.40),
    _v("Y", "yes", GLIDE_Y, jaw=.10, smile=.35, stretch=.30),
    _v("HH", "high", GLOTTAL, jaw=.30),
    _v(SILENCE, "(pause)", PAUSE),
)}
assert set(VISEMES) == set(ARPABET), set(ARPABET) ^ set(VISEMES)


@dataclass(frozen=True)
class TeacherParams:
    """The teacher's timing and motion limits (seconds, and jawOpen units per second)."""

    fps: float = 100.0
    #: e-folding rates (1/s) of dominance before (anticipation) and after (carry-over) a phone.
    #: Lip rounding is anticipated furthest (it starts several consonants early in English).
    rates: dict[str, tuple[float, float]] = field(default_factory=lambda: {
        "jaw": (30.0, 35.0), "round": (12.0, 20.0), "spread": (20.0, 25.0), "lips": (35.0, 40.0)})
    plateau: float = 0.5  # share of each phone over which its dominance is flat
    diphthong_split: float = 0.55  # where a diphthong's second target takes over
    jaw_max_speed: float = 6.0  # jawOpen units/s (≈ 150 mm/s if jawOpen 1 ≈ 25 mm)
    jaw_smooth_s: float = 0.02  # Gaussian σ after speed limiting: bounds jaw acceleration
    lip_smooth_s: float = 0.01  # Gaussian σ on the lip channels before the constraints
    core_margin: float = 0.15  # a constraint holds over the phone minus this share at each end
    ramp_s: float = 0.03  # a constraint fades in and out over this time around its core
    rounding_floor: float = 0.85  # /u w/ reach at least this share of their rounding targets
    background: float = 1e-3  # dominance of neutral everywhere, so the mean is always defined

    def jaw_max_accel(self) -> float:
        """The acceleration bound that speed limiting followed by Gaussian smoothing guarantees."""
        return 2.0 * self.jaw_max_speed / (np.sqrt(2.0 * np.pi) * self.jaw_smooth_s)


_TARGETS: tuple[str, ...] = tuple(CHANNELS)
_GROUP_OF_TARGET = np.array([GROUPS.index(TARGET_GROUP[t]) for t in _TARGETS])


def _target_vector(v: Viseme) -> np.ndarray:
    return np.array([v.targets.get(t, 0.0) for t in _TARGETS])


@dataclass(frozen=True)
class _Unit:
    """A stretch of time with one target (a phone, or one half of a diphthong)."""

    targets: np.ndarray
    alpha: np.ndarray  # per group
    start: float
    end: float


def _units(segs: Sequence[Segment], params: TeacherParams) -> list[_Unit]:
    out: list[_Unit] = []
    for s in segs:
        v = VISEMES[s.phone]
        alpha = np.array(v.dominance.by_group())
        if v.glide is None:
            out.append(_Unit(_target_vector(v), alpha, s.start, s.end))
        else:
            mid = s.start + params.diphthong_split * s.duration
            out.append(_Unit(_target_vector(v), alpha, s.start, mid))
            out.append(_Unit(_target_vector(VISEMES[v.glide]), alpha, mid, s.end))
    return out


def _blend(units: Sequence[_Unit], times: np.ndarray, params: TeacherParams) -> np.ndarray:
    """Dominance-weighted mean of targets: (T, len(_TARGETS))."""
    ant = np.array([params.rates[g][0] for g in GROUPS])
    car = np.array([params.rates[g][1] for g in GROUPS])
    num = np.zeros((times.size, len(_TARGETS)))
    den = np.full((times.size, len(_TARGETS)), params.background)
    reach = 14.0 / min(ant.min(), car.min())  # beyond this the dominance is below e^-14
    for u in units:
        c = 0.5 * (u.start + u.end)
        half = 0.5 * params.plateau * (u.end - u.start)
        i0, i1 = np.searchsorted(times, [u.start - reach, u.end + reach])
        tt = times[i0:i1, None]
        before = np.maximum(c - half - tt, 0.0)
        after = np.maximum(tt - c - half, 0.0)
        dom = u.alpha[None, :] * np.exp(-(before * ant[None, :] + after * car[None, :]))  # (t, G)
        d = dom[:, _GROUP_OF_TARGET]
        num[i0:i1] += d * u.targets[None, :]
        den[i0:i1] += d
    return num / den


def _speed_limit(x: np.ndarray, step: float) -> np.ndarray:
    """Zero-lag speed limit: the mean of a forward and a backward rate limiter (both ≤ step)."""
    fwd = x.copy()
    for k in range(1, x.size):
        fwd[k] = min(max(x[k], fwd[k - 1] - step), fwd[k - 1] + step)
    bwd = x.copy()
    for k in range(x.size - 2, -1, -1):
        bwd[k] = min(max(x[k], bwd[k + 1] - step), bwd[k + 1] + step)
    return 0.5 * (fwd + bwd)


def _core(s: Segment, params: TeacherParams, frame: float) -> tuple[float, float]:
    """Where a constraint must hold: the phone minus a margin at each end, never under a frame."""
    a, b = s.start + params.core_margin * s.duration, s.end - params.core_margin * s.duration
    if b - a < frame:
        a, b = s.centre - 0.5 * frame, s.centre + 0.5 * frame
    return a, b


def _window(times: np.ndarray, core: tuple[float, float], ramp: float) -> np.ndarray:
    """1 over the core, a raised-cosine fade over `ramp` on each side, 0 beyond."""
    a, b = core
    dist = np.maximum(np.maximum(a - times, times - b), 0.0)
    w = np.where(dist < ramp, 0.5 + 0.5 * np.cos(np.pi * dist / ramp), 0.0)
    return w


def _jaw(raw: np.ndarray, times: np.ndarray, segs: Sequence[Segment], params: TeacherParams) -> np.ndarray:
    """Speed-limit the blended jaw, keep it under the constraint caps, then smooth it."""
    dt = 1.0 / params.fps
    x = _speed_limit(raw, params.jaw_max_speed * dt)
    cap = np.ones_like(x)
    for s in segs:
        jaw_max = VISEMES[s.phone].jaw_max
        if jaw_max is None:
            continue
        a, b = _core(s, params, dt)
        dist = np.maximum(np.maximum(a - times, times - b), 0.0)
        cap = np.minimum(cap, jaw_max + params.jaw_max_speed * dist)  # a cone the jaw can follow
    x = np.minimum(x, cap)
    x = gaussian_filter1d(x, params.jaw_smooth_s * params.fps, mode="nearest")
    return np.clip(x, 0.0, 1.0)


#: The order the constraints are applied in: each may overwrite the ones before it where they overlap.
_CONSTRAINT_ORDER = {"rounding": 0, "labiodental": 1, "closure": 2}


def teacher_track(segments: Sequence[Segment], duration: float | None = None,
                  params: TeacherParams | None = None) -> Track:
    """The mouth for a timed phone sequence: all 52 ARKit channels at `params.fps`, frame k at k/fps.

    `duration` (seconds) defaults to the end of the last segment; the track covers [0, duration].
    """
    p = params or TeacherParams()
    segs = list(segments)
    check_segments(segs)
    total = float(duration if duration is not None else segs[-1].end)
    n = int(round(total * p.fps)) + 1
    times = np.arange(n) / p.fps
    blended = _blend(_units(segs, p), times, p)
    col = {t: i for i, t in enumerate(_TARGETS)}
    lip_sigma = p.lip_smooth_s * p.fps
    tgt = {t: gaussian_filter1d(blended[:, i], lip_sigma, mode="nearest") for t, i in col.items()}
    jaw = _jaw(blended[:, col["jaw"]], times, segs, p)
    close = np.zeros(n)
    frame = 1.0 / p.fps
    constrained = [s for s in segs if VISEMES[s.phone].constraint is not None]
    # closures last: a neighbour's rounding or tucked lip fades over the bilabial's core and must
    # not part the lips again, whatever order the phones come in
    for s in sorted(constrained, key=lambda s: _CONSTRAINT_ORDER[VISEMES[s.phone].constraint]):
        v = VISEMES[s.phone]
        w = _window(times, _core(s, p, frame), p.ramp_s)
        if v.constraint == "closure":
            close = (1 - w) * close + w * jaw
            for t in ("funnel", "lowerDown", "upperUp"):
                tgt[t] = tgt[t] * (1 - w)
            tgt["press"] = np.maximum(tgt["press"], w * v.targets.get("press", 0.0))
        elif v.constraint == "labiodental":
            close = close * (1 - w)
            tgt["lowerDown"] = tgt["lowerDown"] * (1 - w)
            for t in ("rollLower", "upperUp"):
                tgt[t] = np.maximum(tgt[t], w * v.targets.get(t, 0.0))
        elif v.constraint == "rounding":
            for t in ("pucker", "funnel"):
                tgt[t] = np.maximum(tgt[t], w * p.rounding_floor * v.targets.get(t, 0.0))
    values = np.zeros((n, len(ARKIT_NAMES)), np.float32)
    for t, arr in tgt.items():
        for ch in CHANNELS[t]:
            values[:, ARKIT_INDEX[ch]] = arr
    values[:, ARKIT_INDEX["jawOpen"]] = jaw
    values[:, ARKIT_INDEX["mouthClose"]] = np.minimum(close, jaw)  # lips cannot pass each other
    return Track(times, ARKIT_NAMES, np.clip(values, 0.0, 1.0))
