"""The synthetic corpus: plan, synthesise in parallel into shards, write a manifest, resume.

Layout of a corpus directory (also used by `align` and `import`):

    corpus.json            what it is: format, settings, voices, and (once complete) totals
    manifest.jsonl         one JSON object per utterance: id, split, shard, row, engine, voice,
                           speaker, text, duration, frames, prosody, augment, phonemes [[phone, start, end]]
    shards/SPLIT-NNNNN.npz one split per shard: int16 16 kHz audio and float16 teacher tracks
                           (all 52 ARKit channels at `fps`), concatenated, with offsets
    shards/SPLIT-NNNNN.jsonl  the shard's manifest lines; its presence marks the shard done

Everything about an utterance (text, voice, rate, pitch, augmentation) is drawn when the
corpus is planned, from the seed alone, so the same seed and engines give the same corpus
whatever the number of workers, and an interrupted run picks up at the first missing shard.
"""

from __future__ import annotations

import functools
import json
import logging
import math
import os
import time
from collections import Counter, defaultdict
from collections.abc import Callable, Iterator, Sequence
from concurrent.futures import FIRST_COMPLETED, Future, ProcessPoolExecutor, wait
from dataclasses import asdict, dataclass, field
from multiprocessing import get_context
from pathlib import Path

import numpy as np

from animaface.controller.arkit import ARKIT_NAMES
from animaface.controller.data import augment
from animaface.controller.data.engines import ENGINE_NAMES, SAMPLE_RATE, EngineError, Engines, Prosody, Voice
from animaface.controller.data.phonemes import SILENCE, Segment, from_records, merge_silences, to_records
from animaface.controller.data.splits import DEFAULT_TEST_SPEAKERS, SPLITS, SplitAssigner
from animaface.controller.data.teacher import TeacherParams, teacher_track
from animaface.controller.data.text import SentenceMaker
from animaface.controller.errors import AnimafaceError
from animaface.controller.track import Track

log = logging.getLogger(__name__)

FORMAT_VERSION = 1
#: Seconds per dictionary phone at rate 1, and per punctuation pause: for planning only.
_S_PER_PHONE, _S_PER_PAUSE, _S_EDGES = 0.064, 0.25, 0.3


class CorpusError(AnimafaceError):
    """A corpus directory that cannot be read, resumed or written."""


@dataclass(frozen=True)
class SynthConfig:
    """What to synthesise. Everything here (not the worker count) decides the corpus."""

    hours: float
    seed: int = 0
    fps: float = 100.0
    shard_size: int = 25
    augment: bool = True
    engines: tuple[str, ...] = ENGINE_NAMES
    #: Share of utterances per engine (renormalised over the engines installed). MBROLA's
    #: diphones of real speakers are the closest to human speech, so they get as much as espeak.
    engine_weights: tuple[tuple[str, float], ...] = (("espeak", 0.3), ("mbrola", 0.3), ("flite", 0.2), ("festival", 0.2))
    test_speakers: tuple[str, ...] = DEFAULT_TEST_SPEAKERS
    val_every: int = 10
    rate_range: tuple[float, float] = (0.75, 1.35)
    pitch_range_st: float = 4.0
    intonation_range: tuple[float, float] = (0.6, 1.5)
    p_clean: float = 0.2
    #: 'v1': synthetic noise and rooms; 'rooms': real noise, simulated rooms, padded silences with
    #: sounds in them, and `p_nonspeech` of the utterances with no speech at all (augment.py)
    augment_profile: str = "v1"
    p_nonspeech: float = 0.08

    def __post_init__(self) -> None:
        if not (self.hours > 0 and math.isfinite(self.hours)):
            raise CorpusError(f"--hours must be a positive number of hours, not {self.hours:g}")
        if self.shard_size < 1 or self.fps <= 0:
            raise CorpusError("shard size must be at least 1 and fps positive")
        if self.augment_profile not in augment.PROFILES:
            raise CorpusError(f"--augment-profile {self.augment_profile!r}: use one of {', '.join(augment.PROFILES)}")

    def to_dict(self) -> dict[str, object]:
        d = asdict(self)
        d["engine_weights"] = dict(self.engine_weights)
        if self.augment_profile == "v1":  # corpora made before the profiles existed resume as they were
            del d["augment_profile"], d["p_nonspeech"]
        return json.loads(json.dumps(d))


@dataclass(frozen=True)
class UttSpec:
    """One planned utterance."""

    id: str
    split: str
    shard: str
    voice: str
    engine: str
    speaker: str
    text: str
    prosody: Prosody
    augment: augment.AugmentSpec | None
    planned_s: float


#: The voice of the utterances without speech (profile 'rooms'): a speaker of its own, never held out.
NONSPEECH_VOICE = "none:nonspeech"


def plan_corpus(config: SynthConfig, voices: Sequence[Voice], noise_names: Sequence[str] = ()) -> list[UttSpec]:
    """Every utterance of the corpus, decided from the seed: about `config.hours` of speech
    (`noise_names`: the training noises the 'rooms' profile draws from)."""
    by_engine: dict[str, list[Voice]] = defaultdict(list)
    for v in voices:
        if v.engine in config.engines:
            by_engine[v.engine].append(v)
    weights = {e: w for e, w in config.engine_weights if by_engine.get(e)}
    if not weights:
        raise CorpusError(f"no voices for the engines {', '.join(config.engines)}; install one "
                          "(see `animaface data voices`)")
    engines = sorted(weights)
    p = np.array([weights[e] for e in engines])
    p = p / p.sum()
    rng = np.random.default_rng([config.seed, 1])
    maker = SentenceMaker(config.seed)
    assign = SplitAssigner.create(config.test_speakers, config.val_every)
    target = config.hours * 3600.0
    planned: list[tuple[str, Voice | str, str, Prosody, augment.AugmentSpec | None, float]] = []
    total = 0.0
    rooms = config.augment and config.augment_profile == "rooms"
    extra = np.random.default_rng([config.seed, 2])  # the rooms profile's own draws: v1's stay as they were
    while total < target:
        if rooms and extra.random() < config.p_nonspeech:
            spec = augment.draw_spec_rooms(extra, noise_names, p_clean=0.0)
            est = float(extra.uniform(1.0, 4.0))
            planned.append((assign("nonspeech"), NONSPEECH_VOICE, "", Prosody(), spec, est))
            total += est
            continue
        engine = engines[int(rng.choice(len(engines), p=p))]
        voice = by_engine[engine][int(rng.integers(len(by_engine[engine])))]
        lo, hi = config.rate_range
        prosody = Prosody(rate=float(np.exp(rng.uniform(np.log(lo), np.log(hi)))),
                          pitch_st=float(rng.uniform(-config.pitch_range_st, config.pitch_range_st)),
                          range=float(rng.uniform(*config.intonation_range)))
        text, phones = maker.sentence()
        if rooms:
            spec = augment.draw_spec_rooms(extra, noise_names, config.p_clean)
        else:
            spec = augment.draw_spec(rng, config.p_clean) if config.augment else None
        pauses = sum(text.count(c) for c in ",.?!")
        est = (phones * _S_PER_PHONE + pauses * _S_PER_PAUSE) / prosody.rate + _S_EDGES
        planned.append((assign(voice.speaker), voice, text, prosody, spec, est))
        total += est
    out: list[UttSpec] = []
    counts: Counter[str] = Counter()
    for k, (split, voice, text, prosody, spec, est) in enumerate(planned):
        shard = f"{split}-{counts[split] // config.shard_size:05d}"
        counts[split] += 1
        if isinstance(voice, str):  # no speech: `est` is its duration
            out.append(UttSpec(f"u{k:07d}", split, shard, voice, "none", "nonspeech", "", prosody, spec, est))
        else:
            out.append(UttSpec(f"u{k:07d}", split, shard, voice.id, voice.engine, voice.speaker, text, prosody, spec, est))
    return out


def pad_speech(audio: np.ndarray, segments: Sequence[Segment], duration: float, lead_s: float,
               trail_s: float) -> tuple[np.ndarray, list[Segment], float]:
    """Silence before and after an utterance, its phones moved with it (the teacher rests the mouth there)."""
    lead, trail = int(round(lead_s * SAMPLE_RATE)), int(round(trail_s * SAMPLE_RATE))
    shift = lead / SAMPLE_RATE
    total = duration + shift + trail / SAMPLE_RATE
    moved = [Segment(SILENCE, 0.0, shift)] + [Segment(s.phone, s.start + shift, s.end + shift) for s in segments]
    x = np.concatenate([np.zeros(lead, np.float32), np.asarray(audio, np.float32), np.zeros(trail, np.float32)])
    return x, merge_silences(moved, total), total


# --------------------------------------------------------------------------------------------
# shards

@dataclass(frozen=True)
class Item:
    """One utterance ready to store: its manifest line, 16 kHz audio and teacher track."""

    meta: dict[str, object]
    audio: np.ndarray
    track: Track


def write_shard(path: Path, items: Sequence[Item]) -> None:
    """Store utterances in one .npz (written to a temporary name, then moved into place)."""
    if not items:
        raise CorpusError(f"{path}: a shard needs at least one utterance")
    audio = [np.round(np.clip(it.audio, -1, 1) * 32767).astype(np.int16) for it in items]
    tracks = [it.track.to_arkit52().values.astype(np.float16) for it in items]
    tmp = path.with_name(path.name + ".tmp.npz")
    np.savez(tmp,
             ids=np.array([str(it.meta["id"]) for it in items]),
             speakers=np.array([str(it.meta.get("speaker", "")) for it in items]),
             splits=np.array([str(it.meta.get("split", "")) for it in items]),
             audio=np.concatenate(audio), audio_offsets=np.cumsum([0] + [a.size for a in audio]),
             tracks=np.concatenate(tracks), track_offsets=np.cumsum([0] + [t.shape[0] for t in tracks]),
             names=np.array(ARKIT_NAMES), fps=np.array(float(items[0].meta["fps"])),
             sample_rate=np.array(SAMPLE_RATE))
    os.replace(tmp, path)


def write_lines(path: Path, records: Sequence[dict[str, object]]) -> None:
    """JSON lines, atomically."""
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text("".join(json.dumps(r, ensure_ascii=False) + "\n" for r in records), encoding="utf-8")
    os.replace(tmp, path)


@dataclass(frozen=True)
class Utterance:
    """One stored utterance: its manifest line, float32 16 kHz audio and its teacher track."""

    meta: dict[str, object]
    audio: np.ndarray
    track: Track

    @property
    def id(self) -> str:
        return str(self.meta["id"])

    @property
    def phonemes(self) -> list[Segment]:
        return from_records(self.meta.get("phonemes", []))  # type: ignore[arg-type]


_SHARD_KEYS = ("ids", "speakers", "splits", "audio", "audio_offsets", "tracks", "track_offsets", "names", "fps")


def load_shard(path: Path) -> dict[str, np.ndarray]:
    """A shard's arrays, checked."""
    try:
        with np.load(path, allow_pickle=False) as z:
            data = {k: z[k] for k in z.files}
    except (OSError, ValueError) as err:
        raise CorpusError(f"{path}: not a readable shard ({err}); delete it and run synth again to remake it") from None
    missing = [k for k in _SHARD_KEYS if k not in data]
    if missing:
        raise CorpusError(f"{path}: shard lacks {', '.join(missing)}; delete it and run synth again")
    return data


def read_shard(path: Path, manifest: dict[str, dict[str, object]] | None = None) -> list[Utterance]:
    """All utterances in a shard (metadata from `manifest` by id, when given)."""
    z = load_shard(path)
    names = tuple(str(n) for n in z["names"])
    fps = float(z["fps"])
    out: list[Utterance] = []
    for i, uid in enumerate(z["ids"]):
        a0, a1 = z["audio_offsets"][i], z["audio_offsets"][i + 1]
        t0, t1 = z["track_offsets"][i], z["track_offsets"][i + 1]
        values = np.clip(z["tracks"][t0:t1].astype(np.float32), 0.0, 1.0)
        meta = dict(manifest[str(uid)]) if manifest and str(uid) in manifest else {"id": str(uid)}
        out.append(Utterance(meta, z["audio"][a0:a1].astype(np.float32) / 32767.0, Track.from_fps(fps, names, values)))
    return out


class Corpus:
    """A corpus directory, for reading (training, evaluation, tests)."""

    def __init__(self, root: str | Path) -> None:
        self.root = Path(root)
        info = self.root / "corpus.json"
        if not info.is_file():
            raise CorpusError(f"{self.root}: no corpus.json here; make a corpus with `animaface data synth --out {self.root}`")
        try:
            self.info: dict[str, object] = json.loads(info.read_text(encoding="utf-8"))
        except (OSError, json.JSONDecodeError) as err:
            raise CorpusError(f"{info}: not readable JSON ({err})") from None
        manifest = self.root / "manifest.jsonl"
        if not manifest.is_file():
            raise CorpusError(f"{self.root}: no manifest.jsonl (the corpus is unfinished); run the same synth command again to finish it")
        self.records: list[dict[str, object]] = []
        for n, line in enumerate(manifest.read_text(encoding="utf-8").splitlines(), 1):
            if not line.strip():
                continue
            try:
                self.records.append(json.loads(line))
            except json.JSONDecodeError as err:
                raise CorpusError(f"{manifest}: line {n}: not JSON ({err.msg})") from None

    def shards(self, split: str | None = None) -> list[Path]:
        names = sorted({str(r["shard"]) for r in self.records if split is None or r["split"] == split})
        return [self.root / "shards" / f"{n}.npz" for n in names]

    def utterances(self, split: str | None = None) -> Iterator[Utterance]:
        by_id = {str(r["id"]): r for r in self.records}
        for path in self.shards(split):
            yield from read_shard(path, by_id)

    def hours(self, split: str | None = None) -> float:
        return sum(float(r["duration"]) for r in self.records if split is None or r["split"] == split) / 3600.0  # type: ignore[arg-type]


# --------------------------------------------------------------------------------------------
# making shards (in worker processes)

@functools.cache
def _worker_engines(names: tuple[str, ...]) -> Engines:
    """One engine registry per worker process (the espeak-ng library is per process anyway)."""
    return Engines(names)


@dataclass(frozen=True)
class ShardResult:
    """What one shard came to."""

    name: str
    utterances: int
    audio_s: float
    wall_s: float
    skipped: int = 0
    by_engine: dict[str, float] = field(default_factory=dict)


def utterance_meta(spec: UttSpec, segments: Sequence[Segment], duration: float, frames: int, fps: float,
                   row: int) -> dict[str, object]:
    return {"id": spec.id, "split": spec.split, "shard": spec.shard, "row": row, "engine": spec.engine,
            "voice": spec.voice, "speaker": spec.speaker, "text": spec.text, "duration": round(duration, 4),
            "frames": frames, "fps": fps, "prosody": asdict(spec.prosody),
            "augment": spec.augment.to_dict() if spec.augment else None, "phonemes": to_records(segments)}


def _nonspeech(spec: UttSpec, noise_names: Sequence[str]) -> tuple[np.ndarray, list[Segment], float]:
    """An utterance with no speech (profile 'rooms'): silence as the teacher's phone, so a resting mouth."""
    rng = np.random.default_rng([int(spec.id[1:]), 7])
    duration = round(spec.planned_s, 2)
    x = augment.nonspeech_audio(duration, SAMPLE_RATE, rng, noise_names)
    return x.astype(np.float32), [Segment(SILENCE, 0.0, duration)], duration


def make_shard(root: str, name: str, specs: Sequence[UttSpec], fps: float, engine_names: tuple[str, ...],
               noise_names: tuple[str, ...] = ()) -> ShardResult:
    """Synthesise, teach and augment one shard's utterances and store them (a worker's job)."""
    t0 = time.perf_counter()
    engines = _worker_engines(engine_names)
    params = TeacherParams(fps=fps)
    items: list[Item] = []
    skipped = 0
    by_engine: dict[str, float] = defaultdict(float)
    made: list[tuple[UttSpec, np.ndarray, list[Segment], float]] = []
    for spec in specs:
        if spec.engine == "none":
            raw, segments, duration = _nonspeech(spec, noise_names)
        else:
            try:
                syn = engines.synthesize(spec.text, spec.voice, spec.prosody)
            except EngineError as err:
                log.warning("%s (%s): skipped: %s", spec.id, spec.voice, err)
                skipped += 1
                continue
            raw, segments, duration = syn.audio, list(syn.segments), syn.duration
            if spec.augment is not None and (spec.augment.lead_s or spec.augment.trail_s):
                raw, segments, duration = pad_speech(raw, segments, duration, spec.augment.lead_s, spec.augment.trail_s)
        made.append((spec, raw, segments, duration))
    voices = [(m[0].id, m[1]) for m in made if m[0].engine != "none"]
    for spec, raw, segments, duration in made:
        track = teacher_track(segments, duration, params)
        pool = [a for uid, a in voices if uid != spec.id]  # the shard's other voices, for synthetic babble
        audio = augment.apply(raw, SAMPLE_RATE, spec.augment, babble_pool=pool)
        meta = utterance_meta(spec, segments, duration, track.n_frames, fps, len(items))
        items.append(Item(meta, audio, track))
        by_engine[spec.engine] += duration
    shard_dir = Path(root) / "shards"
    if items:
        write_shard(shard_dir / f"{name}.npz", items)
    write_lines(shard_dir / f"{name}.jsonl", [it.meta for it in items])
    return ShardResult(name, len(items), sum(by_engine.values()), time.perf_counter() - t0, skipped, dict(by_engine))


# --------------------------------------------------------------------------------------------
# the whole corpus

ProgressFn = Callable[[ShardResult, int, int], None]


def _training_noise_names(config: SynthConfig) -> tuple[str, ...]:
    """The training noises a 'rooms' corpus draws from (none for 'v1'): the bank's training half."""
    if not (config.augment and config.augment_profile == "rooms"):
        return ()
    from animaface.controller.data.noises import train_noises

    names = tuple(sorted(n.name for n in train_noises()))
    if not names:
        log.warning("no real noise is installed (scripts/setup.sh installs it): the rooms profile uses synthetic noise only")
    return names


def _header(config: SynthConfig, voices: Sequence[Voice], noise_names: Sequence[str] = ()) -> dict[str, object]:
    out: dict[str, object] = {"format": FORMAT_VERSION, "kind": "synthetic", "sample_rate": SAMPLE_RATE,
                              "fps": config.fps, "names": list(ARKIT_NAMES), "config": config.to_dict(),
                              "voices": sorted(v.id for v in voices if v.engine in config.engines)}
    if noise_names:
        out["noises"] = list(noise_names)
    return out


def _check_resume(root: Path, header: dict[str, object]) -> None:
    info_path = root / "corpus.json"
    if not info_path.exists():
        if root.exists() and any(root.iterdir()):
            raise CorpusError(f"{root}: the folder is not empty and holds no corpus; give --out a new or empty folder")
        return
    try:
        old = json.loads(info_path.read_text(encoding="utf-8"))
    except (OSError, json.JSONDecodeError) as err:
        raise CorpusError(f"{info_path}: not readable JSON ({err}); remove the folder to start again") from None
    for key in ("format", "config", "voices", "noises"):
        if old.get(key) != header.get(key):
            what = {"config": "settings", "voices": "installed voices", "noises": "installed noises"}.get(key, "format")
            raise CorpusError(f"{root}: holds a corpus made with other {what}; use the same settings to resume, "
                              "or another --out folder")


def synthesize_corpus(out: str | Path, config: SynthConfig, workers: int = 1,
                      progress: ProgressFn | None = None, engines: Engines | None = None) -> dict[str, object]:
    """Make (or finish) the corpus in `out`; returns its summary (also stored in corpus.json)."""
    root = Path(out)
    reg = engines or Engines(config.engines)
    voices = reg.voices()
    noise_names = _training_noise_names(config)
    specs = plan_corpus(config, voices, noise_names)
    header = _header(config, voices, noise_names)
    _check_resume(root, header)
    (root / "shards").mkdir(parents=True, exist_ok=True)
    (root / "corpus.json").write_text(json.dumps({**header, "complete": False}, indent=1), encoding="utf-8")
    by_shard: dict[str, list[UttSpec]] = defaultdict(list)
    for s in specs:
        by_shard[s.shard].append(s)
    todo = [n for n in by_shard if not (root / "shards" / f"{n}.jsonl").exists()]
    total, done = len(by_shard), len(by_shard) - len(todo)
    log.info("%s: %d utterances in %d shards, %d to make", root, len(specs), total, len(todo))
    names = tuple(config.engines)
    if workers <= 1 or len(todo) <= 1:
        for n in todo:
            res = make_shard(str(root), n, by_shard[n], config.fps, names, noise_names)
            done += 1
            if progress:
                progress(res, done, total)
    else:
        pool = ProcessPoolExecutor(max_workers=workers, mp_context=get_context("spawn"))
        try:
            pending: set[Future[ShardResult]] = {pool.submit(make_shard, str(root), n, by_shard[n], config.fps, names,
                                                             noise_names) for n in todo}
            while pending:
                finished, pending = wait(pending, return_when=FIRST_COMPLETED)
                for f in finished:
                    res = f.result()
                    done += 1
                    if progress:
                        progress(res, done, total)
        finally:
            pool.shutdown(wait=True, cancel_futures=True)
    return finish_corpus(root, header, list(by_shard))


def finish_corpus(root: Path, header: dict[str, object], shard_names: Sequence[str]) -> dict[str, object]:
    """Join the shards' manifests into manifest.jsonl and record the totals in corpus.json."""
    records: list[dict[str, object]] = []
    for n in shard_names:
        part = root / "shards" / f"{n}.jsonl"
        records += [json.loads(line) for line in part.read_text(encoding="utf-8").splitlines() if line.strip()]
    write_lines(root / "manifest.jsonl", records)
    summary = summarize(records)
    (root / "corpus.json").write_text(json.dumps({**header, "complete": True, "summary": summary}, indent=1),
                                      encoding="utf-8")
    return summary


def summarize(records: Sequence[dict[str, object]]) -> dict[str, object]:
    """Hours and counts per split and engine, and the speakers in each split."""
    hours: dict[str, float] = defaultdict(float)
    by_engine: dict[str, float] = defaultdict(float)
    utts: Counter[str] = Counter()
    speakers: dict[str, set[str]] = defaultdict(set)
    voices: set[str] = set()
    for r in records:
        d = float(r["duration"]) / 3600.0  # type: ignore[arg-type]
        split = str(r["split"])
        hours[split] += d
        by_engine[str(r.get("engine", "?"))] += d
        utts[split] += 1
        speakers[split].add(str(r.get("speaker", "?")))
        voices.add(str(r.get("voice", "?")))
    return {"hours": round(sum(hours.values()), 4), "utterances": sum(utts.values()),
            "hours_by_split": {s: round(hours[s], 4) for s in SPLITS if s in hours},
            "utterances_by_split": {s: utts[s] for s in SPLITS if s in utts},
            "hours_by_engine": {e: round(h, 4) for e, h in sorted(by_engine.items())},
            "engines": sorted(by_engine), "voices": len(voices),
            "speakers_by_split": {s: sorted(speakers[s]) for s in SPLITS if s in speakers}}
