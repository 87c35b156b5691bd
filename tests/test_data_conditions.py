"""Real listening conditions: the noise bank and its split, mixing at an SNR, rooms that keep the
timing, the rooms augmentation profile, and Allison's prompts as evaluation recordings."""

from __future__ import annotations

import gzip
import io
import struct
from pathlib import Path

import numpy as np
import pytest
import soundfile as sf

from animaface.controller.data import augment, noises
from animaface.controller.data.conditions import (Condition, apply_condition, condition_by_name, measured_rt60,
                                                  real_conditions, reverberate, training_rir)
from animaface.controller.data.corpus import pad_speech
from animaface.controller.data.phonemes import SILENCE, Segment
from animaface.controller.data.realspeech import asterisk_prompts, spoken_prompt
from animaface.controller.errors import AnimafaceError

RATE = 16000


def _wav_bytes(x: np.ndarray, rate: int) -> bytes:
    buf = io.BytesIO()
    sf.write(buf, x, rate, format="WAV", subtype="PCM_16")
    return buf.getvalue()


def test_opensfx_archive_entries_are_read_by_title(tmp_path: Path) -> None:
    """The .cat layout: an (offset, size) table whose first offset has its top bit set, then each
    entry as a length-prefixed title and a WAV file; placeholders without sound are skipped."""
    clips = [('"Wind". Original "wind1.wav" by "Anton".', np.sin(np.arange(4410) / 7.0) * 0.3),
             ('"Unused/Nothing". Trivial empty sound file.', None),
             ('"Mining machinery". Original ...', np.cos(np.arange(8820) / 3.0) * 0.2)]
    bodies = []
    for title, x in clips:
        raw = title.encode() + b"\0"
        data = _wav_bytes(x, 44100) if x is not None else b"RIFF"
        bodies.append(bytes([len(raw)]) + raw + data)
    table_len = 8 * len(bodies)
    table, off = b"", table_len
    for i, b in enumerate(bodies):
        table += struct.pack("<II", off | (0x80000000 if i == 0 else 0), len(b))
        off += len(b)
    path = tmp_path / "x.cat"
    path.write_bytes(table + b"".join(bodies))
    got = noises.opensfx_entries(path)
    assert [s for s, _, _ in got] == ["wind", "mining-machinery"]
    audio = noises._decode_wav_bytes(got[1][2])
    assert audio.size == 3200  # 0.2 s at 44.1 kHz → 16 kHz
    with pytest.raises(noises.NoiseError, match="apt install openttd-opensfx"):
        noises.opensfx_entries(tmp_path / "missing.cat")


def test_no_evaluation_noise_or_its_original_trains() -> None:
    bank = noises.all_noises()
    if not bank:
        pytest.skip("no noise package installed (scripts/setup.sh installs them)")
    train = {n.name for n in noises.train_noises()}
    evals = noises.eval_noises()
    assert set(evals) == {"ambient", "babble", "machine", "music"}
    assert not train & {n.name for n in evals.values()}
    slugs = {name.partition(":")[2] for name in train}
    assert not slugs & (set(noises.EVAL_OPENSFX) | {"heavy-wind", noises.EVAL_MUSIC})
    assert not set(noises.EVAL_BABBLE_TALKERS) & set(noises.TRAIN_BABBLE_TALKERS)
    with pytest.raises(noises.NoiseError, match="animaface data noises"):
        noises.noise_by_name("music:no-such-piece")


def test_mix_at_snr_sets_the_speech_level_over_the_noise() -> None:
    rng = np.random.default_rng(0)
    speech = np.concatenate([np.zeros(8000), np.sin(np.arange(16000) * 0.2), np.zeros(8000)])
    noise = rng.standard_normal(speech.size) * 3.0
    for snr in (20.0, 5.0):
        mixed = noises.mix_at_snr(speech, noise, snr)
        n = mixed - speech
        got = 20 * np.log10(noises.active_rms(speech) / np.sqrt(np.mean(n**2)))
        assert got == pytest.approx(snr, abs=1e-6)


def test_a_short_noise_loops_without_a_gap() -> None:
    x = np.sin(np.arange(1000) * 0.05) + 0.5
    seg = noises.noise_segment(x, 5000, np.random.default_rng(1))
    assert seg.size == 5000 and np.all(np.abs(np.diff(seg)) < 0.2)  # no jump where it loops


def test_rooms_start_at_the_direct_sound() -> None:
    """An impulse through a training room peaks where it went in: the flight time is not lag."""
    h = training_rir(np.random.default_rng(3), (0.4, 0.4))
    assert np.argmax(np.abs(h)) == 0 and 0.1 < measured_rt60(h) < 1.0
    x = np.zeros(16000)
    x[4000] = 1.0
    assert int(np.argmax(np.abs(reverberate(x, h)))) == 4000


@pytest.mark.slow
def test_evaluation_room_has_the_conditions_rt60() -> None:
    from animaface.controller.data.conditions import eval_rir

    h = eval_rir(0.3)
    assert measured_rt60(h) == pytest.approx(0.3, rel=0.02)


def test_conditions_are_named_and_deterministic() -> None:
    names = [c.name for c in real_conditions()]
    assert names[0] == "clean" and "babble 10 dB" in names and "room 0.5 s" in names
    assert not condition_by_name("music 5 dB").targeted and condition_by_name("room 0.5 s").targeted
    with pytest.raises(AnimafaceError, match="use one of"):
        condition_by_name("jungle")
    speech = np.sin(np.arange(16000) * 0.1).astype(np.float32) * 0.3
    assert np.array_equal(apply_condition(speech, Condition("clean"), "u1"), speech)
    if "machine" in noises.eval_noises():
        a = apply_condition(speech, condition_by_name("machine 10 dB"), "u1")
        b = apply_condition(speech, condition_by_name("machine 10 dB"), "u1")
        c = apply_condition(speech, condition_by_name("machine 10 dB"), "u2")
        assert np.array_equal(a, b) and not np.array_equal(a, c) and a.size == speech.size


def test_rooms_profile_pads_and_keeps_timing() -> None:
    """A padded utterance's phones move with it; the spec is drawn from the seed alone; apply keeps
    the length; a non-speech utterance is finite sound."""
    segs = [Segment(SILENCE, 0.0, 0.1), Segment("P", 0.1, 0.2), Segment("AA", 0.2, 0.5)]
    audio = np.ones(8000, np.float32) * 0.1
    x, moved, total = pad_speech(audio, segs, 0.5, 0.3, 0.2)
    assert x.size == 8000 + 4800 + 3200 and total == pytest.approx(1.0)
    assert moved[0] == Segment(SILENCE, 0.0, 0.4) and moved[1] == Segment("P", 0.4, 0.5)
    assert moved[-1].phone == SILENCE and moved[-1].end == pytest.approx(1.0)
    names = ("events:bell", "music:x")
    a = [augment.draw_spec_rooms(np.random.default_rng(5), names) for _ in range(2)]
    assert a[0] == a[1]
    spec = augment.AugmentSpec(seed=3, noise="pink", snr_db=10.0, lead_s=0.3, trail_s=0.2,
                               events=(augment.Event("breath", 0.05, 0.2, -6.0), augment.Event("click", -0.1, 0.03, 0.0)))
    y = augment.apply(x, RATE, spec)
    assert y.size == x.size and np.all(np.isfinite(y)) and np.abs(y[:800]).max() > 0
    z = augment.nonspeech_audio(1.5, RATE, np.random.default_rng(2), ())
    assert z.size == 24000 and np.all(np.isfinite(z))
    pool = [np.sin(np.arange(9000) * f) for f in (0.1, 0.2, 0.3)]
    b = augment.tts_babble(pool, 20000, np.random.default_rng(0), talkers=2)
    assert b.size == 20000 and np.std(b) > 0


def test_asterisk_prompts_are_chosen_and_spelt_as_said(tmp_path: Path) -> None:
    assert spoken_prompt("Press 1 for sales, * to go back, # to end.") == \
        "Press one for sales, star to go back, pound to end."
    assert spoken_prompt("[ascending tones]") is None and spoken_prompt("dial 500 now") is None
    root = tmp_path / "sounds"
    (root / "digits").mkdir(parents=True)
    for name, seconds in (("hello-world", 1.0), ("tiny", 1.0), ("long-one", 25.0), ("digits/1", 0.5)):
        (root / f"{name}.g722").write_bytes(b"\0" * int(8000 * seconds))
    text = tmp_path / "core.txt.gz"
    with gzip.open(text, "wt") as f:
        f.write("; header\nhello-world: Please press 2 now.\ntiny: Two words.\nlong-one: This is far too long.\n"
                "digits/1: one\nmissing-file: There is no audio.\n")
    got = asterisk_prompts(root, text)
    assert [(r.name, r.transcript, r.speaker) for r in got] == \
        [("allison_hello-world", "Please press two now.", "asterisk:allison")]
