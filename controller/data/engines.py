"""Text-to-speech engines that say exactly when each phone starts.

Four engines, each with its own voices, all reporting phone times that match their audio:

- `espeak`: espeak-ng through its C API (the library from the espeakng-loader wheel, else the
  system's). Phoneme events carry the sample at which each phone starts. 8 English accents ×
  ~100 voice variants; rate, pitch and intonation range are parameters.
- `mbrola`: the MBROLA diphone voices us1, us2, us3 and en1 (recordings of real speakers, the
  closest to human speech here). The system's espeak-ng writes the phones, durations and pitch
  as a .pho file; its vowels, half as long as any other engine's, are stretched, the pitch
  shifted, and the mbrola program speaks it. Phone times are the .pho's own.
- `flite`: the flite program, `-psdur` prints each segment's end time; voices kal, kal16, awb,
  rms, slt.
- `festival`: the festival program running a short Scheme script that saves the wave and
  prints each segment's end time; diphone voices kal, ked, rab and the HTS voice slt (don_diphone is left out: its
  phone times miss its audio by up to 50 ms).

Every engine's audio is resampled to 16 kHz mono float32 and its phones mapped to ARPAbet.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import difflib
import functools
import logging
import math
import os
import pickle
import re
import shutil
import subprocess
import tempfile
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import TypeVar

import numpy as np
import soundfile as sf

from animaface.controller.data.phonemes import (SILENCE, VOWELS, PhoneSet, Segment, segments_from_ends, segments_from_starts,
                                                to_arpabet)
from animaface.controller.errors import AnimafaceError

log = logging.getLogger(__name__)

SAMPLE_RATE = 16_000
T = TypeVar("T")


class EngineError(AnimafaceError):
    """A TTS engine or voice that is missing or failed."""


@dataclass(frozen=True)
class Voice:
    """One voice of one engine. `speaker` groups voices that are the same person (for splits)."""

    engine: str
    name: str
    speaker: str
    phoneset: PhoneSet
    description: str = ""

    @property
    def id(self) -> str:
        return f"{self.engine}:{self.name}"


@dataclass(frozen=True)
class Prosody:
    """How to say it: relative rate (1 = the voice's default), pitch shift, intonation range."""

    rate: float = 1.0
    pitch_st: float = 0.0  # semitones up (+) or down (−) from the voice's own pitch
    range: float = 1.0  # relative intonation range

    def __post_init__(self) -> None:
        if not (0.3 <= self.rate <= 3.0 and -12 <= self.pitch_st <= 12 and 0.0 <= self.range <= 3.0):
            raise EngineError(f"prosody out of range: rate {self.rate:g} (0.3–3), pitch {self.pitch_st:g} "
                              f"semitones (−12–12), range {self.range:g} (0–3)")


@dataclass(frozen=True)
class Synthesis:
    """Speech and its phones: 16 kHz mono float32 audio, ARPAbet segments covering it."""

    audio: np.ndarray
    sample_rate: int
    segments: list[Segment]
    voice: Voice
    prosody: Prosody
    native: list[tuple[str, float]] = field(default_factory=list)  # the engine's own symbols and start times

    @property
    def duration(self) -> float:
        return self.audio.size / self.sample_rate


def to_16k(audio: np.ndarray, rate: int) -> np.ndarray:
    """Resample to 16 kHz with a linear-phase polyphase filter (no delay), as float32."""
    x = np.asarray(audio, dtype=np.float64)
    if rate != SAMPLE_RATE:
        g = math.gcd(int(rate), SAMPLE_RATE)
        from scipy.signal import resample_poly  # slow to import: only when a voice needs it
        x = resample_poly(x, SAMPLE_RATE // g, int(rate) // g)
    return x.astype(np.float32)


# --------------------------------------------------------------------------------------------
# espeak-ng through its C API

_AUDIO_OUTPUT_SYNCHRONOUS = 2
_INIT_PHONEME_EVENTS = 0x0001
_INIT_DONT_EXIT = 0x8000
_CHARS_UTF8 = 1
_POS_CHARACTER = 1
_EVENT_LIST_TERMINATED, _EVENT_PHONEME, _EVENT_SAMPLERATE = 0, 7, 8
_PARAM_RATE, _PARAM_PITCH, _PARAM_RANGE = 1, 3, 4


class _EventId(ctypes.Union):
    _fields_ = [("number", ctypes.c_int), ("name", ctypes.c_char_p), ("string", ctypes.c_char * 8)]


class _Event(ctypes.Structure):
    _fields_ = [("type", ctypes.c_int), ("unique_identifier", ctypes.c_uint), ("text_position", ctypes.c_int),
                ("length", ctypes.c_int), ("audio_position", ctypes.c_int), ("sample", ctypes.c_int),
                ("user_data", ctypes.c_void_p), ("id", _EventId)]


_SYNTH_CALLBACK = ctypes.CFUNCTYPE(ctypes.c_int, ctypes.POINTER(ctypes.c_short), ctypes.c_int, ctypes.POINTER(_Event))


class EspeakLibrary:
    """One loaded libespeak-ng with its data: synthesis with phoneme events, one call at a time.

    The C library keeps its state per process, so there is one instance per library per
    process (`espeak_library`); the callback's buffers live on the instance.
    """

    def __init__(self, lib_path: str, data_path: str) -> None:
        self.lib_path, self.data_path = lib_path, data_path
        try:
            self._lib = ctypes.CDLL(lib_path)
        except OSError as err:
            raise EngineError(f"{lib_path}: cannot load espeak-ng ({err})") from None
        lib = self._lib
        lib.espeak_Initialize.argtypes = [ctypes.c_int, ctypes.c_int, ctypes.c_char_p, ctypes.c_int]
        lib.espeak_SetVoiceByName.argtypes = [ctypes.c_char_p]
        lib.espeak_SetParameter.argtypes = [ctypes.c_int, ctypes.c_int, ctypes.c_int]
        lib.espeak_Synth.argtypes = [ctypes.c_void_p, ctypes.c_size_t, ctypes.c_uint, ctypes.c_int, ctypes.c_uint,
                                     ctypes.c_uint, ctypes.c_void_p, ctypes.c_void_p]
        lib.espeak_Info.restype = ctypes.c_char_p
        self._callback = _SYNTH_CALLBACK(self._on_audio)
        self.default_rate = self._initialize()
        self.version = (lib.espeak_Info(None) or b"?").decode()
        self._chunks: list[np.ndarray] = []
        self._events: list[tuple[str, int]] = []
        self._rate = self.default_rate

    def _initialize(self) -> int:
        rate = self._lib.espeak_Initialize(_AUDIO_OUTPUT_SYNCHRONOUS, 0, self.data_path.encode(),
                                           _INIT_PHONEME_EVENTS | _INIT_DONT_EXIT)
        if rate <= 0:
            raise EngineError(f"espeak-ng could not start with data {self.data_path}")
        self._lib.espeak_SetSynthCallback(self._callback)
        return int(rate)

    def _on_audio(self, wav: ctypes.POINTER(ctypes.c_short), n: int, events: ctypes.POINTER(_Event)) -> int:  # type: ignore[valid-type]
        if n > 0:
            self._chunks.append(np.ctypeslib.as_array(wav, (n,)).copy())
        i = 0
        while events[i].type != _EVENT_LIST_TERMINATED:
            ev = events[i]
            if ev.type == _EVENT_PHONEME:
                self._events.append((ev.id.string.decode("utf-8", "replace"), int(ev.sample)))
            elif ev.type == _EVENT_SAMPLERATE:
                self._rate = int(ev.id.number)
            i += 1
        return 0

    def synth(self, text: str, voice: str, wpm: int, pitch: int, pitch_range: int) -> tuple[np.ndarray, int, list[tuple[str, int]]]:
        """(int16 audio, its sample rate, [(phoneme mnemonic, start sample)]), whatever came before.

        espeak-ng keeps state from one utterance to the next in static variables (pitch-period
        phase, noise generators) that no API call resets, so the same request would sound a few
        samples different depending on what was said before, and a corpus would depend on the
        order its utterances were made in. So on POSIX each synthesis runs in a forked child of
        this process, which has loaded the library but never spoken: always the same start.
        """
        if hasattr(os, "fork"):
            return _in_fork(lambda: self._synth_here(text, voice, wpm, pitch, pitch_range))
        return self._synth_here(text, voice, wpm, pitch, pitch_range)

    def _synth_here(self, text: str, voice: str, wpm: int, pitch: int, pitch_range: int) -> tuple[np.ndarray, int, list[tuple[str, int]]]:
        if self._lib.espeak_SetVoiceByName(voice.encode()) != 0:
            raise EngineError(f"espeak-ng has no voice {voice!r} (data {self.data_path})")
        for param, value in ((_PARAM_RATE, wpm), (_PARAM_PITCH, pitch), (_PARAM_RANGE, pitch_range)):
            self._lib.espeak_SetParameter(param, int(value), 0)
        self._chunks, self._events, self._rate = [], [], self.default_rate
        data = text.encode("utf-8") + b"\0"
        status = self._lib.espeak_Synth(data, len(data), 0, _POS_CHARACTER, 0, _CHARS_UTF8, None, None)
        self._lib.espeak_Synchronize()
        if status != 0:
            raise EngineError(f"espeak-ng failed on {text[:40]!r} (status {status})")
        audio = np.concatenate(self._chunks) if self._chunks else np.zeros(0, np.int16)
        return audio, self._rate, list(self._events)


def _reap_children(timeout_s: float) -> None:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        try:
            pid, _ = os.waitpid(-1, os.WNOHANG)
        except ChildProcessError:
            return
        if pid == 0:
            time.sleep(0.001)


def _in_fork(fn: Callable[[], T]) -> T:
    """Run `fn` in a forked child and return its result (EngineError passes through)."""
    r, w = os.pipe()
    pid = os.fork()
    if pid == 0:  # the child: compute, send, leave without running any cleanup of the parent's
        status = 0
        try:
            os.close(r)
            quiet = os.open(os.devnull, os.O_WRONLY)  # MBROLA's warnings go to stderr: keep the CLI clean
            os.dup2(quiet, 2)
            try:
                payload = pickle.dumps(("ok", fn()))
            except EngineError as err:
                payload = pickle.dumps(("error", str(err)))
            except BaseException as err:  # noqa: BLE001 - reported to the parent as a failure
                payload = pickle.dumps(("error", f"espeak-ng failed: {err!r}"))
            view = memoryview(payload)
            while view:
                view = view[os.write(w, view):]
            os.closerange(3, 1 << 16)  # hangs up on any helper (MBROLA's process) so it exits,
            _reap_children(2.0)  # and reaps it, rather than leave it to init as a zombie
        except BaseException:  # noqa: BLE001
            status = 1
        finally:
            os._exit(status)
    os.close(w)
    chunks = []
    with os.fdopen(r, "rb") as f:
        while True:
            chunk = f.read(1 << 20)
            if not chunk:
                break
            chunks.append(chunk)
    _, status = os.waitpid(pid, 0)
    if not chunks:
        raise EngineError(f"espeak-ng's synthesis process died (status {status})")
    kind, value = pickle.loads(b"".join(chunks))
    if kind == "error":
        raise EngineError(value)
    return value  # type: ignore[no-any-return]


@functools.cache
def espeak_library(lib_path: str, data_path: str) -> EspeakLibrary:
    """The process's instance of one espeak-ng library (the C library is process-global)."""
    return EspeakLibrary(lib_path, data_path)


def _system_espeak() -> tuple[str, str] | None:
    """The system's libespeak-ng and its data directory, when installed (Debian: espeak-ng)."""
    lib = ctypes.util.find_library("espeak-ng")
    candidates = ["/usr/lib/x86_64-linux-gnu/libespeak-ng.so.1", "/usr/lib/aarch64-linux-gnu/libespeak-ng.so.1",
                  "/usr/lib/libespeak-ng.so.1"]
    lib_path = next((c for c in candidates if os.path.exists(c)), lib)
    if not lib_path:
        return None
    for data in (Path(lib_path).resolve().parent / "espeak-ng-data", Path("/usr/share/espeak-ng-data"),
                 Path("/usr/lib/x86_64-linux-gnu/espeak-ng-data")):
        if (data / "phontab").exists():
            return str(lib_path), str(data)
    return None


def _wheel_espeak() -> tuple[str, str] | None:
    try:
        import espeakng_loader
    except ImportError:
        return None
    return str(espeakng_loader.get_library_path()), str(espeakng_loader.get_data_path())


#: English accents of espeak-ng (voice names), and variants left out (no voicing to learn from).
ESPEAK_ACCENTS: tuple[str, ...] = ("en-us", "en", "en-gb-scotland", "en-gb-x-rp", "en-029", "en-us-nyc",
                                   "en-gb-x-gbclan", "en-gb-x-gbcwmd")
_ESPEAK_SKIP_VARIANTS = frozenset({"whisper", "whisperf"})
#: espeak's default rate (words per minute) and pitch/range parameters (0..100).
_ESPEAK_WPM, _ESPEAK_PITCH, _ESPEAK_RANGE = 175, 50, 50


def _espeak_params(prosody: Prosody) -> tuple[int, int, int]:
    wpm = int(round(min(max(_ESPEAK_WPM * prosody.rate, 80), 450)))
    pitch = int(round(min(max(_ESPEAK_PITCH + 4.0 * prosody.pitch_st, 0), 100)))
    rng = int(round(min(max(_ESPEAK_RANGE * prosody.range, 0), 100)))
    return wpm, pitch, rng


_UNVOICED_STOPS = frozenset({"P", "T", "K", "CH"})


def _closure_starts(audio: np.ndarray, rate: int, starts: list[tuple[str | None, int]]) -> list[tuple[str | None, int]]:
    """espeak-ng's formant voices report an unvoiced stop at its release: the closure before it
    (near silence) is counted in the phone before. Move each such stop's start back to the
    closure: the steepest fall in energy (at least 10 dB) in the 150 ms before the release
    (after a pause, where there is no fall to see: 60 ms before the release)."""
    hop = max(1, int(0.0025 * rate))
    x = audio.astype(np.float64) / 32768.0
    n = x.size // hop
    if n < 4:
        return list(starts)
    frames = 10.0 * np.log10(np.mean(x[: n * hop].reshape(n, hop) ** 2, axis=1) + 1e-12)
    fall = np.zeros(n)
    fall[1:-1] = frames[:-2] - frames[2:]  # dB lost across the frame
    out = list(starts)
    for k, (phone, sample) in enumerate(starts):
        if phone not in _UNVOICED_STOPS or k == 0:
            continue
        prev_phone, prev_start = out[k - 1]
        if prev_phone == SILENCE:
            out[k] = (phone, max(sample - int(0.06 * rate), prev_start + int(0.01 * rate), 0))
            continue
        a = max(prev_start + int(0.01 * rate), sample - int(0.15 * rate), 0) // hop
        b = min((sample - int(0.005 * rate)) // hop, n - 1)
        if b <= a:
            continue
        j = a + int(np.argmax(fall[a:b]))
        if fall[j] >= 10.0:
            out[k] = (phone, j * hop)
    return out


def _from_espeak(audio: np.ndarray, rate: int, events: Sequence[tuple[str, int]], voice: Voice,
                 prosody: Prosody) -> Synthesis:
    x = to_16k(audio.astype(np.float32) / 32768.0, rate)
    duration = x.size / SAMPLE_RATE
    native = [(name, sample / rate) for name, sample in events]
    mapped = _closure_starts(audio, rate, [(to_arpabet(name, "espeak"), sample) for name, sample in events])
    starts = [(phone, sample / rate) for phone, sample in mapped]
    return Synthesis(x, SAMPLE_RATE, segments_from_starts(starts, duration), voice, prosody, native)


class EspeakEngine:
    """espeak-ng's own formant voices: many accents × variants."""

    name = "espeak"

    def __init__(self) -> None:
        self._where = _wheel_espeak() or _system_espeak()

    def available(self) -> bool:
        return self._where is not None

    def variants(self) -> list[str]:
        if self._where is None:
            return []
        vdir = Path(self._where[1]) / "voices" / "!v"
        names = sorted(p.name for p in vdir.iterdir() if p.is_file()) if vdir.is_dir() else []
        return [n for n in names if re.fullmatch(r"[A-Za-z0-9_]+", n) and n not in _ESPEAK_SKIP_VARIANTS]

    def voices(self) -> list[Voice]:
        out = [Voice(self.name, accent, "espeak:default", "espeak", f"espeak-ng {accent}")
               for accent in ESPEAK_ACCENTS] if self.available() else []
        for variant in self.variants():
            for accent in ESPEAK_ACCENTS:
                out.append(Voice(self.name, f"{accent}+{variant}", f"espeak:{variant}", "espeak",
                                 f"espeak-ng {accent}, variant {variant}"))
        return out

    def synthesize(self, text: str, voice: Voice, prosody: Prosody) -> Synthesis:
        if self._where is None:
            raise EngineError("espeak-ng is not installed: pip install espeakng-loader (or apt-get install espeak-ng)")
        lib = espeak_library(*self._where)
        audio, rate, events = lib.synth(text, voice.name, *_espeak_params(prosody))
        return _from_espeak(audio, rate, events, voice, prosody)


#: MBROLA voices that speak English through espeak-ng: name → (sex, accent).
MBROLA_VOICES: dict[str, str] = {"us1": "female, American", "us2": "male, American",
                                 "us3": "male, American", "en1": "male, British"}


def _mbrola_db(name: str) -> Path | None:
    for root in (Path("/usr/share/mbrola"), Path("/usr/local/share/mbrola"), Path("/usr/share/mbrola/voices")):
        for cand in (root / name / name, root / name):
            if cand.is_file():
                return cand
    return None


#: espeak-ng gives its MBROLA voices vowels about half as long as every other engine's, at the
#: same rate (rate-normalised medians: vowels 37 ms against 72–86 ms for espeak-ng's own voices,
#: Flite and Festival; consonants 68 against 65–72 ms; 6 000 utterances of corpus5c, 2026-12-13;
#: espeak-ng issue #656). The jaw then barely opens on MBROLA speech. Its .pho is re-timed by
#: these factors before MBROLA speaks it, which brings both to the other engines' medians.
MBROLA_VOWEL_STRETCH, MBROLA_CONSONANT_STRETCH = 2.1, 0.95


@dataclass(frozen=True)
class MbrolaLag:
    """How much later an MBROLA voice sounds than its .pho times say: `late_s` for every phone,
    and for a phone after a pause `onset_s + onset_share` × its duration instead (a voice whose
    pause-to-vowel diphones start with silence, which MBROLA stretches with the vowel)."""

    late_s: float = 0.0
    onset_s: float = 0.0
    onset_share: float = 0.0


#: us3 only (us1, us2 and en1 are within a few ms of the others' engines). Its /p/ closures sound
#: 16 ms later than those voices' (median +30 against +9…+14 ms); its voicing after a pause is
#: 21 ms + 12.8 % of the vowel late (+17…+92 ms, residual sd 11 ms; us1's is +5 ms whatever the
#: length). Two texts at three prosodies, 24 onsets and 45 closures per voice, with the
#: stretches above, 2026-12-13. Its phone times are moved by as much, so its teacher tracks
#: move with its sound.
MBROLA_LAGS: dict[str, MbrolaLag] = {"us3": MbrolaLag(late_s=0.016, onset_s=0.021, onset_share=0.128)}


@dataclass(frozen=True)
class PhoLine:
    """One phone of an MBROLA .pho file: symbol, duration (ms), pitch points (% of the phone, Hz)."""

    symbol: str
    ms: float
    pitch: tuple[tuple[float, float], ...] = ()

    def text(self) -> str:
        points = "".join(f" {pos:g} {hz:.1f}" for pos, hz in self.pitch)
        return f"{self.symbol}\t{self.ms:.1f}{points}"


def parse_pho(text: str) -> list[PhoLine]:
    """The phones of a .pho file (comments, blank lines and flush commands skipped)."""
    out: list[PhoLine] = []
    for line in text.splitlines():
        parts = line.split(";", 1)[0].split()
        if len(parts) < 2 or parts[0] == "#":
            continue
        try:
            nums = [float(x) for x in parts[1:]]
        except ValueError:
            raise EngineError(f"espeak-ng wrote an unreadable .pho line: {line.strip()!r}") from None
        out.append(PhoLine(parts[0], nums[0], tuple(zip(nums[1::2], nums[2::2]))))
    return out


def retime_pho(lines: Sequence[PhoLine], vowel: float, consonant: float) -> list[PhoLine]:
    """Stretch vowels by `vowel` and consonants by `consonant`; pauses keep their length.

    Pitch points are placed in % of each phone, so the melody stretches with it.
    """
    out = []
    for ph in lines:
        arpa = to_arpabet(ph.symbol, "mbrola")
        k = 1.0 if arpa in (None, SILENCE) else vowel if arpa in VOWELS else consonant
        out.append(PhoLine(ph.symbol, ph.ms * k, ph.pitch))
    return out


def shift_pitch(lines: Sequence[PhoLine], semitones: float, pitch_range: float) -> list[PhoLine]:
    """Move every pitch point by `semitones` and scale its distance (in log F0) from the median
    by `pitch_range`: the same prosody knobs as the other engines, applied exactly."""
    hz = [f for ph in lines for _, f in ph.pitch if f > 0]
    if not hz:
        return list(lines)
    centre = float(np.median(np.log(hz)))
    gain = 2.0 ** (semitones / 12.0)

    def move(f: float) -> float:
        return float(np.exp(centre + pitch_range * (math.log(f) - centre))) * gain if f > 0 else f

    return [PhoLine(ph.symbol, ph.ms, tuple((pos, move(f)) for pos, f in ph.pitch)) for ph in lines]


class MbrolaEngine:
    """MBROLA diphone voices (apt: espeak-ng mbrola mbrola-us1 …): espeak-ng writes the phones,
    durations and pitch as a .pho file, which is re-timed (`MBROLA_VOWEL_STRETCH`) and given a
    pitch shift and range, then spoken by the mbrola program. The phone times are the .pho's own,
    which MBROLA follows exactly."""

    name = "mbrola"

    def __init__(self) -> None:
        self._where = _system_espeak()  # its data holds the MBROLA voice definitions
        self._espeak = shutil.which("espeak-ng")
        self._mbrola = shutil.which("mbrola")

    def available(self) -> bool:
        return bool(self.voices())

    def voices(self) -> list[Voice]:
        if self._where is None or self._espeak is None or self._mbrola is None:
            return []
        mb = Path(self._where[1]) / "voices" / "mb"
        return [Voice(self.name, v, f"mbrola:{v}", "mbrola", f"MBROLA {v} ({desc})")
                for v, desc in MBROLA_VOICES.items() if (mb / f"mb-{v}").is_file() and _mbrola_db(v) is not None]

    def pho(self, text: str, voice: Voice, prosody: Prosody) -> list[PhoLine]:
        """The .pho MBROLA will speak for `text`: espeak-ng's, re-timed and pitch-shifted."""
        if self._espeak is None or self._mbrola is None:
            raise EngineError(f"MBROLA voices need espeak-ng and mbrola: {INSTALL_HINTS['mbrola']}")
        wpm = _espeak_params(prosody)[0]
        out = _run([self._espeak, "-v", f"mb-{voice.name}", "-s", str(wpm), "-q", "--pho", "--stdin"],
                   f"espeak-ng --pho ({voice.name})", stdin=text)
        lines = parse_pho(out)
        if not lines:
            raise EngineError(f"espeak-ng wrote no phones for MBROLA voice {voice.name}")
        lines = retime_pho(lines, MBROLA_VOWEL_STRETCH, MBROLA_CONSONANT_STRETCH)
        return shift_pitch(lines, prosody.pitch_st, prosody.range)

    def synthesize(self, text: str, voice: Voice, prosody: Prosody) -> Synthesis:
        lines = self.pho(text, voice, prosody)
        db = _mbrola_db(voice.name)
        if db is None or self._mbrola is None:
            raise EngineError(f"MBROLA voice {voice.name} is not installed: apt-get install mbrola-{voice.name}")
        with tempfile.TemporaryDirectory(prefix="animaface-mbrola-") as tmp:
            pho, wav = Path(tmp) / "say.pho", Path(tmp) / "out.wav"
            pho.write_text("\n".join(ph.text() for ph in lines) + "\n", encoding="ascii")
            _run([self._mbrola, "-e", str(db), str(pho), str(wav)], f"mbrola ({voice.name})")
            audio, rate = sf.read(wav, dtype="float32")
        if audio.size == 0:
            raise EngineError(f"MBROLA voice {voice.name} produced no audio; is mbrola-{voice.name} installed?")
        x = to_16k(audio, int(rate))  # mbrola writes mono
        lag = MBROLA_LAGS.get(voice.name, MbrolaLag())
        starts: list[tuple[str | None, float]] = []
        native, t, before = [], 0.0, SILENCE
        for ph in lines:
            phone, dur = to_arpabet(ph.symbol, "mbrola"), ph.ms / 1000.0
            after_pause = before == SILENCE and phone != SILENCE
            shift = lag.onset_s + lag.onset_share * dur if after_pause else lag.late_s
            starts.append((phone, t + shift))
            native.append((ph.symbol, t))
            t += dur
            before = phone if phone is not None else before
        return Synthesis(x, SAMPLE_RATE, segments_from_starts(starts, x.size / SAMPLE_RATE), voice, prosody, native)


# --------------------------------------------------------------------------------------------
# Flite and Festival, as programs

#: Flite's voices and their mean F0 (Hz) at default settings, for pitch shifts.
FLITE_VOICES: dict[str, tuple[float, str]] = {"kal": (100.0, "male, American, 8 kHz diphones"),
                                              "kal16": (100.0, "male, American, diphones"),
                                              "awb": (115.0, "male, Scottish, clustergen"),
                                              "rms": (105.0, "male, American, clustergen"),
                                              "slt": (165.0, "female, American, clustergen")}
_SEG = re.compile(r"([^\s:]+):([0-9.]+)")


def _run(cmd: list[str], what: str, timeout: float = 120.0, stdin: str | None = None) -> str:
    try:
        done = subprocess.run(cmd, capture_output=True, text=True, timeout=timeout, check=False, input=stdin)
    except (OSError, subprocess.TimeoutExpired) as err:
        raise EngineError(f"{what} failed to run: {err}") from None
    if done.returncode != 0:
        raise EngineError(f"{what} failed (exit {done.returncode}): {done.stderr.strip()[:200]}")
    return done.stdout


class FliteEngine:
    """CMU Flite (apt: flite): diphone and clustergen voices; `-psdur` gives segment end times."""

    name = "flite"

    def __init__(self) -> None:
        self._exe = shutil.which("flite")

    def available(self) -> bool:
        return bool(self.voices())

    @functools.cached_property
    def _listed(self) -> set[str]:
        if self._exe is None:
            return set()
        try:
            out = _run([self._exe, "-lv"], "flite -lv", timeout=20)
        except EngineError:
            return set()
        return set(out.split(":", 1)[-1].split())

    def voices(self) -> list[Voice]:
        return [Voice(self.name, v, f"flite:{v}", "radio", f"Flite {v} ({desc})")
                for v, (_, desc) in FLITE_VOICES.items() if v in self._listed]

    def synthesize(self, text: str, voice: Voice, prosody: Prosody) -> Synthesis:
        if self._exe is None:
            raise EngineError("flite is not installed: apt-get install flite")
        f0 = FLITE_VOICES[voice.name][0] * 2.0 ** (prosody.pitch_st / 12.0)
        with tempfile.TemporaryDirectory(prefix="animaface-flite-") as tmp:
            wav = Path(tmp) / "out.wav"
            out = _run([self._exe, "-voice", voice.name, "-psdur",
                        "--setf", f"duration_stretch={1.0 / prosody.rate:.4f}",
                        "--setf", f"int_f0_target_mean={f0:.1f}",
                        "--setf", f"int_f0_target_stddev={20.0 * prosody.range:.1f}",
                        "-t", text, "-o", str(wav)], f"flite ({voice.name})")
            audio, rate = sf.read(wav, dtype="float32")
        ends = [(m.group(1), float(m.group(2))) for m in _SEG.finditer(out)]
        return _from_ends(audio, int(rate), ends, voice, prosody)


def _from_ends(audio: np.ndarray, rate: int, ends: Sequence[tuple[str, float]], voice: Voice,
               prosody: Prosody) -> Synthesis:
    if audio.ndim > 1:
        audio = audio.mean(axis=1)
    x = to_16k(audio, rate)
    duration = x.size / SAMPLE_RATE
    if not ends:
        raise EngineError(f"{voice.id} reported no phones")
    mapped = [(to_arpabet(p, voice.phoneset), t) for p, t in ends]
    native, t0 = [], 0.0
    for p, t in ends:
        native.append((p, t0))
        t0 = t
    return Synthesis(x, SAMPLE_RATE, segments_from_ends(mapped, duration), voice, prosody, native)


#: Festival voices: name → (phone set, mean F0 Hz, description).
FESTIVAL_VOICES: dict[str, tuple[PhoneSet, float, str]] = {
    "kal_diphone": ("radio", 105.0, "male, American, diphones"),
    "ked_diphone": ("radio", 105.0, "male, American, diphones"),
    "rab_diphone": ("mrpa", 105.0, "male, British, diphones"),
    "cmu_us_slt_arctic_hts": ("radio", 165.0, "female, American, HTS"),
}
_FESTIVAL_ROOTS = (Path("/usr/share/festival/voices"), Path("/usr/local/share/festival/voices"))
_MARK = "ANIMAFACE-SEGMENTS"


def _scheme_string(text: str) -> str:
    return '"' + text.replace("\\", "\\\\").replace('"', '\\"') + '"'


class FestivalEngine:
    """The Festival speech synthesis system (apt: festival festvox-…): segment end times per phone."""

    name = "festival"

    def __init__(self) -> None:
        self._exe = shutil.which("festival")

    def available(self) -> bool:
        return bool(self.voices())

    def voices(self) -> list[Voice]:
        if self._exe is None:
            return []
        present = {p.name for root in _FESTIVAL_ROOTS if root.is_dir() for lang in root.iterdir()
                   if lang.is_dir() for p in lang.iterdir()}
        return [Voice(self.name, v, f"festival:{v}", ps, f"Festival {v} ({desc})")
                for v, (ps, _, desc) in FESTIVAL_VOICES.items() if v in present]

    def synthesize(self, text: str, voice: Voice, prosody: Prosody) -> Synthesis:
        if self._exe is None:
            raise EngineError("festival is not installed: apt-get install festival festvox-kallpc16k")
        f0 = FESTIVAL_VOICES[voice.name][1] * 2.0 ** (prosody.pitch_st / 12.0)
        if voice.name.endswith("_hts"):
            prosody_scm = (f'(set! hts_engine_params (append hts_engine_params (list (list "-fm" {prosody.pitch_st:.3f}) '
                           f'(list "-r" {prosody.rate:.4f}))))')
        else:
            prosody_scm = (f"(Parameter.set 'Duration_Stretch {1.0 / prosody.rate:.4f})\n"
                           f"(set! int_lr_params (append (list (list 'target_f0_mean {f0:.1f}) "
                           f"(list 'target_f0_std {15.0 * prosody.range:.1f})) int_lr_params))")
        with tempfile.TemporaryDirectory(prefix="animaface-festival-") as tmp:
            wav = Path(tmp) / "out.wav"
            script = Path(tmp) / "say.scm"
            script.write_text(
                f"(voice_{voice.name})\n{prosody_scm}\n"
                f"(set! utt (utt.synth (Utterance Text {_scheme_string(text)})))\n"
                f"(utt.save.wave utt {_scheme_string(str(wav))} 'riff)\n"
                f'(format t "{_MARK}")\n'
                "(mapcar (lambda (s) (format t \" %s:%f\" (item.name s) (item.feat s \"end\"))) "
                "(utt.relation.items utt 'Segment))\n(format t \"\\n\")\n", encoding="utf-8")
            out = _run([self._exe, "-b", str(script)], f"festival ({voice.name})")
            if not wav.exists():
                raise EngineError(f"festival ({voice.name}) wrote no audio")
            audio, rate = sf.read(wav, dtype="float32")
        if _MARK not in out:
            raise EngineError(f"festival ({voice.name}) printed no segments")
        ends = [(m.group(1), float(m.group(2))) for m in _SEG.finditer(out.split(_MARK, 1)[1])]
        return _from_ends(audio, int(rate), ends, voice, prosody)


# --------------------------------------------------------------------------------------------
# the registry

ENGINE_NAMES: tuple[str, ...] = ("espeak", "mbrola", "flite", "festival")
_FACTORIES = {"espeak": EspeakEngine, "mbrola": MbrolaEngine, "flite": FliteEngine, "festival": FestivalEngine}

#: Debian packages that bring each engine, for error messages and docs.
INSTALL_HINTS: dict[str, str] = {
    "espeak": "pip install espeakng-loader (or apt-get install espeak-ng)",
    "mbrola": "apt-get install espeak-ng mbrola mbrola-us1 mbrola-us2 mbrola-us3 mbrola-en1 (Debian contrib/non-free)",
    "flite": "apt-get install flite",
    "festival": "apt-get install festival festvox-kallpc16k festvox-kdlpc16k festvox-rablpc16k festvox-us-slt-hts",
}


class Engines:
    """The engines of this machine and their voices, looked up by voice id ("engine:name")."""

    def __init__(self, names: Sequence[str] = ENGINE_NAMES) -> None:
        bad = [n for n in names if n not in _FACTORIES]
        if bad:
            raise EngineError(f"unknown engine {bad[0]!r}; use some of {', '.join(ENGINE_NAMES)}")
        self._engines = {n: _FACTORIES[n]() for n in names}
        self._voices: dict[str, Voice] | None = None

    def available(self) -> list[str]:
        """Names of the engines that have at least one voice here."""
        return [n for n, e in self._engines.items() if e.available()]

    def voices(self) -> list[Voice]:
        if self._voices is None:
            self._voices = {v.id: v for e in self._engines.values() for v in e.voices()}
        return list(self._voices.values())

    def voice(self, voice_id: str) -> Voice:
        """The voice with this id; a clear error naming close ids or the package to install."""
        by_id = {v.id: v for v in self.voices()}
        if voice_id in by_id:
            return by_id[voice_id]
        engine = voice_id.split(":", 1)[0]
        if ":" not in voice_id:
            close = [v for v in by_id if v.split(":", 1)[1] == voice_id]
            if len(close) == 1:
                return by_id[close[0]]
            raise EngineError(f"voice {voice_id!r}: write it as ENGINE:NAME, e.g. espeak:en-us, mbrola:us1 "
                              "(list them with `animaface data voices`)")
        if engine not in self._engines:
            raise EngineError(f"voice {voice_id!r}: unknown engine {engine!r}; use one of {', '.join(ENGINE_NAMES)}")
        if not self._engines[engine].available():
            raise EngineError(f"voice {voice_id!r}: the {engine} engine is not installed here; {INSTALL_HINTS[engine]}")
        hint = difflib.get_close_matches(voice_id, list(by_id), n=1, cutoff=0.6)
        more = f" (did you mean {hint[0]!r}?)" if hint else ""
        raise EngineError(f"unknown voice {voice_id!r}{more}; list the voices with `animaface data voices`")

    def synthesize(self, text: str, voice: Voice | str, prosody: Prosody | None = None) -> Synthesis:
        """Say `text` with `voice`: 16 kHz audio and ARPAbet phones with their times."""
        v = self.voice(voice) if isinstance(voice, str) else voice
        if not text.strip():
            raise EngineError("nothing to say: the text is empty")
        return self._engines[v.engine].synthesize(text, v, prosody or Prosody())


DEFAULT_VOICES: tuple[str, ...] = ("mbrola:us1", "festival:kal_diphone", "flite:slt", "espeak:en-us")


def default_voice(engines: Engines) -> Voice:
    """The most natural voice installed: MBROLA first, espeak-ng last."""
    ids = {v.id for v in engines.voices()}
    for vid in DEFAULT_VOICES:
        if vid in ids:
            return engines.voice(vid)
    raise EngineError(f"no TTS voice is installed; {INSTALL_HINTS['espeak']}")
