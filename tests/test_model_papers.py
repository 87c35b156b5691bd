"""The papers' architectures at test size: FeedForward and Seq2seq (speaker-agnostic paper), the cross-modal
transformer with wav2vec 2.0 (tiny, random-initialised: no hub here) and the vertex loss (first)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

torch = pytest.importorskip("torch")

from animaface.controller.errors import AnimafaceError  # noqa: E402
from animaface.controller.model.basis import procedural_basis  # noqa: E402
from animaface.controller.model.pairs import TEST_VOICES, TRAIN_VOICES, synthetic_utterances  # noqa: E402
from animaface.controller.model.train.config import load_config, parse_config, shipped_configs  # noqa: E402
from animaface.controller.model.train.losses import ApertureTransform, BlendshapeVertexLoss, VertexTransform  # noqa: E402
from animaface.controller.model.train.nets import build_net, count_parameters  # noqa: E402
from animaface.controller.model.train.train import train_run  # noqa: E402

TRAIN = {"max_epochs": 4, "batch_size": 4, "crop_frames": 80, "threads": 1, "lr": 3e-3, "batches_per_epoch": 6,
         "patience": 10}
TINY_W2V = {"kind": "wav2vec2", "preset": "tiny", "freeze": "none"}


@pytest.fixture(scope="module", autouse=True)
def _one_thread() -> None:
    torch.set_num_threads(1)
    torch.manual_seed(0)


@pytest.fixture(scope="module")
def pairs() -> tuple[list, list]:
    return synthetic_utterances(6, TRAIN_VOICES, seed=5), synthetic_utterances(1, TEST_VOICES, seed=6)


def _train(tmp_path: Path, pairs: tuple[list, list], model: dict, loss: dict | None = None) -> list[float]:
    cfg = parse_config({"model": model, "train": TRAIN, **({"loss": loss} if loss else {})})
    result = train_run(cfg, pairs[0], pairs[1], tmp_path / "run", progress=False)
    return [h["train_loss"] for h in result.history]


def test_shipped_configs_all_validate() -> None:
    names = set(shipped_configs())
    assert {"streaming", "feedforward", "feedforward_w2v", "seq2seq", "seq2seq_w2v", "transformer",
            "transformer_mel"} <= names
    paper = load_config("transformer")
    assert paper.loss.blendshape_weight == 0.01 and paper.loss.vertex_weight == 1.0
    assert paper.train.lr == 1e-4 and paper.train.batch_size == 1 and paper.model.encoder.kind == "wav2vec2"
    assert load_config("feedforward").train.lr == 1e-3
    with pytest.raises(AnimafaceError, match="neither a config file nor a shipped config"):
        load_config("nonesuch")


def test_feedforward_trains_exports_and_is_offline_only(tmp_path: Path, pairs: tuple[list, list]) -> None:
    from animaface.controller.model.runtime import SpeechModel
    from animaface.controller.model.train.export import export_run

    model = {"arch": "feedforward", "feedforward": {"past_frames": 5, "future_frames": 3, "hidden": 16, "mlp": 16}}
    losses = _train(tmp_path, pairs, model)
    assert losses[-1] < losses[0]
    report = export_run(tmp_path / "run", tmp_path / "ff.onnx")
    assert report["offline_max_abs_err"] <= 1e-4 and report["step_models"] == []
    m = SpeechModel(tmp_path / "ff.onnx")
    assert m.offline(pairs[1][0].audio).n_frames == pairs[1][0].n_frames
    with pytest.raises(AnimafaceError, match="no streaming step graph"):
        m.streamer()


def test_feedforward_window_is_bounded() -> None:
    cfg = parse_config({"model": {"arch": "feedforward", "feedforward": {"past_frames": 4, "future_frames": 2,
                                                                          "hidden": 8, "mlp": 8}}}).model
    net = build_net(cfg, 80).eval()
    x = torch.randn(1, 40, 80)
    y = net(x)
    x2 = x.clone()
    x2[:, 30:] += 5.0  # changing frames ≥ 30 may change outputs 28… only
    y2 = net(x2)
    changed = (y - y2).abs().amax(dim=-1)[0] > 1e-6
    assert not changed[:28].any() and changed[28:].all()


def test_seq2seq_trains_and_is_not_exported(tmp_path: Path, pairs: tuple[list, list]) -> None:
    from animaface.controller.model.train.export import export_run
    from animaface.controller.model.train.predict import run_predictor

    losses = _train(tmp_path, pairs, {"arch": "seq2seq", "seq2seq": {"hidden": 16, "attention_window": 20}})
    assert losses[-1] < losses[0]
    with pytest.raises(AnimafaceError, match="not exported to ONNX"):
        export_run(tmp_path / "run", tmp_path / "s2s.onnx")
    pred = run_predictor(tmp_path / "run")(pairs[1][0])
    assert pred.shape == (pairs[1][0].n_frames, 52) and 0 <= pred.min() and pred.max() <= 1


def test_transformer_is_causal_and_teacher_forcing_matches_generation() -> None:
    cfg = parse_config({"model": {"arch": "transformer", "transformer": {"d_model": 16, "heads": 2, "ff": 32,
                                                                          "align_window": 3}}}).model
    net = build_net(cfg, 80).eval()
    feats = torch.randn(2, 30, 80)
    style = torch.tensor([0, 3])
    with torch.no_grad():
        gen = net(feats, 30, None, style)
        memory = net.audio_proj(net.encoder(feats, 30))
        prev = torch.cat([torch.zeros(2, 1, 52), gen[:, :-1]], dim=1)
        forced = net._decode(prev, memory, style)
        assert torch.allclose(gen, forced, atol=1e-5)
        other = net(feats, 30, None, torch.tensor([1, 3]))
    assert not torch.allclose(gen[0], other[0]) and torch.allclose(gen[1], other[1])  # the style matters


def test_transformer_trains_with_the_papers_vertex_loss(tmp_path: Path, pairs: tuple[list, list]) -> None:
    model = {"arch": "transformer", "transformer": {"d_model": 16, "heads": 2, "ff": 32}}
    losses = _train(tmp_path, pairs, model, {"blendshape_weight": 0.01, "vertex_weight": 1.0})
    assert losses[-1] < losses[0]
    rows = (tmp_path / "run" / "log.csv").read_text().splitlines()
    assert float(rows[1].split(",")[3]) > 0  # the vertex term is logged


def test_vertex_transform_matches_the_numpy_basis() -> None:
    b = procedural_basis()
    w = np.random.default_rng(2).random((5, 52)).astype(np.float32)
    v = VertexTransform(b)(torch.from_numpy(w)).numpy().reshape(5, -1, 3)
    assert np.allclose(v, b.vertices(w), atol=1e-3)
    loss = BlendshapeVertexLoss(0.01, 1.0, b)
    pred, tgt = torch.from_numpy(w)[None], torch.zeros(1, 5, 52)
    total, (bs, vert, *_) = loss(pred, tgt, torch.ones(1, 5))
    assert float(total) == pytest.approx(0.01 * float(bs) + float(vert), rel=1e-5) and float(vert) > float(bs)


def test_aperture_loss_sees_the_lip_gap_and_boosts_closures() -> None:
    from animaface.controller.arkit import ARKIT_INDEX

    b = procedural_basis()
    w = np.random.default_rng(3).random((6, 52)).astype(np.float32) * 0.3
    gap = ApertureTransform(b)(torch.from_numpy(w)).numpy()
    assert np.allclose(gap, b.aperture_mm(w), atol=1e-3)
    # reference: lips shut (jaw 0.2 cancelled by mouthClose) on frames 0-2, open on 3-5
    ref = torch.zeros(1, 6, 52)
    ref[0, :, ARKIT_INDEX["jawOpen"]] = 0.2
    ref[0, :3, ARKIT_INDEX["mouthClose"]] = 0.2
    pred = ref.clone()
    pred[0, :, ARKIT_INDEX["mouthClose"]] = 0.1  # 3.7 mm too open on closed frames, too shut on open ones
    mask = torch.ones(1, 6)
    _, (_, _, plain, _) = BlendshapeVertexLoss(1.0, 0.0, b, aperture_weight=1.0)(pred, ref, mask)
    _, (_, _, boosted, _) = BlendshapeVertexLoss(1.0, 0.0, b, aperture_weight=1.0, closed_boost=5.0)(pred, ref, mask)
    assert float(plain) == pytest.approx(3.697 ** 2, rel=0.01)
    assert float(boosted) == pytest.approx(3.697 ** 2 * (3 * 5 + 3) / 6, rel=0.01)


def test_closure_loss_is_the_cross_entropy_of_the_closure_share_where_the_jaw_parts_the_lips() -> None:
    from animaface.controller.arkit import ARKIT_INDEX

    jaw, close = ARKIT_INDEX["jawOpen"], ARKIT_INDEX["mouthClose"]
    b = procedural_basis()
    # reference: jaw 0.2 with lips shut (frames 0-1) and open (2-3), then a shut jaw (4-5) that
    # parts nothing and is left out
    ref = torch.zeros(1, 6, 52)
    ref[0, :4, jaw] = 0.2
    ref[0, :2, close] = 0.2
    pred = torch.zeros(1, 6, 52)
    pred[0, :, jaw] = 0.1
    pred[0, :, close] = torch.tensor([0.08, 0.05, 0.05, 0.02, 0.09, 0.09])  # shares .8 .5 .5 .2 (.9 .9)
    loss = BlendshapeVertexLoss(1.0, 0.0, b, closure_weight=2.0)
    total, (bs, _, ap, closure) = loss(pred, ref, torch.ones(1, 6))
    expected = -(np.log(0.8) + np.log(0.5) + np.log(0.5) + np.log(0.8)) / 4
    assert float(closure) == pytest.approx(expected, rel=1e-4) and float(ap) == 0.0
    assert float(total) == pytest.approx(float(bs) + 2.0 * expected, rel=1e-4)
    pred.requires_grad_(True)
    BlendshapeVertexLoss(0.0, 0.0, b, closure_weight=1.0)(pred, ref, torch.ones(1, 6))[0].backward()
    assert torch.all(pred.grad[0, 4:] == 0) and torch.all(pred.grad[0, :4, close] != 0)  # the frames whose jaw parts nothing teach nothing


def test_close_from_jaw_output_shuts_the_lips_when_sure() -> None:
    from animaface.controller.arkit import ARKIT_INDEX
    from animaface.controller.model.train.nets import CloseFromJaw

    jaw, close = ARKIT_INDEX["jawOpen"], ARKIT_INDEX["mouthClose"]
    y = torch.rand(4, 10, 52)
    out = CloseFromJaw()(y)
    assert torch.allclose(out[..., close], y[..., close] * y[..., jaw])
    keep = [i for i in range(52) if i != close]
    assert torch.equal(out[..., keep], y[..., keep])
    sure = torch.zeros(10, 52)
    sure[:, jaw] = torch.linspace(0.05, 1.0, 10)
    sure[:, close] = 1.0  # a sure closure: the lips meet however far the jaw is open
    assert np.abs(procedural_basis().aperture_mm(CloseFromJaw()(sure).numpy())).max() < 1e-3


def test_wav2vec2_tiny_random_encoder_and_local_checkpoint(tmp_path: Path) -> None:
    pytest.importorskip("torchaudio")
    cfg = parse_config({"model": {"arch": "transformer", "encoder": TINY_W2V,
                                  "transformer": {"d_model": 16, "heads": 2, "ff": 32}}}).model
    net = build_net(cfg, 80).eval()
    assert net.input_kind == "audio" and count_parameters(net) < 100_000
    audio = torch.randn(1, 100 * 160) * 0.1
    with torch.no_grad():
        y = net(audio, 100)
    assert y.shape == (1, 100, 52)
    ckpt = tmp_path / "w2v.pt"
    torch.save(net.encoder.model.state_dict(), ckpt)
    loaded = build_net(parse_config({"model": {"arch": "transformer", "encoder": {**TINY_W2V, "checkpoint": str(ckpt),
                                                                                   "freeze": "all"},
                                               "transformer": {"d_model": 16, "heads": 2, "ff": 32}}}).model, 80)
    for a, b in zip(net.encoder.model.state_dict().values(), loaded.encoder.model.state_dict().values()):
        assert torch.equal(a, b)
    assert not any(p.requires_grad for p in loaded.encoder.parameters())
    bigger = {**TINY_W2V, "overrides": {"encoder_embed_dim": 48}, "checkpoint": str(ckpt)}
    with pytest.raises(AnimafaceError, match="does not fit the configured wav2vec 2.0"):
        build_net(parse_config({"model": {"arch": "feedforward", "encoder": bigger}}).model, 80)
    with pytest.raises(AnimafaceError, match="checkpoint not found"):
        build_net(parse_config({"model": {"arch": "feedforward",
                                          "encoder": {**TINY_W2V, "checkpoint": str(tmp_path / "no.pt")}}}).model, 80)


def test_wav2vec2_feedforward_trains_on_audio(tmp_path: Path, pairs: tuple[list, list]) -> None:
    pytest.importorskip("torchaudio")
    model = {"arch": "feedforward", "encoder": TINY_W2V,
             "feedforward": {"past_frames": 3, "future_frames": 2, "hidden": 16, "mlp": 16}}
    losses = _train(tmp_path, pairs, model)
    assert losses[-1] < losses[0]
