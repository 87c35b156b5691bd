"""The default streaming model end to end on toy pairs: training whose loss falls, resume, ONNX
export with parity, onnxruntime offline = streaming, the infer command, and no torch at run time."""

from __future__ import annotations

import csv
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

torch = pytest.importorskip("torch")
pytest.importorskip("onnxruntime")

from animaface.controller.errors import AnimafaceError  # noqa: E402
from animaface.controller.model.pairs import TEST_VOICES, TRAIN_VOICES, synthetic_utterances  # noqa: E402
from animaface.controller.model.train.config import parse_config  # noqa: E402
from animaface.controller.model.train.train import train_run  # noqa: E402

TINY = {"model": {"arch": "streaming", "lookahead_frames": 3, "lead_frames": 1,
                  "streaming": {"channels": 24, "hidden": 24, "dilations": [1, 2], "close_from_jaw": True}},
        "loss": {"aperture_weight": 1e-3, "closed_boost": 10.0},
        "train": {"max_epochs": 6, "batch_size": 8, "crop_frames": 150, "threads": 1, "lr": 3e-3, "patience": 10}}


@pytest.fixture(scope="module", autouse=True)
def _one_thread() -> None:
    torch.set_num_threads(1)


@pytest.fixture(scope="module")
def pairs() -> tuple[list, list]:
    return synthetic_utterances(12, TRAIN_VOICES, seed=3), synthetic_utterances(3, TEST_VOICES, seed=4)


@pytest.fixture(scope="module")
def run(tmp_path_factory: pytest.TempPathFactory, pairs: tuple[list, list]) -> tuple[Path, object]:
    out = tmp_path_factory.mktemp("run") / "r"
    result = train_run(parse_config(TINY), pairs[0], pairs[1], out, progress=False)
    return out, result


@pytest.fixture(scope="module")
def onnx_model(run: tuple[Path, object], tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, dict]:
    from animaface.controller.model.train.export import export_run

    path = tmp_path_factory.mktemp("onnx") / "m.onnx"
    return path, export_run(run[0], path, block_hops=1)  # one hop per call: the step() API


def test_training_loss_falls_and_run_folder_is_complete(run: tuple[Path, object]) -> None:
    out, result = run
    losses = [h["train_loss"] for h in result.history]
    assert len(losses) == 6
    assert losses[-1] < 0.7 * losses[0]
    assert result.history[-1]["val_loss"] < result.history[0]["val_loss"]
    for name in ("config.yaml", "run.json", "log.csv", "last.pt", "best.pt"):
        assert (out / name).is_file(), name
    rows = list(csv.DictReader((out / "log.csv").open()))
    assert [int(r["epoch"]) for r in rows] == [1, 2, 3, 4, 5, 6]


def test_resume_continues_where_it_stopped(tmp_path: Path, pairs: tuple[list, list]) -> None:
    cfg = parse_config({**TINY, "train": {**TINY["train"], "max_epochs": 2, "batches_per_epoch": 2}})
    out = tmp_path / "r"
    first = train_run(cfg, pairs[0][:6], pairs[1][:1], out, progress=False)
    with pytest.raises(AnimafaceError, match="pass --resume"):
        train_run(cfg, pairs[0][:6], pairs[1][:1], out, progress=False)
    cfg.train.max_epochs = 3
    again = train_run(cfg, pairs[0][:6], pairs[1][:1], out, resume=True, progress=False)
    assert [h["epoch"] for h in again.history] == [1, 2, 3]
    assert again.history[:2] == first.history
    # the same seed from scratch gives the same three epochs: runs are deterministic
    fresh = train_run(cfg, pairs[0][:6], pairs[1][:1], tmp_path / "fresh", progress=False)
    assert np.allclose([h["train_loss"] for h in fresh.history], [h["train_loss"] for h in again.history], rtol=1e-4)


def test_weight_average_is_what_is_kept_and_resumes(tmp_path: Path, pairs: tuple[list, list]) -> None:
    """With train.ema the kept weights are the moving average: after two steps at decay 0.5, the
    mean of the two steps' weights; resuming carries the average on."""
    cfg = parse_config({**TINY, "train": {**TINY["train"], "max_epochs": 1, "batches_per_epoch": 1, "ema": 0.5,
                                          "augment_vtlp": 0.1}})
    out = tmp_path / "r"
    train_run(cfg, pairs[0][:4], pairs[1][:1], out, progress=False)
    w1 = torch.load(out / "last.pt", weights_only=False)["model"]
    cfg.train.max_epochs = 2
    train_run(cfg, pairs[0][:4], pairs[1][:1], out, resume=True, progress=False)
    last = torch.load(out / "last.pt", weights_only=False)
    w2, avg = last["model"], last["ema"]
    for name in w2:
        if name.endswith("close"):  # a constant buffer
            continue
        assert torch.allclose(avg[f"module.{name}"], 0.5 * (w1[name] + w2[name]), atol=1e-6), name
        assert not torch.equal(w1[name], w2[name])


def test_phone_loss_trains_a_classifier_that_is_not_exported(tmp_path: Path, pairs: tuple[list, list]) -> None:
    """loss.phone_weight: the phone cross-entropy falls, is part of the training loss but not of the
    validation loss that picks best.pt, its classifier resumes from last.pt and best.pt has only the net."""
    cfg = parse_config({**TINY, "loss": {**TINY["loss"], "phone_weight": 0.1},
                        "train": {**TINY["train"], "max_epochs": 4}})
    out = tmp_path / "r"
    result = train_run(cfg, pairs[0], pairs[1], out, progress=False)
    h = result.history
    assert h[-1]["train_phone"] < 0.8 * h[0]["train_phone"] and h[-1]["val_phone"] < h[0]["val_phone"]
    face = sum(h[0][f"val_{p}"] * w for p, w in (("bs", 1.0), ("aperture", 1e-3)))
    assert h[0]["val_loss"] == pytest.approx(face, rel=1e-4)  # validation: the face's loss only
    train = h[0]["train_bs"] + 1e-3 * h[0]["train_aperture"] + 0.1 * h[0]["train_phone"]
    assert h[0]["train_loss"] == pytest.approx(train, rel=1e-4)  # training: the face's and the phones
    last = torch.load(out / "last.pt", weights_only=False)
    assert last["phone_head"]["weight"].shape == (41, 24)
    assert not any(k.startswith("phone") for k in torch.load(out / "best.pt", weights_only=False)["model"])
    cfg.train.max_epochs = 5
    again = train_run(cfg, pairs[0], pairs[1], out, resume=True, progress=False)
    assert len(again.history) == 5
    plain = parse_config({**TINY, "train": {**TINY["train"], "max_epochs": 1, "batches_per_epoch": 1}})
    train_run(plain, pairs[0][:4], pairs[1][:1], tmp_path / "plain", progress=False)
    cfg.train.max_epochs, cfg.train.batches_per_epoch = 2, 1
    with pytest.raises(AnimafaceError, match="started without loss.phone_weight"):
        train_run(cfg, pairs[0][:4], pairs[1][:1], tmp_path / "plain", resume=True, progress=False)
    with pytest.raises(AnimafaceError, match="phone_weight needs model.arch streaming"):
        parse_config({"model": {"arch": "seq2seq"}, "loss": {"phone_weight": 0.1}})


def test_presence_output_gates_the_face_and_exports(tmp_path: Path, pairs: tuple[list, list]) -> None:
    """model.streaming.presence: one more output multiplies the whole face; its BCE against the
    speech frames falls, is logged, and the exported graphs give what torch gives (face only)."""
    from animaface.controller.model.runtime import SpeechModel
    from animaface.controller.model.train.export import export_run
    from animaface.controller.model.train.train import load_run

    tiny = {**TINY, "model": {**TINY["model"], "streaming": {**TINY["model"]["streaming"], "presence": True}},
            "loss": {**TINY["loss"], "presence_weight": 0.05}}
    out = tmp_path / "r"
    h = train_run(parse_config(tiny), pairs[0], pairs[1], out, progress=False).history
    assert h[-1]["train_presence"] < 0.8 * h[0]["train_presence"] and h[-1]["val_presence"] > 0
    net = load_run(out).net
    x = torch.randn(1, 40, net.n_mels)
    face, present = net.decode_parts(net.hidden(x))
    assert present.shape == (1, 40, 1) and torch.allclose(face, net(x))
    ungated = net.out(torch.sigmoid(net.head(net.hidden(x)))[..., :52])
    assert torch.allclose(face, ungated * present)  # every channel times the presence
    report = export_run(out, tmp_path / "m.onnx", block_hops=2)
    assert report["offline_max_abs_err"] < 1e-4 and report["step_max_abs_err"] < 1e-4
    frames = SpeechModel(tmp_path / "m.onnx").frames(pairs[1][0].audio)
    assert frames.shape[1] == 52
    with pytest.raises(AnimafaceError, match="presence_weight needs"):
        parse_config({**TINY, "loss": {"presence_weight": 0.1}})


def test_early_stopping_stops(tmp_path: Path, pairs: tuple[list, list]) -> None:
    cfg = parse_config({**TINY, "train": {**TINY["train"], "max_epochs": 30, "batches_per_epoch": 1,
                                          "patience": 1, "lr": 1e-9}})
    result = train_run(cfg, pairs[0][:4], pairs[1][:1], tmp_path / "r", progress=False)
    assert result.stopped_early and len(result.history) < 30


def test_lr_halves_on_a_plateau(tmp_path: Path, pairs: tuple[list, list]) -> None:
    cfg = parse_config({**TINY, "train": {**TINY["train"], "max_epochs": 30, "batches_per_epoch": 1,
                                          "patience": 3, "lr_patience": 1, "lr": 1e-9}})
    result = train_run(cfg, pairs[0][:4], pairs[1][:1], tmp_path / "r", progress=False)
    lrs = [h["lr"] for h in result.history]
    best = min(range(len(result.history)), key=lambda i: result.history[i]["val_loss"])
    assert result.stopped_early and lrs[0] == 1e-9
    assert lrs[-1] == pytest.approx(1e-9 * 0.5 ** (len(lrs) - 2 - best))  # halved after each epoch past the best


def test_bad_config_names_the_key() -> None:
    with pytest.raises(AnimafaceError, match="model.streaming.chanels"):
        parse_config({"model": {"streaming": {"chanels": 3}}})
    with pytest.raises(AnimafaceError, match="streaming model is causal"):
        parse_config({"model": {"arch": "streaming", "encoder": {"kind": "wav2vec2"}}})


def test_onnx_parity_offline_and_step(onnx_model: tuple[Path, dict]) -> None:
    path, report = onnx_model
    assert report["offline_max_abs_err"] <= 1e-4
    assert report["step_max_abs_err"] is not None and report["step_max_abs_err"] <= 1e-4
    assert path.with_name("m.step.onnx").is_file()


def test_streaming_step_by_step_equals_offline(onnx_model: tuple[Path, dict], pairs: tuple[list, list]) -> None:
    from animaface.controller.model.runtime import SpeechModel

    m = SpeechModel(onnx_model[0])
    assert m.meta.delay_frames == 2 and m.can_stream
    audio = pairs[1][0].audio
    offline = m.frames(audio)
    streamed = m.streamer().run(audio).values
    assert offline.shape == streamed.shape == (audio.size // 160, 52)
    assert np.abs(offline - streamed).max() <= 1e-4
    # the step API itself: frame from step k is frame k − delay of the offline output
    st = m.streamer()
    outs = [st.step(audio[k * 160:(k + 1) * 160]) for k in range(60)]
    assert st.frame_time_s(10) == pytest.approx(0.08)
    assert np.abs(outs[10] - offline[8]).max() <= 1e-4
    lat = m.latency(0.001)
    assert lat.total_s == pytest.approx(0.03 + 0.01 + 0.001 - 0.01)


@pytest.mark.parametrize("block", [2, 3])
def test_a_block_step_graph_streams_the_same_frames(run: tuple[Path, object], pairs: tuple[list, list],
                                                   tmp_path: Path, block: int) -> None:
    """Exported with --block-hops N, a model has a one-hop and an N-hop step graph sharing one
    state: pushed in chunks of any size (whole blocks through the N-hop graph, the rest hop by
    hop) or stepped hop by hop, the stream equals the offline frames."""
    from animaface.controller.model.runtime import SpeechModel
    from animaface.controller.model.train.export import export_run

    report = export_run(run[0], tmp_path / "b.onnx", block_hops=block)
    assert report["step_max_abs_err"] <= 1e-4
    assert [Path(f).name for f in report["step_models"]] == ["b.step.onnx", f"b.step{block}.onnx"]
    m = SpeechModel(tmp_path / "b.onnx")
    assert m.meta.block_hops == block
    audio = pairs[1][0].audio
    offline = m.frames(audio)
    assert np.abs(m.streamer().run(audio).values - offline).max() <= 1e-4
    st = m.streamer()
    got = np.concatenate([st.push(audio[i:i + 397]) for i in range(0, 397 * 12, 397)])  # 2.4 hops a push
    assert got.shape == (397 * 12 // 160, 52) and st.steps < got.shape[0]  # some calls ran a block
    assert np.abs(got[2:] - offline[: got.shape[0] - 2]).max() <= 1e-4  # delay 2: output frame i is frame i − 2
    with pytest.raises(AnimafaceError, match="block-hops 0: use 1 to 8"):
        export_run(run[0], tmp_path / "zero.onnx", block_hops=0)
    with pytest.raises(AnimafaceError, match="pending"):
        st.step(audio[:160])  # 124 samples wait in the push buffer: a hop now would skip them
    st = m.streamer()
    outs = [st.step(audio[k * 160:(k + 1) * 160]) for k in range(12)]
    assert np.abs(outs[10] - offline[8]).max() <= 1e-4
    assert m.latency(0.001, block).total_s == pytest.approx(0.03 + 0.01 * block + 0.001 - 0.01)
    export_run(run[0], tmp_path / "b.onnx", block_hops=1)  # again with one hop: the block graph goes
    assert sorted(f.name for f in tmp_path.glob("b.*")) == ["b.onnx", "b.step.onnx"]


def test_step_graph_front_end_equals_the_numpy_features(pairs: tuple[list, list]) -> None:
    """The torch/ONNX front end, hop by hop, gives controller.features' frames (the one definition)."""
    from animaface.controller.features import FeatureConfig, features, front_end_state
    from animaface.controller.model.train.frontend import FrontEndStep

    cfg = FeatureConfig()
    audio = np.concatenate([pairs[1][0].audio, np.zeros(3200, np.float32),
                            np.random.default_rng(1).normal(0, 0.02, 8000).astype(np.float32)])
    ref = features(audio, cfg)
    front = FrontEndStep(cfg)
    state = [torch.from_numpy(v) for v in front_end_state(cfg).values()]
    got = []
    with torch.no_grad():
        for k in range(ref.shape[0]):
            frame, *state = front(torch.from_numpy(audio[None, k * 160:(k + 1) * 160]), *state)
            got.append(frame[0].numpy())
    assert np.abs(np.stack(got) - ref).max() <= 1e-4


@pytest.mark.parametrize(("window", "n_fft"), [(400, 512), (320, 512), (401, 512), (256, 256)])
def test_split_dft_gives_the_power_spectrum_of_one_dft(window: int, n_fft: int) -> None:
    """The two-stage DFT of the step graph, squared and folded, equals |rfft|² through the filterbank."""
    from animaface.controller.features import FeatureConfig, LogMel
    from animaface.controller.model.train.frontend import SplitDFT

    mel = LogMel(FeatureConfig(window=window, n_fft=n_fft))
    dft = SplitDFT(mel.win.astype(np.float64), n_fft)
    x = np.random.default_rng(window).normal(size=(3, window)).astype(np.float32)
    with torch.no_grad():
        spec = dft(torch.from_numpy(x)).numpy()
    got = (spec * spec) @ dft.fold_filterbank(mel.fbT)
    ref = np.abs(np.fft.rfft(x * mel.win, n=n_fft)) ** 2 @ mel.fbT
    assert np.abs(got - ref).max() <= 1e-5 * np.abs(ref).max()


def test_vtlp_warps_the_mel_axis_by_the_drawn_factor() -> None:
    """Width 0 leaves features alone; a factor > 1 moves a spectral peak to higher bands, < 1 lower."""
    from animaface.controller.features import FeatureConfig, mel_centres_hz
    from animaface.controller.model.train.augment import MelWarp

    cfg = FeatureConfig()
    feats = torch.zeros(1, 4, cfg.n_mels)
    feats[:, :, 30] = 1.0
    assert MelWarp(cfg, 0.0, np.random.default_rng(0))(feats) is feats
    warp = MelWarp(cfg, 0.1, np.random.default_rng(0))
    centres = mel_centres_hz(cfg)
    for alpha in (0.9, 1.1):
        peak = int(np.argmin(np.abs(warp.source_bins(alpha) - 30)))  # the band that now reads bin 30
        assert centres[peak] == pytest.approx(centres[30] * alpha, rel=0.03)
        assert (peak > 30) == (alpha > 1)
    alpha = np.random.default_rng(0).uniform(0.9, 1.1)  # what the warp draws first with this seed
    out = warp(feats)
    assert out.shape == feats.shape
    assert int(out[0, 0].argmax()) == int(np.argmin(np.abs(warp.source_bins(alpha) - 30)))


def test_streamer_step_rejects_a_wrong_hop(onnx_model: tuple[Path, dict]) -> None:
    from animaface.controller.model.runtime import SpeechModel

    with pytest.raises(AnimafaceError, match="exactly 160 samples"):
        SpeechModel(onnx_model[0]).streamer().step(np.zeros(100, np.float32))
    with pytest.raises(AnimafaceError, match="mono samples"):
        SpeechModel(onnx_model[0]).streamer().push(np.zeros((2, 160), np.float32))


def test_a_model_file_of_another_format_says_to_export_again(onnx_model: tuple[Path, dict], tmp_path: Path) -> None:
    import json

    import onnx
    from animaface.controller.model.meta import META_KEY
    from animaface.controller.model.runtime import SpeechModel

    model = onnx.load(str(onnx_model[0]))
    entry = next(p for p in model.metadata_props if p.key == META_KEY)
    entry.value = json.dumps({**json.loads(entry.value), "format_version": 1})
    onnx.save(model, str(tmp_path / "old.onnx"))
    with pytest.raises(AnimafaceError, match="model format 1.*export the run again"):
        SpeechModel(tmp_path / "old.onnx")


def test_runtime_never_imports_torch(onnx_model: tuple[Path, dict], tmp_path: Path) -> None:
    code = (
        "import sys, numpy as np\n"
        "from animaface.controller.model.runtime import SpeechModel, infer\n"
        "import animaface.controller.model.evaluate, animaface.controller.model.bench\n"
        "import animaface.controller.model.cli, animaface.controller.model.train.config\n"
        f"m = SpeechModel({str(onnx_model[0])!r})\n"
        "a = (np.random.default_rng(0).normal(0, 0.1, 16000)).astype(np.float32)\n"
        "t = infer(a, m); s = infer(a, m, streaming=True)\n"
        "assert t.n_frames == 100 and s.n_frames == 100\n"
        "from animaface.controller.model.evaluate import evaluate\n"
        "from animaface.controller.model.pairs import synthetic_utterances\n"
        f"evaluate({str(onnx_model[0])!r}, synthetic_utterances(1), streaming=True)\n"
        "print('torch' in sys.modules)\n"
    )
    res = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert res.returncode == 0, res.stderr
    assert res.stdout.strip() == "False"


def test_infer_command_writes_csv_and_livelink(onnx_model: tuple[Path, dict], tmp_path: Path,
                                               pairs: tuple[list, list]) -> None:
    import soundfile as sf
    from animaface.controller.trackio import read_track

    audio = pairs[1][1].audio
    wav, flac = tmp_path / "speech.wav", tmp_path / "speech.flac"
    sf.write(wav, audio, 16000)
    sf.write(flac, np.stack([audio, audio], 1), 44100)  # stereo, another rate: load_audio handles it
    cmd = [sys.executable, "-m", "animaface.sim", "infer"]
    res = subprocess.run([*cmd, str(wav), "--out", str(tmp_path / "p.csv"), "--model", str(onnx_model[0])],
                         capture_output=True, text=True, timeout=60)
    assert res.returncode == 0, res.stderr
    track = read_track(tmp_path / "p.csv")
    assert track.n_frames == audio.size // 160 and track.fps == pytest.approx(100.0)
    assert (tmp_path / "p.csv").read_text().startswith("time,eyeBlinkLeft")
    res = subprocess.run([*cmd, str(flac), "--out", str(tmp_path / "p_ll.csv"), "--model", str(onnx_model[0]),
                          "--format", "livelink", "--streaming"], capture_output=True, text=True, timeout=60)
    assert res.returncode == 0, res.stderr
    assert (tmp_path / "p_ll.csv").read_text().startswith("Timecode,BlendShapeCount,EyeBlinkLeft")
    res = subprocess.run([*cmd, str(tmp_path / "nothing.wav"), "--out", str(tmp_path / "x.csv"),
                          "--model", str(onnx_model[0])], capture_output=True, text=True, timeout=60)
    assert res.returncode == 2 and "audio file not found" in res.stderr and "Traceback" not in res.stderr


def test_export_folds_the_closure_decision_into_the_graphs(run: tuple[Path, object], onnx_model: tuple[Path, dict],
                                                           tmp_path: Path) -> None:
    """The default export's mouthClose is the net's own put through closure.EXPORTED (the jaw and
    every other shape the same), offline and streaming; a run-time decision goes on top."""
    from animaface.controller.model.closure import EXPORTED, ClosureDecision
    from animaface.controller.model.runtime import SpeechModel
    from animaface.controller.model.train.export import export_run

    export_run(run[0], tmp_path / "own.onnx", block_hops=1, closure=ClosureDecision(1.0, 0.0))
    audio = synthetic_utterances(1, TEST_VOICES, seed=9)[0].audio
    own, folded = SpeechModel(tmp_path / "own.onnx"), SpeechModel(onnx_model[0])
    assert folded.meta.info["closure_decision"] == {"gain": EXPORTED.gain, "bias": EXPORTED.bias, "folded": True}
    mine = own.frames(audio)
    assert np.allclose(folded.frames(audio), EXPORTED.apply(mine.copy()), atol=2e-5)
    assert not np.allclose(folded.frames(audio), mine, atol=1e-3)
    assert np.allclose(folded.streamer().run(audio).values, EXPORTED.apply(own.streamer().run(audio).values),
                       atol=2e-5)
    twice = SpeechModel(tmp_path / "own.onnx", closure=EXPORTED)
    assert np.allclose(twice.frames(audio), folded.frames(audio), atol=2e-5)
    assert np.allclose(twice.streamer().run(audio).values, folded.streamer().run(audio).values, atol=2e-5)


def test_targets_are_delayed_by_lookahead_minus_lead(pairs: tuple[list, list]) -> None:
    from animaface.controller.features import FeatureConfig
    from animaface.controller.model.train.data import aligned_targets, prepare

    ex = prepare(pairs[1][:1], FeatureConfig(), pad_frames=2, styles={})[0]
    assert ex.n_in == ex.targets.shape[0] + 2  # the audio is padded with two hops of silence, as at run time
    tgt, ok, phones = aligned_targets(ex, 0, ex.n_in, delay=2)  # lookahead 3, lead 1
    assert not ok[:2].any() and ok[2:].all()
    assert np.array_equal(tgt[2:], ex.targets)
    assert np.array_equal(phones[2:], ex.phones) and (phones[:2] == -1).all()
    tgt, ok, phones = aligned_targets(ex, 0, 50, delay=-3)  # lead beyond lookahead: output j is frame j + 3
    assert np.array_equal(tgt[:50], ex.targets[3:53]) and ok.all()
    assert np.array_equal(phones, ex.phones[3:53])


def test_each_frame_carries_the_phone_it_falls_in() -> None:
    from animaface.controller.data.phonemes import ARPABET
    from animaface.controller.model.train.data import frame_phones

    got = frame_phones((("_", 0.0, 0.03), ("m", 0.03, 0.075), ("AA", 0.075, 0.1), ("a", 0.1, 0.12)), 14)
    sil, m, aa = ARPABET.index("SIL"), ARPABET.index("M"), ARPABET.index("AA")
    # frame k is at k·10 ms: 0–2 silence, 3–7 /m/ (7.5 ms past frame 7's time), 8–9 /AA/; 'a' is no ARPAbet
    assert got.tolist() == [sil] * 3 + [m] * 5 + [aa] * 2 + [-1] * 4
    assert (frame_phones(None, 5) == -1).all()


def test_bench_reports_the_targets_figures(onnx_model: tuple[Path, dict], tmp_path: Path) -> None:
    from animaface.controller.model.bench import bench_infer

    report = bench_infer(onnx_model[0], seconds=2.0, paper=False)
    m = report["model"]
    for key in ("parameters", "file_bytes", "offline_audio_s_per_s", "streaming_x_realtime", "call_ms_p50",
                "call_ms_p99", "algorithmic_latency_ms", "peak_rss_mb"):
        assert m[key] > 0, key
    assert m["hops_per_call"] == 1 and "one_hop_per_call" not in m
    assert m["algorithmic_latency_ms"] == pytest.approx(30 + 10 - 10 + m["call_ms_p99"], abs=1e-6)
    assert "paper_transformer" not in report


def test_bench_times_a_transformer_config(tmp_path: Path) -> None:
    pytest.importorskip("torchaudio")
    from animaface.controller.model.train.bench_torch import measure_transformer

    cfg = tmp_path / "tiny.yaml"
    cfg.write_text("model: {arch: transformer, encoder: {kind: wav2vec2, preset: tiny},\n"
                   "        transformer: {d_model: 16, heads: 2, ff: 32}}\n")
    out = measure_transformer(0.5, str(cfg))
    assert out["parameters"] > 0 and out["offline_audio_s_per_s"] > 0 and out["streaming"] is None
