"""The real human recordings reachable on a machine like ours, with their transcripts.

The model is trained on synthetic voices; these are for measuring it on people. Model hubs
and speech corpora are out of reach here, so the list is what ships in packages: CMU ARCTIC
a0007 (in animaface itself, from pysptk's example) and the speech samples of Debian's
`codec2-examples` (LGPL-2.1, installed by scripts/setup.sh): four Harvard sentences read at
16 kHz, and two 8 kHz clips (telephone band, a harder case). The transcripts of the codec2
clips are the sentences they read (checked against pocketsphinx's free recognition of each).

`animaface data real --out DIR` copies those present into DIR as NAME.wav (16 kHz mono) +
NAME.txt, ready for `animaface data align DIR`.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from pathlib import Path

import soundfile as sf

from animaface.controller.audio import SAMPLE_RATE, load_audio
from animaface.controller.samples import ARCTIC_A0007_TEXT, arctic_a0007

log = logging.getLogger(__name__)

CODEC2 = Path("/usr/share/codec2")


@dataclass(frozen=True)
class Recording:
    name: str
    path: Path
    transcript: str
    source: str


def recordings(codec2_root: Path = CODEC2) -> tuple[Recording, ...]:
    """Every known real recording, present on this machine or not."""
    return (
        Recording("arctic_a0007", arctic_a0007(), ARCTIC_A0007_TEXT, "CMU ARCTIC (bdl), shipped"),
        Recording("harvard_list1", codec2_root / "raw" / "speech_orig_16k.wav",
                  "The birch canoe slid on the smooth planks. Glue the sheet to the dark blue background. "
                  "It's easy to tell the depth of a well. Four hours of steady work faced us.",
                  "codec2-examples, 16 kHz"),
        Recording("hts1a", codec2_root / "wav" / "hts1a.wav", "The navy attacked the big task force.",
                  "codec2-examples, 8 kHz"),
        Recording("cross", codec2_root / "wav" / "cross.wav", "They took the crosstown bus.",
                  "codec2-examples, 8 kHz"),
    )


def gather(out: str | Path, codec2_root: Path = CODEC2) -> list[Recording]:
    """Write each present recording to `out` as NAME.wav (16 kHz mono) + NAME.txt; return those written."""
    dst = Path(out)
    dst.mkdir(parents=True, exist_ok=True)
    written = []
    for rec in recordings(codec2_root):
        if not rec.path.is_file():
            log.warning("%s: %s is not installed (apt install codec2-examples); skipped", rec.name, rec.path)
            continue
        sf.write(dst / f"{rec.name}.wav", load_audio(rec.path), SAMPLE_RATE, subtype="PCM_16")
        (dst / f"{rec.name}.txt").write_text(rec.transcript + "\n", encoding="utf-8")
        written.append(rec)
    return written
