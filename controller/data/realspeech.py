"""The real human recordings reachable on a machine like ours, with their transcripts.

The model is trained on synthetic voices; these are for measuring it on people, and none of them
ever trains. Model hubs and speech corpora are out of reach here, so the list is what ships in
packages (scripts/setup.sh installs them):

- CMU ARCTIC a0007 (speaker bdl, male, US), in animaface itself, from pysptk's example;
- Debian's `codec2-examples` (LGPL-2.1): four Harvard sentences read at 16 kHz, and two 8 kHz
  clips (telephone band, a harder case). Their transcripts are the sentences they read
  (checked against pocketsphinx's free recognition of each);
- Debian's `asterisk-core-sounds-en-g722` (CC-BY-SA 3.0): the voice prompts Allison Smith (female,
  US) recorded for Asterisk, 16 kHz G.722, with their transcripts from
  `asterisk-core-sounds-en` (core-sounds-en.txt). Kept: the 261 prompts of three words or more,
  up to 20 s, whose transcript has no tones, symbols or numbers past one digit (a lone digit, *
  and # are spelt out as spoken: "one", "star", "pound").

`animaface data real --out DIR` writes those present into DIR as NAME.wav (16 kHz mono, with
`PAD_S` of silence before and after, where the noise of a condition shows whether the mouth
rests) + NAME.txt, and `speakers.tsv` (NAME, speaker) that `animaface data align` reads.
"""

from __future__ import annotations

import gzip
import logging
import os
import re
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import soundfile as sf

from animaface.controller.audio import SAMPLE_RATE, load_audio
from animaface.controller.samples import ARCTIC_A0007_TEXT, arctic_a0007

log = logging.getLogger(__name__)

CODEC2 = Path("/usr/share/codec2")
ASTERISK_EN = Path("/usr/share/asterisk/sounds/en_US_f_Allison")
ASTERISK_EN_TEXT = Path("/usr/share/doc/asterisk-core-sounds-en/core-sounds-en.txt.gz")
#: Silence written before and after each recording (s).
PAD_S = 0.5
_MAX_PROMPT_S = 20.0
_DIGITS = ("zero", "one", "two", "three", "four", "five", "six", "seven", "eight", "nine")


@dataclass(frozen=True)
class Recording:
    name: str
    path: Path
    transcript: str
    source: str
    speaker: str = ""


def _codec2(root: Path) -> tuple[Recording, ...]:
    return (
        Recording("harvard_list1", root / "raw" / "speech_orig_16k.wav",
                  "The birch canoe slid on the smooth planks. Glue the sheet to the dark blue background. "
                  "It's easy to tell the depth of a well. Four hours of steady work faced us.",
                  "codec2-examples, 16 kHz", "codec2:harvard"),
        Recording("hts1a", root / "wav" / "hts1a.wav", "The navy attacked the big task force.",
                  "codec2-examples, 8 kHz", "codec2:hts1a"),
        Recording("cross", root / "wav" / "cross.wav", "They took the crosstown bus.", "codec2-examples, 8 kHz",
                  "codec2:cross"),
    )


def spoken_prompt(text: str) -> str | None:
    """An Asterisk transcript as said, or None when it is not plain speech (tones, symbols, numbers)."""
    if "[" in text or re.search(r"\d\d|\d\.\d|[$%@&=]|\d[a-zA-Z]", text):
        return None
    text = re.sub(r"\d", lambda m: f" {_DIGITS[int(m.group())]} ", text)
    text = text.replace("*", " star ").replace("#", " pound ")
    return re.sub(r"\s+", " ", text).strip()


def asterisk_prompts(root: Path = ASTERISK_EN, text_file: Path = ASTERISK_EN_TEXT) -> tuple[Recording, ...]:
    """Allison's prompts of three words or more (module docstring), those whose audio is installed."""
    if not text_file.is_file() or not root.is_dir():
        return ()
    out = []
    for line in gzip.open(text_file, "rt", encoding="utf-8", errors="replace").read().splitlines():
        if line.startswith(";") or ": " not in line:
            continue
        name, raw = line.split(": ", 1)
        path = root / f"{name}.g722"
        said = spoken_prompt(raw)
        if said is None or len(said.split()) < 3 or name.startswith("silence/") or not path.is_file():
            continue
        if path.stat().st_size / 8000.0 > _MAX_PROMPT_S:  # G.722: 64 kbit/s
            continue
        out.append(Recording("allison_" + name.replace("/", "_"), path, said, "asterisk-core-sounds-en-g722, 16 kHz",
                             "asterisk:allison"))
    return tuple(out)


def recordings(codec2_root: Path = CODEC2, asterisk_root: Path = ASTERISK_EN,
               asterisk_text: Path = ASTERISK_EN_TEXT) -> tuple[Recording, ...]:
    """Every known real recording: the codec2 ones whether installed or not, Allison's prompts if installed."""
    return (Recording("arctic_a0007", arctic_a0007(), ARCTIC_A0007_TEXT, "CMU ARCTIC (bdl), shipped", "arctic:bdl"),
            *_codec2(codec2_root), *asterisk_prompts(asterisk_root, asterisk_text))


def gather(out: str | Path, codec2_root: Path = CODEC2, asterisk_root: Path = ASTERISK_EN,
           asterisk_text: Path = ASTERISK_EN_TEXT, pad_s: float = PAD_S) -> list[Recording]:
    """Write each present recording to `out` as NAME.wav (16 kHz mono, `pad_s` of silence each side)
    + NAME.txt, and speakers.tsv; return those written."""
    dst = Path(out)
    dst.mkdir(parents=True, exist_ok=True)
    pad = np.zeros(int(round(pad_s * SAMPLE_RATE)), np.float32)
    present = []
    for rec in recordings(codec2_root, asterisk_root, asterisk_text):
        if rec.path.is_file():
            present.append(rec)
        else:
            log.warning("%s: %s is not installed (apt install codec2-examples); skipped", rec.name, rec.path)

    def write(rec: Recording) -> Recording:
        sf.write(dst / f"{rec.name}.wav", np.concatenate([pad, load_audio(rec.path), pad]), SAMPLE_RATE, subtype="PCM_16")
        (dst / f"{rec.name}.txt").write_text(rec.transcript + "\n", encoding="utf-8")
        return rec

    # Each G.722 prompt is one ffmpeg decode (about 50 ms, mostly start-up): run them side by side.
    with ThreadPoolExecutor(max_workers=os.cpu_count() or 2) as pool:
        written = list(pool.map(write, present))
    if not any(r.speaker == "asterisk:allison" for r in written):
        log.warning("Allison's prompts are not installed (apt install asterisk-core-sounds-en "
                    "asterisk-core-sounds-en-g722): %d recordings only", len(written))
    (dst / "speakers.tsv").write_text("".join(f"{r.name}\t{r.speaker}\n" for r in written), encoding="utf-8")
    return written
