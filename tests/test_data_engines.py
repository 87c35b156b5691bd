"""TTS engines: phone times agree with the audio (voicing onsets, /p/ closures), voices and errors."""

from __future__ import annotations

import numpy as np
import pytest

from animaface.controller.data.engines import INSTALL_HINTS, EngineError, Engines, Prosody
from animaface.controller.data.phonemes import SILENCE, VOWELS, Segment, check_segments, is_known
from animaface.controller.data.timing import Landmark, closures, energy_db, inside


def voicing_onsets(audio: np.ndarray, rate: int, segs: list[Segment], min_pause_s: float = 0.08,
                   drop_db: float = 25.0) -> list[Landmark]:
    """For each pause followed by a vowel: the phone start vs the time the energy rises within
    `drop_db` of the utterance's loudest frame."""
    times, e = energy_db(audio, rate)
    top = float(np.percentile(e, 99))
    out: list[Landmark] = []
    for k in range(len(segs) - 1):
        pause, nxt = segs[k], segs[k + 1]
        if pause.phone != SILENCE or nxt.phone not in VOWELS or pause.duration < min_pause_s:
            continue
        lo = pause.start + 0.5 * pause.duration
        hi = nxt.end
        sel = np.flatnonzero((times >= lo) & (times <= hi) & (e >= top - drop_db))
        if sel.size:
            out.append(Landmark("onset", nxt.phone, nxt.start, float(times[sel[0]])))
    return out


TEXT = "Ah, a pup. Oh, I keep a happy puppy. Ease up, Apu. Open a map."
#: Voices checked per engine (one per kind of voice the engine has).
VOICES: dict[str, tuple[str, ...]] = {
    "espeak": ("espeak:en-us", "espeak:en+f3", "espeak:en-gb-scotland+klatt4", "espeak:en-us-nyc+Andy"),
    "mbrola": ("mbrola:us1", "mbrola:us2", "mbrola:us3", "mbrola:en1"),
    "flite": ("flite:slt", "flite:kal", "flite:awb", "flite:rms"),
    "festival": ("festival:kal_diphone", "festival:rab_diphone", "festival:cmu_us_slt_arctic_hts"),
}
#: How far a landmark may be from the phone times (seconds): voicing onsets after a pause, and
#: the quietest 20 ms of a /p/ closure outside its segment.
ONSET_TOL, CLOSURE_TOL = 0.045, 0.025


@pytest.fixture(scope="module")
def engines() -> Engines:
    return Engines()


def _need(engines: Engines, name: str) -> None:
    if name not in engines.available():
        pytest.skip(f"{name} is not installed ({INSTALL_HINTS[name]})")


@pytest.mark.parametrize("engine", list(VOICES))
def test_phone_times_match_the_audio(engines: Engines, engine: str) -> None:
    _need(engines, engine)
    for vid in VOICES[engine]:
        if vid not in {v.id for v in engines.voices()}:
            continue
        for prosody in (Prosody(), Prosody(rate=1.4, pitch_st=3.0, range=1.3)):
            syn = engines.synthesize(TEXT, vid, prosody)
            check_segments(syn.segments)
            assert syn.sample_rate == 16000 and syn.audio.dtype == np.float32
            assert syn.segments[-1].end == pytest.approx(syn.duration)
            onsets = voicing_onsets(syn.audio, 16000, syn.segments)
            assert len(onsets) >= (3 if prosody.rate == 1.0 else 1), f"{vid}: too few pauses before vowels to check"
            for lm in onsets:
                assert abs(lm.error) <= ONSET_TOL, f"{vid} {prosody}: voicing of /{lm.phone}/ {1e3 * lm.error:+.0f} ms off"
            shut = closures(syn.audio, 16000, syn.segments)
            assert len(shut) >= 5, f"{vid}: too few /p/ between vowels to check"
            for lm in shut:
                assert inside(lm, syn.segments, CLOSURE_TOL), \
                    f"{vid} {prosody}: /p/ closure at {lm.measured:.3f} s is outside its segment (centre {lm.expected:.3f})"


@pytest.mark.parametrize("engine", list(VOICES))
def test_every_engine_symbol_is_in_the_tables(engines: Engines, engine: str) -> None:
    _need(engines, engine)
    text = ("The vision of judges: she thought the boy's pure azure measure was a myth, "
            "although the young wolf would chew through their huge leather shoes in Bath.")
    voice = next(v for v in engines.voices() if v.engine == engine)
    syn = engines.synthesize(text, voice)
    unknown = sorted({s for s, _ in syn.native if not is_known(s, voice.phoneset)})
    assert not unknown, f"{voice.id}: symbols missing from the {voice.phoneset} table: {unknown}"
    phones = {s.phone for s in syn.segments}
    assert {"ZH", "JH", "TH", "DH", "OY", "UW", "W", "NG"} - phones <= {"NG"}, phones


def test_rate_and_pitch_change_the_speech(engines: Engines) -> None:
    _need(engines, "espeak")
    slow = engines.synthesize("Many voices speak quickly.", "espeak:en-us", Prosody(rate=0.8))
    fast = engines.synthesize("Many voices speak quickly.", "espeak:en-us", Prosody(rate=1.5))
    assert fast.duration < 0.8 * slow.duration
    assert [s.phone for s in fast.segments if s.phone != SILENCE][:4] == [s.phone for s in slow.segments if s.phone != SILENCE][:4]


def test_there_are_many_voices_in_at_least_four_families(engines: Engines) -> None:
    _need(engines, "espeak")
    voices = engines.voices()
    espeak = [v for v in voices if v.engine == "espeak"]
    assert len(espeak) >= 100 and len({v.speaker for v in espeak}) >= 50
    families = {v.speaker for v in voices if v.engine != "espeak"} | {"espeak"}
    if len(engines.available()) == 4:
        assert len(families) >= 4


def test_unknown_voices_and_engines_are_clear_errors(engines: Engines) -> None:
    with pytest.raises(EngineError, match="unknown voice 'espeak:en-us\\+nobody'"):
        engines.voice("espeak:en-us+nobody")
    with pytest.raises(EngineError, match="unknown engine 'sapi'"):
        engines.voice("sapi:david")
    with pytest.raises(EngineError, match="ENGINE:NAME"):
        engines.voice("nobody-at-all")
    with pytest.raises(EngineError, match="unknown engine"):
        Engines(("espeak", "sapi"))
    with pytest.raises(EngineError, match="nothing to say"):
        engines.synthesize("   ", "espeak:en-us")
    with pytest.raises(EngineError, match="prosody out of range"):
        Prosody(rate=10.0)
    assert engines.voice("en-us").id == "espeak:en-us"  # a bare name that only one engine has


def test_a_missing_engine_names_its_packages(monkeypatch: pytest.MonkeyPatch) -> None:
    import animaface.controller.data.engines as eng

    monkeypatch.setattr(eng.shutil, "which", lambda name: None)
    reg = eng.Engines(("flite",))
    with pytest.raises(EngineError, match="apt-get install flite"):
        reg.voice("flite:slt")


def test_pho_files_are_retimed_and_pitch_shifted() -> None:
    from animaface.controller.data.engines import parse_pho, retime_pho, shift_pitch

    lines = parse_pho("; comment\nm\t60\t100 120\n\n{\t40\t0 100 50 200 100 400\n_\t150\n#\n")
    assert [(p.symbol, p.ms) for p in lines] == [("m", 60.0), ("{", 40.0), ("_", 150.0)]
    stretched = retime_pho(lines, vowel=2.0, consonant=0.5)
    assert [p.ms for p in stretched] == [30.0, 80.0, 150.0]  # the vowel, the consonant; the pause keeps its length
    assert stretched[1].pitch == lines[1].pitch  # pitch points are in % of the phone
    # median of (120, 100, 200, 400) in log F0 is √(120·200); range 0.5 halves each distance from it, +12 st doubles
    shifted = shift_pitch(lines, semitones=12.0, pitch_range=0.5)
    centre = np.sqrt(120.0 * 200.0)
    for (_, f0), (_, f1) in zip(lines[1].pitch, shifted[1].pitch):
        assert f1 == pytest.approx(2.0 * centre * (f0 / centre) ** 0.5)
    with pytest.raises(EngineError, match="unreadable .pho line"):
        parse_pho("a\tlong\n")


def test_mbrola_vowels_are_as_long_as_the_other_engines(engines: Engines) -> None:
    """espeak-ng's MBROLA vowels are half as long as its own voices'; after re-timing they are not."""
    _need(engines, "mbrola")
    _need(engines, "espeak")
    from animaface.controller.data.phonemes import VOWELS

    text = "The happy cat sat on a big red mat, and then we all went home for a cup of tea."

    def mean_vowel(vid: str) -> float:
        segs = engines.synthesize(text, vid).segments
        return float(np.mean([s.duration for s in segs if s.phone in VOWELS]))

    mb, es = mean_vowel("mbrola:us1"), mean_vowel("espeak:en-us")
    assert 0.75 * es <= mb <= 1.5 * es, f"MBROLA vowels {1e3 * mb:.0f} ms, espeak-ng's {1e3 * es:.0f} ms"
