"""Data benchmarks as a plain dict (for `animaface bench data`): how fast corpora and alignments are made."""

from __future__ import annotations

import tempfile
import time
from pathlib import Path

import numpy as np

from animaface.controller.data.engines import SAMPLE_RATE, Engines, Prosody

_ALIGN_VOICES = ("mbrola:us2", "mbrola:us1", "flite:slt", "festival:kal_diphone", "espeak:en-us")
_TEXT = "The quick brown fox jumps over the lazy dog, and we buy a map for papa."


def engine_speed(engines: Engines, repeats: int = 2) -> dict[str, dict[str, float]]:
    """Per engine, for its first voice: seconds of audio made per second of wall time."""
    out: dict[str, dict[str, float]] = {}
    for name in engines.available():
        voice = next(v for v in engines.voices() if v.engine == name)
        engines.synthesize(_TEXT, voice)  # warm up (library load, first process start)
        t0, audio_s = time.perf_counter(), 0.0
        for _ in range(repeats):
            audio_s += engines.synthesize(_TEXT, voice, Prosody()).duration
        wall = time.perf_counter() - t0
        out[name] = {"voice": voice.id, "x_real_time": round(audio_s / wall, 1)}  # type: ignore[dict-item]
    return out


def corpus_speed(minutes: float = 1.0, workers: int = 1, seed: int = 0) -> dict[str, float]:
    """Make a small corpus and time it: audio hours per wall hour, per worker."""
    from animaface.controller.data.corpus import SynthConfig, synthesize_corpus

    with tempfile.TemporaryDirectory(prefix="animaface-bench-") as tmp:
        t0 = time.perf_counter()
        summary = synthesize_corpus(Path(tmp) / "corpus", SynthConfig(hours=minutes / 60.0, seed=seed), workers=workers)
        wall = time.perf_counter() - t0
    hours = float(summary["hours"])  # type: ignore[arg-type]
    return {"audio_hours": round(hours, 4), "wall_s": round(wall, 2), "workers": workers,
            "audio_hours_per_wall_hour": round(hours * 3600 / wall, 1),
            "audio_hours_per_wall_hour_per_worker": round(hours * 3600 / wall / workers, 1),
            "engines": len(summary["engines"]), "voices": summary["voices"]}  # type: ignore[arg-type]


def alignment_speed(repeats: int = 3) -> dict[str, float]:
    """Align synthetic speech with its text: seconds of audio aligned per second (model load apart)."""
    from animaface.controller.data.align import AlignError, Aligner

    engines = Engines()
    t0 = time.perf_counter()
    aligner = Aligner()
    load = time.perf_counter() - t0
    ids = {v.id for v in engines.voices()}
    for vid in _ALIGN_VOICES:  # the most natural voices first: the aligner's model is of real speech
        if vid not in ids:
            continue
        syn = engines.synthesize(_TEXT, vid)
        try:
            aligner.align(syn.audio, _TEXT)
        except AlignError:
            continue
        t0 = time.perf_counter()
        for _ in range(repeats):
            aligner.align(syn.audio, _TEXT)
        wall = time.perf_counter() - t0
        return {"voice": vid, "audio_s": round(syn.duration * repeats, 2), "wall_s": round(wall, 3),  # type: ignore[dict-item]
                "x_real_time": round(syn.duration * repeats / wall, 1), "model_load_s": round(load, 3)}
    raise AlignError("no installed voice could be aligned for the benchmark")


def run_bench(minutes: float = 1.0, workers: int = 1) -> dict[str, object]:
    """All data benchmarks."""
    engines = Engines()
    return {"corpus": corpus_speed(minutes, workers), "engines": engine_speed(engines),
            "alignment": alignment_speed(), "sample_rate": SAMPLE_RATE, "numpy": np.__version__}
