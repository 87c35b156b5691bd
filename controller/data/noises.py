"""Real recorded noise from Debian packages, split once into what trains and what evaluates.

A robot head's microphone hears the room: wind and traffic, people talking, machines, music.
No noise corpus is reachable here, so the bank is what packages ship (scripts/setup.sh installs
them), all real recordings:

- OpenSFX (`openttd-opensfx`, CC-BY 3.0 / CC0): 70 field recordings from freesound.org (wind,
  machinery, traffic, crowds, animals, tools), in one `.cat` archive of WAV files;
- asterisk's music on hold (`asterisk-moh-opsound-g722`, CC-BY-SA): five pieces of music;
- asterisk's voice prompts in other languages, summed into babble: for evaluation three
  wideband talkers (`asterisk-core-sounds-{fr,it,ru}-g722`: June, Carlo, the Russian voice),
  for training three others (`asterisk-prompt-fr-armelle`, `asterisk-prompt-es-co`,
  `asterisk-prompt-it-menardi-gsm`, telephone band);
- freedesktop's event sounds (`sound-theme-freedesktop`): clicks, bells, shutters.

`EVAL_NOISES` (ambient, babble, machine, music) never train: `train_noises()` leaves them out
together with every other clip cut from the same original recording (OpenSFX's "Heavy wind" is
its "Wind" again), and the babble talkers of the two sets are different people. Sources not
installed are skipped with a log line.
"""

from __future__ import annotations

import functools
import io
import logging
import re
import struct
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import soundfile as sf

from animaface.controller.audio import SAMPLE_RATE, AudioError, load_audio, to_mono_16k
from animaface.controller.errors import AnimafaceError

log = logging.getLogger(__name__)

OPENSFX = Path("/usr/share/games/openttd/baseset/opensfx/opensfx.cat")
ASTERISK = Path("/usr/share/asterisk")
FREEDESKTOP = Path("/usr/share/sounds/freedesktop/stereo")

#: Babble talkers: asterisk prompt folders, one person each. Evaluation and training never share one.
EVAL_BABBLE_TALKERS: tuple[str, ...] = ("sounds/fr_CA_f_June", "sounds/it_IT_m_Carlo", "sounds/ru_RU_f_IvrvoiceRU")
TRAIN_BABBLE_TALKERS: tuple[str, ...] = ("sounds/fr", "sounds/es", "sounds/it_IT_f_Menardi")
#: Streams summed into babble (two per talker, each its own sequence of prompts).
BABBLE_STREAMS = 6

#: OpenSFX clips kept for evaluation, by slug, with every clip cut from the same original.
EVAL_OPENSFX = {"wind": "ambient", "mining-machinery": "machine"}
_SAME_ORIGINAL = {"wind": ("heavy-wind",), "mining-machinery": ()}
#: Music kept for evaluation (asterisk music on hold).
EVAL_MUSIC = "macroform-cold_day"
#: freedesktop sounds that are speech (a voice naming loudspeakers): not noise.
_SPOKEN = re.compile(r"^audio-channel-")


class NoiseError(AnimafaceError):
    """A noise that is not installed or cannot be read."""


@dataclass(frozen=True)
class Noise:
    """One real noise recording: `name` is `KIND:SLUG`, `split` is 'eval' or 'train'."""

    name: str
    kind: str
    split: str
    source: str

    def audio(self) -> np.ndarray:
        """The recording as 16 kHz mono float32 (cached per process)."""
        return _load(self.name, self.source)


def _slug(title: str) -> str:
    return re.sub(r"[^a-z0-9]+", "-", title.lower()).strip("-")


def opensfx_entries(path: Path = OPENSFX) -> list[tuple[str, str, bytes]]:
    """(slug, title, WAV bytes) of each clip in an OpenSFX `.cat` archive.

    The archive starts with a table of (offset, size) little-endian pairs, the first offset
    (with its top bit set) giving the table's length; each entry is a length-prefixed title,
    then a WAV file."""
    try:
        blob = path.read_bytes()
    except OSError as err:
        raise NoiseError(f"{path}: cannot read the OpenSFX archive ({err}); apt install openttd-opensfx") from None
    if len(blob) < 8:
        raise NoiseError(f"{path}: not an OpenSFX archive (too short)")
    count = (struct.unpack_from("<I", blob, 0)[0] & 0x7FFFFFFF) // 8
    out = []
    for i in range(count):
        off, size = struct.unpack_from("<II", blob, 8 * i)
        off &= 0x7FFFFFFF
        n = blob[off]
        title_raw = blob[off + 1:off + 1 + n].rstrip(b"\0").decode("latin-1")
        m = re.match(r'\s*"([^"]+)"', title_raw)
        title = m.group(1) if m else title_raw
        data = blob[off + 1 + n:off + size]
        if data[:4] == b"RIFF" and size > 1000:  # two entries are empty placeholders
            out.append((_slug(title), title, data))
    return out


def _decode_wav_bytes(data: bytes) -> np.ndarray:
    x, rate = sf.read(io.BytesIO(data), dtype="float32", always_2d=True)
    return to_mono_16k(x, rate)


@functools.lru_cache(maxsize=64)
def _load(name: str, source: str) -> np.ndarray:
    kind, _, slug = name.partition(":")
    if source.startswith("opensfx:"):
        for s, _, data in opensfx_entries(Path(source[len("opensfx:"):])):
            if s == slug:
                return _decode_wav_bytes(data)
        raise NoiseError(f"{name}: no clip {slug!r} in {source}")
    if source.startswith("babble:"):
        folders = [ASTERISK / f for f in source[len("babble:"):].split(",")]
        return make_babble(folders, seed=0 if slug == "eval" else 1, seconds=40.0 if slug == "eval" else 120.0)
    try:
        return load_audio(source)
    except AudioError as err:
        raise NoiseError(f"{name}: {err}") from None


def _read_prompt(path: Path) -> np.ndarray:
    """A voice prompt at 16 kHz (header-less GSM, G.722, WAV: `load_audio` reads them all)."""
    return load_audio(path).astype(np.float64)


def _prompt_files(folder: Path) -> list[Path]:
    return sorted(p for p in folder.glob("*") if p.suffix in (".g722", ".gsm", ".wav") and p.is_file())


def make_babble(folders: Sequence[Path], seed: int, seconds: float = 40.0,
                streams: int = BABBLE_STREAMS) -> np.ndarray:
    """Several talkers at once: `streams` sequences of random prompts (round-robin over the
    talkers' folders), each brought to the same speech level, summed."""
    rng = np.random.default_rng(seed)
    n = int(seconds * SAMPLE_RATE)
    out = np.zeros(n)
    files = [_prompt_files(f) for f in folders]
    if not any(files):
        raise NoiseError(f"no voice prompts in {', '.join(map(str, folders))}; apt install the asterisk prompt packages")
    for k in range(streams):
        pool = files[k % len(files)] or next(f for f in files if f)
        stream: list[np.ndarray] = [np.zeros(int(rng.uniform(0, 1.0) * SAMPLE_RATE))]
        total = stream[0].size
        while total < n:
            x = _read_prompt(pool[int(rng.integers(len(pool)))])
            x = x / (active_rms(x) + 1e-9)
            gap = np.zeros(int(rng.uniform(0.05, 0.4) * SAMPLE_RATE))
            stream += [x, gap]
            total += x.size + gap.size
        out += np.concatenate(stream)[:n]
    return (0.1 * out / (active_rms(out) + 1e-9)).astype(np.float32)


def active_rms(x: np.ndarray, hop: int = 320) -> float:
    """RMS over the louder half of 20 ms frames: the level of the sound, not of its pauses."""
    n = x.size // hop
    if n == 0:
        return float(np.sqrt(np.mean(np.square(x))) if x.size else 0.0)
    frames = np.sqrt(np.mean(np.square(x[: n * hop].reshape(n, hop)), axis=1))
    return float(np.mean(np.sort(frames)[n // 2:]))


_OPENSFX_KIND = {
    "wind": "ambient", "heavy-wind": "ambient", "sheep": "ambient", "applause": "crowd", "oooh-sound": "crowd",
    "mining-machinery": "machine", "sawmill": "machine", "jackhammer": "machine", "electric-sparking": "machine",
    "steam-of-steam-engine": "machine", "helicopter": "machine", "lumber-mill-chainsaw": "machine",
}


def _opensfx_kind(slug: str) -> str:
    if slug in _OPENSFX_KIND:
        return _OPENSFX_KIND[slug]
    if any(w in slug for w in ("bus", "truck", "car", "train", "plane", "jet", "ship", "ferry", "level-crossing",
                               "propeller", "maglev", "monorail", "steam-engine", "diesel")):
        return "traffic"
    if any(w in slug for w in ("bird", "cow", "horse", "lion", "monkeys", "tree")):
        return "nature"
    return "events"


def all_noises() -> list[Noise]:
    """Every noise of the bank whose package is installed, evaluation and training alike."""
    return list(_bank())


@functools.lru_cache(maxsize=1)
def _bank() -> tuple[Noise, ...]:
    out: list[Noise] = []
    if OPENSFX.is_file():
        excluded = {s for v in _SAME_ORIGINAL.values() for s in v}
        for slug, _, _ in opensfx_entries():
            if slug in EVAL_OPENSFX:
                out.append(Noise(f"{EVAL_OPENSFX[slug]}:{slug}", EVAL_OPENSFX[slug], "eval", f"opensfx:{OPENSFX}"))
            elif slug not in excluded:
                kind = _opensfx_kind(slug)
                out.append(Noise(f"{kind}:{slug}", kind, "train", f"opensfx:{OPENSFX}"))
    else:
        log.warning("%s is not installed (apt install openttd-opensfx): no ambient, machine or traffic noise", OPENSFX)
    moh = ASTERISK / "moh"
    for p in sorted(moh.glob("*.g722")) if moh.is_dir() else []:
        out.append(Noise(f"music:{p.stem}", "music", "eval" if p.stem == EVAL_MUSIC else "train", str(p)))
    for split, talkers in (("eval", EVAL_BABBLE_TALKERS), ("train", TRAIN_BABBLE_TALKERS)):
        present = [t for t in talkers if (ASTERISK / t).is_dir()]
        if present:
            out.append(Noise(f"babble:{split}", "babble", split, "babble:" + ",".join(present)))
    if FREEDESKTOP.is_dir():
        for p in sorted(FREEDESKTOP.glob("*.oga")):
            if not _SPOKEN.match(p.stem):
                out.append(Noise(f"events:{p.stem}", "events", "train", str(p)))
    return tuple(out)


def eval_noises() -> dict[str, Noise]:
    """The evaluation's noises by kind: ambient, babble, machine, music (those installed)."""
    return {n.kind: n for n in all_noises() if n.split == "eval"}


def train_noises() -> list[Noise]:
    """The noises training may use: none of the evaluation's, nor any cut from the same recording."""
    return [n for n in all_noises() if n.split == "train"]


def noise_by_name(name: str) -> Noise:
    """A bank noise by its `KIND:SLUG` name; a one-line error naming the fix when it is not installed."""
    for n in _bank():
        if n.name == name:
            return n
    raise NoiseError(f"noise {name!r} is not installed here; `animaface data noises` lists the bank "
                     "(scripts/setup.sh installs its packages)")


def noise_segment(noise: np.ndarray, n: int, rng: np.random.Generator) -> np.ndarray:
    """`n` samples of a recording from a random point, looped with 50 ms cross-fades when shorter."""
    x = np.asarray(noise, np.float64)
    if x.size == 0:
        raise NoiseError("empty noise recording")
    fade = min(int(0.05 * SAMPLE_RATE), x.size // 4)
    if x.size < n + 1:
        ramp = np.linspace(0.0, 1.0, fade) if fade else np.zeros(0)
        parts = [x]
        total = x.size
        while total < n + x.size:
            y = x.copy()
            if fade:
                parts[-1] = parts[-1].copy()
                parts[-1][-fade:] = parts[-1][-fade:] * (1 - ramp) + y[:fade] * ramp
                y = y[fade:]
            parts.append(y)
            total += y.size
        x = np.concatenate(parts)
    start = int(rng.integers(0, x.size - n + 1))
    return x[start:start + n]


def mix_at_snr(speech: np.ndarray, noise: np.ndarray, snr_db: float) -> np.ndarray:
    """speech + noise scaled so that the speech's active level is `snr_db` above the noise's RMS."""
    s = np.asarray(speech, np.float64)
    v = np.asarray(noise, np.float64)[: s.size]
    scale = active_rms(s) / (float(np.sqrt(np.mean(v**2))) + 1e-12) / 10 ** (snr_db / 20)
    return s + v * scale
