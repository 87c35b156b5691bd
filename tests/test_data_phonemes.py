"""Phone sets → ARPAbet, and timed segments built from engine start/end times."""

from __future__ import annotations

import pytest

from animaface.controller.data.phonemes import (ARPABET, ESPEAK, MRPA, RADIO, SILENCE, PhonemeError, Segment,
                                                check_segments, from_records, is_known, segments_from_ends,
                                                segments_from_starts, to_arpabet, to_records)
from animaface.controller.data.teacher import VISEMES


def test_every_table_maps_into_arpabet() -> None:
    for table in (ESPEAK, RADIO, MRPA):
        assert {v for v in table.values() if v is not None} <= set(ARPABET)
    assert set(VISEMES) == set(ARPABET)


@pytest.mark.parametrize(("symbol", "phoneset", "phone"), [
    ("'A:", "espeak", "AA"), (",aI", "espeak", "AY"), ("p", "espeak", "P"), ("T", "espeak", "TH"),
    ("D", "espeak", "DH"), ("N", "espeak", "NG"), ("tS", "espeak", "CH"), ("_:", "espeak", SILENCE),
    ("_|", "espeak", SILENCE),
    ("u:", "espeak", "UW"), ("@L", "espeak", "L"), ("pau", "radio", SILENCE), ("uw", "radio", "UW"),
    ("#", "mrpa", SILENCE), ("uu", "mrpa", "UW"), ("@@", "mrpa", "ER"), ("SIL", "sphinx", SILENCE),
    ("AH0", "arpabet", "AH"), ("P", "sphinx", "P"),
])
def test_symbols(symbol: str, phoneset: str, phone: str) -> None:
    assert to_arpabet(symbol, phoneset) == phone  # type: ignore[arg-type]
    assert is_known(symbol, phoneset)  # type: ignore[arg-type]


def test_modifier_extends_the_phone_before_and_unknown_is_hh(caplog: pytest.LogCaptureFixture) -> None:
    assert to_arpabet(";", "espeak") is None
    assert to_arpabet("Q%%", "espeak") == "HH"
    assert "unknown espeak phone" in caplog.text
    with pytest.raises(PhonemeError, match="unknown phone set"):
        to_arpabet("a", "klingon")  # type: ignore[arg-type]


def test_segments_from_starts_fill_and_merge() -> None:
    segs = segments_from_starts([("P", 0.05), ("AA", 0.1), (None, 0.15), ("P", 0.2), (SILENCE, 0.3), (SILENCE, 0.35)], 0.5)
    assert [s.phone for s in segs] == [SILENCE, "P", "AA", "P", SILENCE]
    assert segs[0] == Segment(SILENCE, 0.0, 0.05) and segs[2] == Segment("AA", 0.1, 0.2)
    assert segs[-1] == Segment(SILENCE, 0.3, 0.5)
    check_segments(segs)
    with pytest.raises(PhonemeError, match="before the one before"):
        segments_from_starts([("P", 0.2), ("AA", 0.1)], 0.5)


def test_segments_from_ends_and_records_round_trip() -> None:
    segs = segments_from_ends([(SILENCE, 0.2), ("P", 0.3), ("AA", 0.5)], 0.6)
    assert [(s.phone, s.start, s.end) for s in segs] == [(SILENCE, 0.0, 0.2), ("P", 0.2, 0.3), ("AA", 0.3, 0.5), (SILENCE, 0.5, 0.6)]
    assert from_records(to_records(segs)) == segs


def test_check_segments_refuses_gaps_and_unknown_phones() -> None:
    with pytest.raises(PhonemeError, match="contiguous"):
        check_segments([Segment("P", 0, 0.1), Segment("AA", 0.2, 0.3)])
    with pytest.raises(PhonemeError, match="not ARPAbet"):
        check_segments([Segment("p", 0, 0.1)])
    with pytest.raises(PhonemeError, match="at least one"):
        check_segments([])
