"""Phonemes: one inventory (ARPAbet, as in CMUdict) and the tables that map every engine's symbols onto it.

Each TTS engine and the aligner name phones in their own set: espeak-ng's mnemonics, the
SAMPA of the MBROLA voices' .pho files, Festival/Flite's "radio" set (lower-case ARPAbet), Festival's
British MRPA set, and pocketsphinx's upper-case ARPAbet. The teacher only knows ARPAbet, so
every symbol passes through `to_arpabet` here. The tables are facts about those phone sets
(taken from their documentation and checked against what the engines emit), kept as data.
"""

from __future__ import annotations

import logging
import re
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from typing import Literal

from animaface.controller.errors import AnimafaceError

log = logging.getLogger(__name__)

PhoneSet = Literal["arpabet", "espeak", "mbrola", "radio", "mrpa", "sphinx"]

SILENCE = "SIL"

#: ARPAbet as CMUdict uses it (stress digits removed), plus AX (schwa, which espeak and
#: Festival report separately from AH) and SIL (pause or silence).
VOWELS: tuple[str, ...] = ("AA", "AE", "AH", "AO", "AW", "AX", "AY", "EH", "ER", "EY", "IH", "IY",
                           "OW", "OY", "UH", "UW")
CONSONANTS: tuple[str, ...] = ("B", "CH", "D", "DH", "F", "G", "HH", "JH", "K", "L", "M", "N", "NG",
                               "P", "R", "S", "SH", "T", "TH", "V", "W", "Y", "Z", "ZH")
ARPABET: tuple[str, ...] = (*VOWELS, *CONSONANTS, SILENCE)
BILABIALS: frozenset[str] = frozenset({"P", "B", "M"})
LABIODENTALS: frozenset[str] = frozenset({"F", "V"})
ROUNDED: frozenset[str] = frozenset({"UW", "UH", "OW", "AO", "W", "OY"})

#: espeak-ng English mnemonics (after stress marks are removed) → ARPAbet. None: a modifier
#: that belongs to the phone before it (its time is merged into that phone).
ESPEAK: dict[str, str | None] = {
    # vowels (en-us, en-gb and regional voices)
    "a": "AE", "aa": "AE", "a#": "AX", "A:": "AA", "A@": "AA", "A~": "AA", "0": "AA", "0@": "AO",
    "E": "EH", "E2": "EH", "E3": "EH", "e": "EH", "e@": "EH", "eI": "EY",
    "I": "IH", "I2": "IH", "I#": "IH", "IR": "IH", "i": "IY", "i:": "IY", "i@": "IY", "i@3": "IY",
    "O": "AO", "O2": "AO", "O:": "AO", "O@": "AO", "o@": "AO", "OI": "OY", "oU": "OW", "o": "OW",
    "U": "UH", "U@": "UH", "u:": "UW", "u": "UW", "V": "AH", "VR": "AH",
    "aI": "AY", "aI2": "AY", "aI3": "AY", "aI@": "AY", "aU": "AW", "aU@": "AW",
    "@": "AX", "@-": "AX", "@2": "AX", "@5": "AX", "@r": "ER", "3": "ER", "3:": "ER",
    "@L": "L",  # syllabic l, as in "bottle"
    # consonants
    "p": "P", "b": "B", "t": "T", "t#": "T", "t2": "T", "t[": "T", "d": "D", "d#": "D",
    "k": "K", "g": "G", "x": "K", "?": "HH", "m": "M", "n": "N", "n-": "N", "N": "NG",
    "f": "F", "v": "V", "T": "TH", "D": "DH", "s": "S", "z": "Z", "S": "SH", "Z": "ZH",
    "h": "HH", "tS": "CH", "dZ": "JH", "l": "L", "l#": "L", "l/": "L", "r": "R", "r-": "R",
    "w": "W", "w#": "W", "j": "Y", "W": "W",
    # pauses and modifiers
    "_": SILENCE, "_:": SILENCE, "_!": SILENCE, "_^_": SILENCE, "_|": SILENCE, "||": SILENCE, "|": None,
    ";": None, ":": None,
}

#: The SAMPA symbols espeak-ng writes in .pho files for the MBROLA English voices (us1, us2, us3
#: American; en1 British) → ARPAbet. `4` is the American flap (as in "better"), `5` en1's dark l,
#: `_h` marks aspiration and `=` a syllabic consonant.
MBROLA: dict[str, str | None] = {
    # vowels
    "{": "AE", "A": "AA", "A:": "AA", "A~": "AA", "Q": "AA", "O": "AO", "O:": "AO", "O2": "AO",
    "E": "EH", "e": "EH", "e@": "EH", "EI": "EY", "eI": "EY", "I": "IH", "i": "IY", "i:": "IY",
    "I@": "IY", "U": "UH", "U@": "UH", "u": "UW", "u:": "UW", "V": "AH", "@": "AX", "r=": "ER",
    "3:": "ER", "@U": "OW", "AI": "AY", "aI": "AY", "aU": "AW", "OI": "OY",
    # consonants
    "p": "P", "p_h": "P", "b": "B", "t": "T", "t_h": "T", "4": "D", "d": "D", "k": "K", "k_h": "K",
    "g": "G", "m": "M", "m=": "M", "n": "N", "n=": "N", "N": "NG", "f": "F", "v": "V", "T": "TH",
    "D": "DH", "s": "S", "z": "Z", "S": "SH", "Z": "ZH", "h": "HH", "tS": "CH", "dZ": "JH",
    "l": "L", "l=": "L", "l/": "L", "5": "L", "r": "R", "w": "W", "j": "Y", "?": "HH", "x": "K",
    # pause
    "_": SILENCE,
}

#: Festival/Flite "radio" phone set: lower-case ARPAbet and `pau`.
RADIO: dict[str, str | None] = {p.lower(): p for p in ARPABET if p != SILENCE} | {
    "pau": SILENCE, "h#": SILENCE, "brth": SILENCE, "ax": "AX", "axr": "ER", "dx": "T", "el": "L",
    "em": "M", "en": "N", "nx": "N", "hv": "HH", "ix": "IH", "ux": "UW",
}

#: Festival's MRPA phone set (British voices rab_diphone, don_diphone).
MRPA: dict[str, str | None] = {
    "#": SILENCE, "uh": "AH", "e": "EH", "a": "AE", "o": "AA", "i": "IH", "u": "UH", "ii": "IY",
    "uu": "UW", "oo": "AO", "aa": "AA", "@@": "ER", "ai": "AY", "ei": "EY", "oi": "OY", "au": "AW",
    "ou": "OW", "e@": "EH", "i@": "IY", "u@": "UH", "@": "AX", "p": "P", "t": "T", "k": "K",
    "b": "B", "d": "D", "g": "G", "s": "S", "z": "Z", "sh": "SH", "zh": "ZH", "f": "F", "v": "V",
    "th": "TH", "dh": "DH", "ch": "CH", "jh": "JH", "h": "HH", "m": "M", "n": "N", "ng": "NG",
    "l": "L", "y": "Y", "r": "R", "w": "W",
}

#: pocketsphinx en-us: upper-case ARPAbet; SIL and filler phones are silence.
SPHINX: dict[str, str | None] = {p: p for p in ARPABET} | {"SIL": SILENCE, "+NSN+": SILENCE,
                                                            "+SPN+": SILENCE, "+BREATH+": SILENCE}

_TABLES: dict[str, dict[str, str | None]] = {"espeak": ESPEAK, "mbrola": MBROLA, "radio": RADIO,
                                             "mrpa": MRPA, "sphinx": SPHINX}
_STRESS = re.compile(r"^[',=%]+")


class PhonemeError(AnimafaceError):
    """A phone sequence that cannot be used (times out of order, unknown phone set)."""


def to_arpabet(symbol: str, phoneset: PhoneSet) -> str | None:
    """One engine symbol → ARPAbet; None for a modifier that extends the phone before it.

    An unknown symbol is logged and taken as HH, the phone with the least say over the mouth,
    so one odd symbol never breaks a corpus; the engine tests check that none is unknown.
    """
    s = symbol.strip()
    if phoneset == "arpabet":
        p = s.upper().rstrip("012")
        if p in ARPABET:
            return p
    else:
        table = _TABLES.get(phoneset)
        if table is None:
            raise PhonemeError(f"unknown phone set {phoneset!r}; use one of arpabet, {', '.join(_TABLES)}")
        key = _STRESS.sub("", s) if phoneset == "espeak" else s
        if key in table:
            return table[key]
        if phoneset == "espeak" and key.rstrip(":") in table:
            return table[key.rstrip(":")]
    log.warning("unknown %s phone %r: taken as HH", phoneset, symbol)
    return "HH"


def is_known(symbol: str, phoneset: PhoneSet) -> bool:
    """Whether `symbol` is in the table (used by the engine tests to catch gaps)."""
    if phoneset == "arpabet":
        return symbol.strip().upper().rstrip("012") in ARPABET
    key = _STRESS.sub("", symbol.strip()) if phoneset == "espeak" else symbol.strip()
    table = _TABLES[phoneset]
    return key in table or (phoneset == "espeak" and key.rstrip(":") in table)


@dataclass(frozen=True)
class Segment:
    """One phone (ARPAbet) from `start` to `end`, in seconds from the start of the audio."""

    phone: str
    start: float
    end: float

    @property
    def duration(self) -> float:
        return self.end - self.start

    @property
    def centre(self) -> float:
        return 0.5 * (self.start + self.end)


def segments_from_starts(starts: Iterable[tuple[str | None, float]], duration: float) -> list[Segment]:
    """Phones given by their start times (as engines report them) → contiguous segments.

    Each phone lasts until the next one starts; the last lasts until `duration`. A None phone
    (a modifier) extends the phone before it. Silence fills the start when the first phone
    begins late, and neighbouring silences merge.
    """
    items = [(p, float(t)) for p, t in starts]
    segs: list[Segment] = []
    t_prev = 0.0
    for k, (phone, t) in enumerate(items):
        if t < t_prev - 1e-6:
            raise PhonemeError(f"phone {k} ({phone}) starts at {t:.3f} s, before the one before it ({t_prev:.3f} s)")
        t_prev = t
    pending: list[tuple[str, float]] = []
    for phone, t in items:
        if phone is None:
            continue
        pending.append((phone, min(max(t, 0.0), duration)))
    if not pending or pending[0][1] > 0.0:
        pending.insert(0, (SILENCE, 0.0))
    for k, (phone, t) in enumerate(pending):
        end = pending[k + 1][1] if k + 1 < len(pending) else duration
        if end <= t:
            continue
        segs.append(Segment(phone, t, end))
    return merge_silences(segs, duration)


def segments_from_ends(ends: Iterable[tuple[str | None, float]], duration: float | None = None) -> list[Segment]:
    """Phones given by their end times (as Festival and Flite report them) → contiguous segments."""
    out: list[tuple[str | None, float]] = []
    t = 0.0
    last_end = 0.0
    for phone, end in ends:
        out.append((phone, t))
        t = float(end)
        last_end = t
    total = duration if duration is not None else last_end
    if total > last_end + 1e-6:
        out.append((SILENCE, last_end))  # audio after the last phone is silence
    return segments_from_starts(out, total)


def merge_silences(segs: Sequence[Segment], duration: float) -> list[Segment]:
    """Merge neighbouring silences, drop empty segments, and stretch the last one to `duration`."""
    out: list[Segment] = []
    for s in segs:
        if s.end <= s.start:
            continue
        if out and out[-1].phone == SILENCE and s.phone == SILENCE:
            out[-1] = Segment(SILENCE, out[-1].start, s.end)
        else:
            out.append(s)
    if not out:
        return [Segment(SILENCE, 0.0, duration)]
    if out[-1].end < duration:
        last = out[-1]
        if last.phone == SILENCE:
            out[-1] = Segment(SILENCE, last.start, duration)
        else:
            out.append(Segment(SILENCE, last.end, duration))
    elif out[-1].end > duration:
        out = [s for s in out if s.start < duration]
        out[-1] = Segment(out[-1].phone, out[-1].start, duration)
    return out


def check_segments(segs: Sequence[Segment]) -> None:
    """Refuse sequences the teacher cannot use: unknown phones, gaps, overlaps, reversed times."""
    if not segs:
        raise PhonemeError("an utterance needs at least one phone")
    for k, s in enumerate(segs):
        if s.phone not in ARPABET:
            raise PhonemeError(f"phone {k} ({s.phone!r}) is not ARPAbet; map it with to_arpabet first")
        if not s.end > s.start:
            raise PhonemeError(f"phone {k} ({s.phone}) ends at {s.end:.3f} s, not after its start {s.start:.3f} s")
        if k and abs(s.start - segs[k - 1].end) > 1e-6:
            raise PhonemeError(f"phone {k} ({s.phone}) starts at {s.start:.3f} s but the phone before ends at "
                               f"{segs[k - 1].end:.3f} s; segments must be contiguous")


def to_records(segs: Sequence[Segment]) -> list[list[object]]:
    """Segments as JSON-friendly [phone, start, end] rows (for manifests), times in ms precision."""
    return [[s.phone, round(s.start, 4), round(s.end, 4)] for s in segs]


def from_records(rows: Iterable[Sequence[object]]) -> list[Segment]:
    """The inverse of `to_records`."""
    return [Segment(str(r[0]), float(r[1]), float(r[2])) for r in rows]  # type: ignore[arg-type]
