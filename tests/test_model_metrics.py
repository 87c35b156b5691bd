"""Metrics, the amplitude baseline, the blendshape basis and the evaluation report (numpy only)."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from animaface.controller.arkit import ARKIT_INDEX
from animaface.controller.errors import AnimafaceError
from animaface.controller.model.baseline import baseline_frames, jaw_from_amplitude
from animaface.controller.model.basis import load_basis, procedural_basis, save_basis
from animaface.controller.model.evaluate import evaluate, score
from animaface.controller.model.metrics import SegmentScores, frame_metrics, phone_class, roc_auc, segment_scores
from animaface.controller.model.pairs import (
    TEST_VOICES,
    Utterance,
    every_nth_split,
    frame_targets,
    read_pair_dir,
    synthetic_utterances,
    write_phones,
)


def _w(**kw: float) -> np.ndarray:
    x = np.zeros((1, 52))
    for k, v in kw.items():
        x[0, ARKIT_INDEX[k]] = v
    return x


@pytest.fixture(scope="module")
def utts() -> list[Utterance]:
    return synthetic_utterances(4, TEST_VOICES, seed=11)


def test_procedural_basis_matches_the_sim_conventions() -> None:
    b = procedural_basis()
    assert b.aperture_mm(_w())[0] == pytest.approx(0.0)  # lips just touch at neutral, as in the sim
    assert b.aperture_mm(_w(jawOpen=0.4, mouthClose=0.4))[0] == pytest.approx(0.0, abs=1e-9)
    assert b.aperture_mm(_w(jawOpen=1.0))[0] > 30  # the sim's jaw opens 24°
    assert b.mouth_width_mm(_w(mouthPucker=1.0))[0] < b.mouth_width_mm(_w())[0] - 15
    assert b.mouth_width_mm(_w(mouthStretchLeft=1, mouthStretchRight=1))[0] > b.mouth_width_mm(_w())[0]
    v_left = b.vertices(_w(mouthSmileLeft=1.0))[0] - b.neutral
    corner_l, corner_r = b.corner_pair
    assert v_left[corner_l, 2] > 5 and abs(v_left[corner_r, 2]) < 1e-9  # left is the subject's left (+x)
    assert b.neutral[corner_l, 0] > 0


def test_user_basis_npz_and_obj_round_trip(tmp_path: Path) -> None:
    b = procedural_basis()
    save_basis(b, tmp_path / "b.npz")
    b2 = load_basis(tmp_path / "b.npz")
    w = np.random.default_rng(0).random((3, 52))
    assert np.allclose(b.vertices(w), b2.vertices(w))
    obj = tmp_path / "obj"
    obj.mkdir()

    def write(name: str, v: np.ndarray) -> None:
        (obj / f"{name}.obj").write_text("".join(f"v {x:.6f} {y:.6f} {z:.6f}\n" for x, y, z in v) + "f 1 2 3\n")

    write("neutral", b.neutral / 1000)  # in metres, as many tools write
    for name in ("jawOpen", "MouthClose"):  # Live Link spelling accepted
        write(name, (b.neutral + b.deltas[ARKIT_INDEX[name[0].lower() + name[1:]]]) / 1000)
    (obj / "landmarks.txt").write_text(f"aperture_pair {b.aperture_pair[0]} {b.aperture_pair[1]}\n"
                                       f"corner_pair {b.corner_pair[0]} {b.corner_pair[1]}\n"
                                       f"lip {' '.join(map(str, b.lip))}\n")
    b3 = load_basis(obj, scale_to_mm=1000)
    assert b3.aperture_mm(_w(jawOpen=0.5))[0] == pytest.approx(b.aperture_mm(_w(jawOpen=0.5))[0], abs=1e-3)
    write("notAShape", b.neutral / 1000)
    with pytest.raises(AnimafaceError, match="'notAShape' is not an ARKit blendshape name"):
        load_basis(obj)
    with pytest.raises(AnimafaceError, match="give a basis .npz file or a folder"):
        load_basis(tmp_path / "missing.npz")


def test_phone_classes_cover_toy_arpabet_and_ipa() -> None:
    assert phone_class("m") == phone_class("B") == phone_class("p") == "bilabial"
    assert phone_class("AA1") == phone_class("a") == phone_class("æ") == "open"
    assert phone_class("UW0") == phone_class("w") == phone_class("oʊ") == "rounded"
    assert phone_class("IY1") == phone_class("e") == "spread"
    assert phone_class("s") is None and phone_class("_") is None


def test_roc_auc() -> None:
    assert roc_auc([3, 4], [1, 2]) == 1.0
    assert roc_auc([1, 2], [3, 4]) == 0.0
    assert roc_auc([1, 2], [1, 2]) == 0.5
    assert np.isnan(roc_auc([], [1]))


def test_reference_scores_perfectly_and_a_late_copy_shows_its_lag(utts: list[Utterance]) -> None:
    b = procedural_basis()
    u = utts[0]
    ref = frame_targets(u.track, u.n_frames)
    m = frame_metrics(ref, ref, b, 100.0)
    assert m["bs_l2"] == 0 and m["lve_mm"] == 0 and m["jaw_r"] == pytest.approx(1.0) and m["lag_ms"] == 0
    assert m["false_closure_rate"] == 0.0
    shut = np.zeros_like(ref)  # the neutral face, lips touching, throughout
    assert frame_metrics(shut, ref, b, 100.0)["false_closure_rate"] == 1.0
    pooled = SegmentScores()
    for v in utts:
        r = frame_targets(v.track, v.n_frames)
        pooled.extend(segment_scores(r, v.phones, b, 100.0))
    s = pooled.summary()
    assert s["bilabial_closure_rate"] == 1.0 and s["closure_auc"] == 1.0 and s["rounding_auc"] == 1.0
    late = np.concatenate([np.repeat(ref[:1], 6, 0), ref[:-6]])
    m = frame_metrics(late, ref, b, 100.0)
    assert m["lag_ms"] == pytest.approx(60.0, abs=2.0)
    assert m["lve_mm"] > m["avg_lve_mm"] > 0
    assert 0 < m["lbe"] and m["fbe"] < m["lbe"]  # the upper face is untouched, so the full-face mean is lower


def test_pause_frames_keep_away_from_words_and_count_an_open_mouth() -> None:
    """Pause frames: inside silences, at least 100 ms from any word. A mouth open on them (above
    0.3 of the reference's median open-vowel aperture) counts; /m/ and /p b/ are scored apart."""
    from animaface.controller.model.metrics import pause_frames

    phones = (("SIL", 0.0, 0.5), ("M", 0.5, 0.6), ("AA", 0.6, 0.9), ("P", 0.9, 1.0), ("AA", 1.0, 1.2), ("sil", 1.2, 2.0))
    idx = pause_frames(phones, 100.0, 200)
    assert set(range(0, 41)) | set(range(130, 200)) == set(idx.tolist())  # 100 ms away counts
    b = procedural_basis()
    ref = np.zeros((200, 52))
    ref[60:90, ARKIT_INDEX["jawOpen"]] = ref[100:120, ARKIT_INDEX["jawOpen"]] = 0.6
    pred = ref.copy()
    pred[150:170, ARKIT_INDEX["jawOpen"]] = 0.5  # babbling in the closing pause: 20 of 111 pause frames
    pred[50:60, ARKIT_INDEX["jawOpen"]] = 0.5  # and /m/ left open
    s = segment_scores(pred, phones, b, 100.0, ref).summary()
    assert s["pause_frames"] == 111 and s["pause_open_rate"] == pytest.approx(20 / 111)
    assert s["m_closure_rate"] == 0.0 and s["pb_closure_rate"] == 1.0 and s["bilabial_closure_rate"] == 0.5
    assert np.isnan(segment_scores(pred, phones, b, 100.0).summary()["pause_open_rate"])  # no reference: no threshold


def test_conditions_report_scores_each_and_names_the_targets_missed(utts: list[Utterance]) -> None:
    """evaluate_conditions: one score per condition against the clean reference; the targets are
    checked on targeted conditions only (the baseline never closes, so it misses the closure ones)."""
    from animaface.controller.data.conditions import Condition
    from animaface.controller.model.evaluate import evaluate_conditions, target_misses

    conds = [Condition("clean"), Condition("hum", rt60_s=0.0, targeted=False)]
    report = evaluate_conditions("baseline", utts[:2], conds)
    assert list(report["conditions"]) == ["clean", "hum"]
    clean = report["conditions"]["clean"]
    assert clean["targeted"] and any(m.startswith("m_closure_rate") for m in clean["misses"])
    assert report["conditions"]["hum"]["misses"] == []  # reported, not targeted
    good = {"closure_auc": 0.97, "m_closure_rate": 0.96, "pb_closure_rate": 0.99, "lag_ms": -8.0,
            "pause_open_rate": 0.04, "false_closure_rate": 0.11}
    assert target_misses(good, {**good, "closure_auc": 0.99}) == []
    assert target_misses({**good, "closure_auc": 0.95, "lag_ms": 12.0}, {**good, "closure_auc": 0.99}) == \
        ["closure_auc 0.95", "lag_ms 12"]
    with pytest.raises(AnimafaceError, match="no utterances or no conditions"):
        evaluate_conditions("baseline", utts[:1], [])


def test_amplitude_baseline_follows_loudness() -> None:
    rng = np.random.default_rng(0)
    quiet = rng.normal(0, 1e-4, 8000)
    t = np.arange(8000) / 16000
    loud = 0.5 * np.sin(2 * np.pi * 200 * t)
    jaw = jaw_from_amplitude(np.concatenate([quiet, loud, quiet]).astype(np.float32))
    assert jaw.shape == (150,)
    assert jaw[40] < 0.05 and jaw[95] > 0.5 and jaw[149] < jaw[95]
    frames = baseline_frames(loud.astype(np.float32))
    assert np.count_nonzero(frames.max(axis=0)) == 1  # jawOpen only


def test_evaluate_baseline_report_and_its_weakness(utts: list[Utterance]) -> None:
    report = evaluate("baseline", utts)
    assert set(report["voices"]) == {"toy_test_a", "toy_test_b"}
    o = report["overall"]
    assert o["utterances"] == 4 and o["bilabials"] > 5
    # loudness cannot round lips, and a closed /m/ is not silent: the baseline misses what the model must get
    assert o["rounding_auc"] == 0.5
    assert o["bilabial_closure_rate"] < 0.9
    ref_report = score(lambda u: frame_targets(u.track, u.n_frames), utts, procedural_basis())
    assert ref_report["overall"]["bilabial_closure_rate"] == 1.0


def test_pair_folder_and_every_nth_split(tmp_path: Path, utts: list[Utterance]) -> None:
    import soundfile as sf
    from animaface.controller.trackio import write_track

    for u in utts:
        d = tmp_path / u.voice
        d.mkdir(exist_ok=True)
        sf.write(d / f"{u.uid}.wav", u.audio, 16000)
        write_track(u.track, d / f"{u.uid}.csv")
        write_phones(u.phones, d / f"{u.uid}.phones")
    (tmp_path / "stray.wav").write_bytes((tmp_path / utts[0].voice / f"{utts[0].uid}.wav").read_bytes())
    back = list(read_pair_dir(tmp_path))  # stray.wav has no track beside it: skipped
    by_uid = {u.uid: u for u in utts}
    assert sorted(Path(b.uid).name for b in back) == sorted(by_uid)
    for b in back:
        src = by_uid[Path(b.uid).name]
        assert b.voice == src.voice
        assert np.allclose([p[1:] for p in b.phones], [p[1:] for p in src.phones], atol=1e-4)
        assert np.abs(b.audio - src.audio).max() < 1e-3
    train, val = every_nth_split(synthetic_utterances(40, seed=1), 10)
    assert len(val) == 4 and len(train) == 36
    with pytest.raises(AnimafaceError, match="data folder not found"):
        list(read_pair_dir(tmp_path / "nope"))


def test_evaluate_command_writes_json(tmp_path: Path) -> None:
    out = tmp_path / "report.json"
    res = subprocess.run([sys.executable, "-m", "animaface.sim", "evaluate", "--model", "baseline",
                          "--data", "synthetic-test:2", "--out", str(out)], capture_output=True, text=True, timeout=60)
    assert res.returncode == 0, res.stderr
    report = json.loads(out.read_text())
    assert report["overall"]["utterances"] == 2 and "baseline" not in report
    res = subprocess.run([sys.executable, "-m", "animaface.sim", "evaluate", "--model", "nope.onnx",
                          "--data", "synthetic-test:1"], capture_output=True, text=True, timeout=60)
    assert res.returncode == 2 and "nope.onnx: model file not found" in res.stderr


def test_savgol_keeps_a_short_closure_and_one_euro_is_causal() -> None:
    from animaface.controller.model.smoothing import OneEuro, savgol

    t = np.arange(200)
    x = np.full((200, 2), 0.6, np.float32)
    x[100:106] = 0.05  # a 60 ms closure
    noisy = np.clip(x + np.random.default_rng(0).normal(0, 0.03, x.shape), 0, 1).astype(np.float32)
    s = savgol(noisy)
    assert s[100:106].min() < 0.15  # the closure survives
    assert np.std(s[20:90] - 0.6) < np.std(noisy[20:90] - 0.6)  # the jitter does not
    assert savgol(noisy[:2]).shape == (2, 2)
    f = OneEuro(2, 100.0).run(noisy)
    g = OneEuro(2, 100.0).run(np.concatenate([noisy[:150], np.ones((50, 2), np.float32)]))
    assert np.array_equal(f[:150], g[:150])  # the future does not change the past
    assert f.shape == noisy.shape and 0 <= f.min() and f.max() <= 1 and t.size == 200


def test_offline_smoothing_keeps_a_three_frame_lip_closure_shut() -> None:
    from animaface.controller.arkit import ARKIT_INDEX
    from animaface.controller.model.basis import procedural_basis
    from animaface.controller.model.smoothing import savgol, smooth_offline

    jaw, close = ARKIT_INDEX["jawOpen"], ARKIT_INDEX["mouthClose"]
    rng = np.random.default_rng(1)
    w = np.zeros((120, 52), np.float32)
    w[:, jaw] = np.clip(0.3 + 0.1 * np.sin(np.arange(120) / 6) + rng.normal(0, 0.02, 120), 0, 1)
    w[:, close] = 0.05 * w[:, jaw]
    w[60:63, close] = w[60:63, jaw]  # a 30 ms /b/: the lips cancel all of the jaw
    b = procedural_basis()
    kept, plain = b.aperture_mm(smooth_offline(w)), b.aperture_mm(savgol(w))
    assert kept[60:63].max() < 0.1 and plain[60:63].min() > 1.0  # Savitzky–Golay alone opens it
    assert np.std(np.diff(smooth_offline(w)[:, jaw])) < np.std(np.diff(w[:, jaw]))  # the jaw is smoothed
    assert np.allclose(smooth_offline(np.zeros((30, 52))), 0.0)  # a shut jaw stays shut


def test_closure_decision_moves_only_mouth_close_along_the_share() -> None:
    from animaface.controller.arkit import ARKIT_INDEX
    from animaface.controller.model.closure import ClosureDecision

    jaw, close = ARKIT_INDEX["jawOpen"], ARKIT_INDEX["mouthClose"]
    w = np.random.default_rng(2).uniform(0.0, 0.6, (50, 52)).astype(np.float32)
    w[:, jaw] = np.linspace(0.05, 0.6, 50)
    w[:, close] = np.linspace(0.02, 0.98, 50) * w[:, jaw]  # shares from 0.02 to 0.98
    out = ClosureDecision(2.0, -0.5).apply(w.copy())
    share = w[:, close] / w[:, jaw]
    z = np.log(share / (1 - share))
    assert np.allclose(out[:, close] / out[:, jaw], 1 / (1 + np.exp(-2.0 * (z + 0.5))), atol=1e-5)
    assert np.array_equal(np.delete(out, close, 1), np.delete(w, close, 1))  # the jaw and the rest untouched
    assert (out[:, close] <= out[:, jaw]).all() and (out[share > 0.4, close] > w[share > 0.4, close]).all()
    assert np.array_equal(ClosureDecision(1.0, 0.0).apply(w.copy()), w)  # gain 1, bias 0: the net's own
    with pytest.raises(AnimafaceError, match="gain must be a positive number"):
        ClosureDecision(0.0, 0.0)


def test_runtime_errors_are_one_line(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    from animaface.controller.model import runtime

    monkeypatch.setattr(runtime, "default_model_path", lambda: tmp_path / "weights" / "default.onnx")
    with pytest.raises(AnimafaceError, match="no default speech model is installed yet"):
        runtime.SpeechModel()
    with pytest.raises(AnimafaceError, match="model file not found"):
        runtime.SpeechModel(tmp_path / "x.onnx")
    (tmp_path / "bad.onnx").write_bytes(b"not a model")
    with pytest.raises(AnimafaceError, match="not a loadable ONNX model"):
        runtime.SpeechModel(tmp_path / "bad.onnx")
