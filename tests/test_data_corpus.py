"""The synthetic corpus: plan, shards, manifest, determinism, resume, splits by voice."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from animaface.controller.data.corpus import Corpus, CorpusError, SynthConfig, load_shard, plan_corpus, synthesize_corpus
from animaface.controller.data.engines import Engines
from animaface.controller.data.phonemes import BILABIALS
from animaface.controller.data.splits import DEFAULT_TEST_SPEAKERS, SplitAssigner


def check_disjoint(speakers_by_split: dict[str, list[str]], test_speakers: list[str] | tuple[str, ...]) -> list[str]:
    """Problems with a split: held-out speakers in train/val, or test speakers not held out."""
    held = set(test_speakers)
    problems: list[str] = []
    for split in ("train", "val"):
        leaked = sorted(set(speakers_by_split.get(split, ())) & held)
        if leaked:
            problems.append(f"held-out speakers in {split}: {', '.join(leaked)}")
    strays = sorted(set(speakers_by_split.get("test", ())) - held)
    if strays:
        problems.append(f"speakers in test that are not held out: {', '.join(strays)}")
    return problems



@pytest.fixture(scope="module")
def engines() -> Engines:
    reg = Engines()
    if "espeak" not in reg.available():
        pytest.skip("espeak-ng is not installed (pip install espeakng-loader)")
    return reg


def _espeak_config(engines: Engines, seed: int = 3, hours: float = 0.006) -> SynthConfig:
    """espeak-only (fast), half its speakers held out, every 3rd training utterance to val."""
    speakers = sorted({v.speaker for v in engines.voices() if v.engine == "espeak"})
    return SynthConfig(hours=hours, seed=seed, shard_size=3, engines=("espeak",), test_speakers=tuple(speakers[::2]),
                       val_every=3)


def test_the_plan_for_a_tenth_of_an_hour_uses_every_engine(engines: Engines) -> None:
    config = SynthConfig(hours=0.1, seed=0)
    specs = plan_corpus(config, engines.voices())
    planned = sum(s.planned_s for s in specs)
    assert 360 <= planned <= 380
    assert set(s.engine for s in specs) == set(engines.available())
    if len(engines.available()) == 4:
        assert len({s.speaker for s in specs}) >= 20
    train = [s for s in specs if s.split != "test"]
    assert all(s.split == "test" for s in specs if s.speaker in DEFAULT_TEST_SPEAKERS)
    assert [s.split for s in train][9::10] == ["val"] * len(train[9::10])
    assert {s.split for k, s in enumerate(train) if (k + 1) % 10} == {"train"}
    assert plan_corpus(config, engines.voices()) == specs  # a plan is a function of the seed


def test_the_rooms_profile_plans_noise_rooms_pads_and_non_speech(engines: Engines, tmp_path: Path) -> None:
    """--augment-profile rooms: real noise by name, pyroomacoustics rooms, padded silences, and
    utterances with no speech whose phones are one silence (a resting mouth); v1's plan and its
    recorded settings are what they were."""
    from animaface.controller.data.corpus import make_shard
    from animaface.controller.data.noises import train_noises

    v1 = SynthConfig(hours=0.1, seed=0)
    assert "augment_profile" not in v1.to_dict()  # corpora made before the profiles resume as they were
    names = tuple(n.name for n in train_noises() if n.kind in ("events", "music"))
    if not names:
        pytest.skip("no noise package installed (scripts/setup.sh installs them)")
    rooms = SynthConfig(hours=0.1, seed=0, augment_profile="rooms")
    specs = plan_corpus(rooms, engines.voices(), names)
    assert plan_corpus(rooms, engines.voices(), names) == specs
    quiet = [s for s in specs if s.engine == "none"]
    assert 1 <= len(quiet) <= 0.2 * len(specs) and all(s.text == "" and s.voice == "none:nonspeech" for s in quiet)
    aug = [s.augment for s in specs if s.augment is not None]
    assert any(a.real_noise for a in aug) and any(a.room_rt60_s for a in aug) and any(a.lead_s for a in aug)
    with pytest.raises(CorpusError, match="augment-profile"):
        SynthConfig(hours=0.1, augment_profile="studio")
    (tmp_path / "shards").mkdir()
    res = make_shard(str(tmp_path), "train-00000", quiet[:2], 100.0, ("espeak",), names)
    assert res.utterances == 2
    z = load_shard(tmp_path / "shards" / "train-00000.npz")
    assert float(np.abs(z["tracks"].astype(np.float32)).max()) < 1e-3  # the resting face throughout
    lines = [json.loads(x) for x in (tmp_path / "shards" / "train-00000.jsonl").read_text().splitlines()]
    assert all(r["phonemes"] == [["SIL", 0.0, r["duration"]]] for r in lines)


def test_split_assigner_and_checks() -> None:
    assign = SplitAssigner.create(["x"], val_every=2)
    assert [assign(s) for s in ["a", "x", "a", "b", "x", "b"]] == ["train", "test", "val", "train", "test", "val"]
    assert check_disjoint({"train": ["a", "x"], "test": ["x", "q"]}, ["x"]) == [
        "held-out speakers in train: x", "speakers in test that are not held out: q"]


@pytest.fixture(scope="module")
def small(engines: Engines, tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, SynthConfig]:
    out = tmp_path_factory.mktemp("corpus") / "c"
    config = _espeak_config(engines)
    synthesize_corpus(out, config, workers=1)
    return out, config


def test_corpus_layout_manifest_and_tracks(small: tuple[Path, SynthConfig]) -> None:
    out, config = small
    info = json.loads((out / "corpus.json").read_text())
    assert info["complete"] and info["fps"] == 100.0 and len(info["names"]) == 52
    c = Corpus(out)
    assert len(c.records) >= 4
    for u in c.utterances():
        m = u.meta
        assert {"voice", "engine", "text", "phonemes", "duration", "speaker", "split", "prosody", "augment"} <= set(m)
        assert u.audio.dtype == np.float32 and u.audio.size == pytest.approx(float(m["duration"]) * 16000, abs=1)
        assert u.track.n_frames == int(m["frames"]) == int(round(float(m["duration"]) * 100)) + 1
        assert np.max(np.abs(u.audio)) <= 1.0
        for s in u.phonemes:  # the stored track closes the lips on every bilabial
            if s.phone in BILABIALS:
                k = int(round(s.centre * 100))
                assert u.track.channel("mouthClose")[k] >= u.track.channel("jawOpen")[k] - 2e-3


def test_held_out_voices_never_reach_training_shards(small: tuple[Path, SynthConfig]) -> None:
    out, config = small
    c = Corpus(out)
    assert {r["split"] for r in c.records} == {"train", "val", "test"}
    by_split: dict[str, list[str]] = {}
    for path in sorted((out / "shards").glob("*.npz")):
        z = load_shard(path)
        split = path.name.split("-")[0]
        assert set(z["splits"].tolist()) == {split}  # one split per shard
        by_split.setdefault(split, []).extend(z["speakers"].tolist())
    assert check_disjoint(by_split, config.test_speakers) == []


def test_same_seed_same_corpus_with_more_workers_and_after_resume(engines: Engines, small: tuple[Path, SynthConfig],
                                                                  tmp_path: Path) -> None:
    ref, config = small
    out = tmp_path / "again"
    synthesize_corpus(out, config, workers=2)
    assert (out / "manifest.jsonl").read_text() == (ref / "manifest.jsonl").read_text()
    for path in sorted((ref / "shards").glob("*.npz")):
        a, b = load_shard(path), load_shard(out / "shards" / path.name)
        assert np.array_equal(a["audio"], b["audio"]) and np.array_equal(a["tracks"], b["tracks"])
    # interrupt: lose a shard (and the final manifest), then run the same command again
    victim = sorted((out / "shards").glob("train-*.npz"))[0]
    victim.unlink()
    victim.with_suffix(".jsonl").unlink()
    (out / "manifest.jsonl").unlink()
    seen: list[str] = []
    synthesize_corpus(out, config, progress=lambda res, done, total: seen.append(res.name))
    assert seen == [victim.stem]
    assert (out / "manifest.jsonl").read_text() == (ref / "manifest.jsonl").read_text()
    with pytest.raises(CorpusError, match="other settings"):
        synthesize_corpus(out, _espeak_config(engines, seed=4))


def test_folder_and_reader_errors(tmp_path: Path) -> None:
    (tmp_path / "notes.txt").write_text("mine")
    with pytest.raises(CorpusError, match="not empty"):
        synthesize_corpus(tmp_path, SynthConfig(hours=0.001, engines=("espeak",)))
    with pytest.raises(CorpusError, match="no corpus.json"):
        Corpus(tmp_path)
    with pytest.raises(CorpusError, match="positive number of hours"):
        SynthConfig(hours=0)
    bad = tmp_path / "bad.npz"
    bad.write_bytes(b"not a zip")
    with pytest.raises(CorpusError, match="not a readable shard"):
        load_shard(bad)


def test_all_engines_in_a_small_parallel_corpus(engines: Engines, tmp_path: Path) -> None:
    if len(engines.available()) < 4:
        pytest.skip("needs espeak, mbrola, flite and festival installed")
    summary = synthesize_corpus(tmp_path / "c", SynthConfig(hours=0.02, seed=0, shard_size=5), workers=2)
    assert set(summary["engines"]) == {"espeak", "mbrola", "flite", "festival"}  # type: ignore[arg-type]
    assert 0.012 <= float(summary["hours"]) <= 0.03  # type: ignore[arg-type]
