"""The teacher: closure on every bilabial, rounding on /u w/, lower lip on /f v/, a smooth jaw."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from animaface.controller.arkit import ARKIT_NAMES
from animaface.controller.data.phonemes import ARPABET, BILABIALS, SILENCE, Segment
from animaface.controller.data.teacher import TeacherParams, teacher_track
from animaface.controller.track import Track

PARAMS = TeacherParams()


def _segs(spec: list[tuple[str, float]]) -> list[Segment]:
    out, t = [], 0.0
    for phone, dur in spec:
        out.append(Segment(phone, t, t + dur))
        t += dur
    return out


PAPA_WHO = _segs([(SILENCE, .25), ("P", .08), ("AA", .16), ("P", .08), ("AX", .07), (SILENCE, .1), ("HH", .06),
                  ("UW", .2), (SILENCE, .1), ("F", .09), ("AY", .2), ("V", .08), (SILENCE, .25)])


def _at(track: Track, name: str, t: float) -> float:
    return float(track.channel(name)[int(round(t * PARAMS.fps))])


def _assert_closures(track: Track, segs: list[Segment]) -> None:
    for s in segs:
        if s.phone in BILABIALS:
            jaw, close = _at(track, "jawOpen", s.centre), _at(track, "mouthClose", s.centre)
            assert close >= jaw - 1e-3, f"/{s.phone}/ at {s.centre:.3f}: mouthClose {close:.3f} < jawOpen {jaw:.3f}"
            assert jaw <= 0.15, f"/{s.phone}/ at {s.centre:.3f}: jaw {jaw:.3f} too open for the lips to meet"
            for ch in ("mouthLowerDownLeft", "mouthUpperUpLeft", "mouthFunnel"):
                assert _at(track, ch, s.centre) <= 0.02, f"/{s.phone}/: {ch} parts the lips"
            assert _at(track, "mouthPressLeft", s.centre) >= 0.15


def _assert_jaw_smooth(track: Track) -> None:
    jaw = track.channel("jawOpen").astype(np.float64)
    v = np.diff(jaw) * PARAMS.fps
    a = np.diff(jaw, 2) * PARAMS.fps ** 2
    assert np.max(np.abs(v)) <= PARAMS.jaw_max_speed * 1.02 + 1e-3
    assert np.max(np.abs(a)) <= PARAMS.jaw_max_accel() * 1.1


def test_track_shape_and_channels() -> None:
    tr = teacher_track(PAPA_WHO)
    assert tr.names == ARKIT_NAMES and tr.fps == pytest.approx(100.0)
    assert tr.n_frames == int(round(PAPA_WHO[-1].end * 100)) + 1
    assert float(tr.values.min()) >= 0 and float(tr.values.max()) <= 1
    assert np.all(tr.channel("eyeBlinkLeft") == 0) and np.all(tr.channel("browInnerUp") == 0)
    assert np.all(tr.channel("mouthClose") <= tr.channel("jawOpen") + 1e-6)


def test_every_bilabial_closes_and_the_jaw_is_smooth() -> None:
    tr = teacher_track(PAPA_WHO)
    _assert_closures(tr, PAPA_WHO)
    _assert_jaw_smooth(tr)
    # and the vowel between them opens
    aa = next(s for s in PAPA_WHO if s.phone == "AA")
    assert _at(tr, "jawOpen", aa.centre) >= 0.35
    assert _at(tr, "jawOpen", aa.centre) - _at(tr, "mouthClose", aa.centre) >= 0.35


def test_rounding_on_u_and_spread_on_i() -> None:
    segs = _segs([(SILENCE, .2), ("W", .07), ("UW", .2), (SILENCE, .2), ("IY", .2), (SILENCE, .2)])
    tr = teacher_track(segs)
    uw, iy, w = segs[2], segs[4], segs[1]
    assert _at(tr, "mouthPucker", uw.centre) >= 0.7
    assert _at(tr, "mouthPucker", w.centre) >= 0.7
    assert _at(tr, "mouthPucker", iy.centre) <= 0.1
    assert _at(tr, "mouthSmileLeft", iy.centre) >= 0.3 > _at(tr, "mouthSmileLeft", uw.centre)


def test_anticipatory_rounding_reaches_across_a_consonant() -> None:
    """In 'stew' the lips round during /t/ already; in 'stee' they do not."""
    stew = teacher_track(_segs([(SILENCE, .2), ("S", .1), ("T", .06), ("UW", .2), (SILENCE, .2)]))
    stee = teacher_track(_segs([(SILENCE, .2), ("S", .1), ("T", .06), ("IY", .2), (SILENCE, .2)]))
    t = 0.33
    assert _at(stew, "mouthPucker", t) > _at(stee, "mouthPucker", t) + 0.2


def test_labiodentals_tuck_the_lower_lip() -> None:
    tr = teacher_track(PAPA_WHO)
    for s in PAPA_WHO:
        if s.phone in ("F", "V"):
            assert _at(tr, "mouthRollLower", s.centre) >= 0.4
            assert _at(tr, "mouthUpperUpLeft", s.centre) >= 0.1
            assert _at(tr, "mouthLowerDownLeft", s.centre) <= 0.02
            assert _at(tr, "jawOpen", s.centre) <= 0.2


def test_silence_is_neutral_and_frame_rate_is_configurable() -> None:
    tr = teacher_track(_segs([(SILENCE, 1.0)]))
    assert float(np.abs(tr.values).max()) == 0.0
    tr60 = teacher_track(PAPA_WHO, params=TeacherParams(fps=60.0))
    assert tr60.fps == pytest.approx(60.0)
    assert tr60.duration_s == pytest.approx(PAPA_WHO[-1].end, abs=1 / 60)


_PHONES = [p for p in ARPABET]


@settings(max_examples=60, deadline=None)
@given(st.lists(st.tuples(st.sampled_from(_PHONES), st.floats(0.02, 0.3)), min_size=1, max_size=25))
def test_any_phone_sequence_closes_bilabials_and_bounds_the_jaw(spec: list[tuple[str, float]]) -> None:
    segs = _segs(spec)
    tr = teacher_track(segs)
    assert np.all(np.isfinite(tr.values))
    _assert_closures(tr, segs)
    _assert_jaw_smooth(tr)
