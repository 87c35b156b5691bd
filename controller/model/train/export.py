"""ONNX export: the offline graph (features (1, T, n_mels) → weights (1, T, 52)) and, for the
streaming model, the step graph (one hop of samples + state in → one frame of weights + state
out; the front end is inside it, controller/model/train/frontend.py), with the model's metadata
inside, and a parity check of both against torch (max abs error ≤ 1e-4).

The autoregressive nets (Seq2seq, the cross-modal transformer) and wav2vec 2.0 input are not
exported: they are evaluated from their run folder with torch (`evaluate --model RUN`).
"""

from __future__ import annotations

import copy
import logging
import warnings
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import torch
from animaface.controller.arkit import ARKIT_INDEX, ARKIT_NAMES
from animaface.controller.errors import AnimafaceError
from animaface.controller.features import FRONT_END_STATES, FeatureConfig, features, front_end_state
from animaface.controller.model.closure import EXPORTED, ClosureDecision
from animaface.controller.model.meta import META_KEY, ModelMeta, StateSpec, step_hops, step_path
from animaface.controller.model.pairs import TEST_VOICES, synthetic_utterance
from animaface.controller.model.train.frontend import FrontEndStep
from animaface.controller.model.train.nets import count_parameters, has_closure_head
from animaface.controller.model.train.train import LoadedRun, load_run
from torch import nn

_CLOSE = ARKIT_INDEX["mouthClose"]
log = logging.getLogger(__name__)

OPSET = 17
PARITY_TOL = 1e-4
#: Hops per streaming step call by default: a two-hop call costs ~1.35 one-hop calls here, for
#: 10 ms more latency (docs/model.md, Benchmark); 1 gives the lowest latency.
DEFAULT_BLOCK_HOPS = 2


@dataclass
class ExportReport:
    model: str
    step_models: list[str]  # the one-hop step graph, then the block one if any; none for offline-only nets
    offline_max_abs_err: float
    step_max_abs_err: float | None
    parameters: int
    bytes: int


class _Offline(nn.Module):
    def __init__(self, net: nn.Module) -> None:
        super().__init__()
        self.net = net

    def forward(self, feats: torch.Tensor) -> torch.Tensor:
        return self.net(feats, None)


class _Step(nn.Module):
    """Front end + net, `block` hops per call: (hop (1, block·hop), samples, norm_mean, norm_peak,
    *net state) → (weights (block, 52), *new state)."""

    def __init__(self, net: nn.Module, cfg: FeatureConfig, block: int = 1) -> None:
        super().__init__()
        self.front, self.net, self.front_cfg, self.block = FrontEndStep(cfg, block), net, cfg, block

    def forward(self, hop: torch.Tensor, *state: torch.Tensor) -> tuple[torch.Tensor, ...]:
        n = len(FRONT_END_STATES)
        frames, *front = self.front(hop, *state[:n])
        y, *net_state = self.net.step(frames, *state[n:])
        return (y if self.block == 1 else y[0], *front, *net_state)

    def initial_state(self) -> dict[str, torch.Tensor]:
        front = {k: torch.from_numpy(v) for k, v in front_end_state(self.front_cfg).items()}
        return {**front, **dict(zip(self.net.state_names(), self.net.initial_state(1)))}


def _export(module: nn.Module, args: tuple[torch.Tensor, ...], path: Path, inputs: list[str], outputs: list[str],
            dynamic: dict[str, dict[int, str]] | None) -> None:
    module.eval()  # the exporter restores the wrapper's mode afterwards, children included: make it eval
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # the TorchScript exporter's deprecation and batch-size notes
        torch.onnx.export(module, args, str(path), input_names=inputs, output_names=outputs,
                          dynamic_axes=dynamic, opset_version=OPSET, dynamo=False)
    module.eval()


def _stamp(path: Path, meta: ModelMeta) -> None:
    import onnx

    model = onnx.load(str(path))
    entry = model.metadata_props.add()
    entry.key, entry.value = META_KEY, meta.to_json()
    onnx.checker.check_model(model)
    onnx.save(model, str(path))


def _session(path: Path):  # noqa: ANN202 - onnxruntime type
    import onnxruntime as ort

    opts = ort.SessionOptions()
    opts.intra_op_num_threads = 1
    opts.inter_op_num_threads = 1
    return ort.InferenceSession(str(path), opts, providers=["CPUExecutionProvider"])


def _probe_audio() -> np.ndarray:
    """Realistic audio for the parity check: 2.5 s of a held-out toy voice, then 0.4 s of noise."""
    u = synthetic_utterance(TEST_VOICES[0], 7)
    noise = np.random.default_rng(0).normal(0, 0.05, 6400).astype(np.float32)
    return np.concatenate([u.audio[:40000], noise])


def _probe_features(audio: np.ndarray, cfg: FeatureConfig) -> np.ndarray:
    """The probe's features plus random frames (the offline graph sees inputs beyond speech too)."""
    f = features(audio, cfg)
    rng = np.random.default_rng(0)
    return np.concatenate([f, rng.normal(0, 1, (40, f.shape[1])).astype(np.float32)])[None]


def fold_closure(net: nn.Module, decision: ClosureDecision) -> nn.Module:
    """A copy of `net` whose closure share is σ(gain · (logit − bias)) of the net's: for a closure-head
    net the share is σ(the head's mouthClose row), so the decision is that row times the gain,
    its bias shifted. Nets without the closure head are returned as they are."""
    if decision.is_identity or not has_closure_head(net):
        return net
    folded = copy.deepcopy(net)
    with torch.no_grad():
        folded.head.weight[_CLOSE] *= decision.gain
        folded.head.bias[_CLOSE] = decision.gain * (folded.head.bias[_CLOSE] - decision.bias)
    return folded


def export_loaded(loaded: LoadedRun, out: str | Path, check: bool = True,
                  block_hops: int = DEFAULT_BLOCK_HOPS, closure: ClosureDecision = EXPORTED) -> ExportReport:
    """Write `out` (offline graph) and, for streaming nets, its step graphs beside it: `.step.onnx`
    (one hop per call) and, for block_hops N > 1, `.stepN.onnx` (N hops per call); the closure
    decision folded in (controller/model/closure.py)."""
    if not 1 <= block_hops <= 8:
        raise AnimafaceError(f"--block-hops {block_hops}: use 1 to 8 hops per streaming step")
    cfg = loaded.config
    net = fold_closure(loaded.net, closure)
    if net.input_kind != "mel" or cfg.model.arch in ("seq2seq", "transformer"):
        raise AnimafaceError(f"{cfg.model.arch} with {cfg.model.encoder.kind} input is not exported to ONNX "
                             "(autoregressive or wav2vec 2.0): evaluate its run folder directly")
    path = Path(out)
    path.parent.mkdir(parents=True, exist_ok=True)
    net.eval()
    audio = _probe_audio()
    feats = torch.from_numpy(_probe_features(audio, loaded.features))
    _export(_Offline(net), (feats,), path, ["features"], ["weights"],
            {"features": {1: "frames"}, "weights": {1: "frames"}})
    states: tuple[StateSpec, ...] = ()
    step_files: list[Path] = []
    if getattr(net, "streamable", False):
        for hops in step_hops(block_hops):
            step = _Step(net, loaded.features, hops)
            init = step.initial_state()
            states = tuple(StateSpec(n, tuple(int(d) for d in s.shape)) for n, s in init.items())
            step_files.append(step_path(path, hops))
            _export(step, (torch.zeros(1, hops * loaded.features.hop), *init.values()), step_files[-1],
                    ["hop", *init], ["weights", *(n + "_out" for n in init)], None)
    meta = ModelMeta(arch=cfg.model.arch, names=ARKIT_NAMES, features=loaded.features, input_kind="mel",
                     lookahead_frames=int(net.lookahead_frames), lead_frames=cfg.model.lead_frames,
                     delay_frames=int(net.delay_frames), parameters=count_parameters(net), states=states,
                     block_hops=block_hops if step_files else 1,
                     info={"config": cfg.model_dump(mode="json"), "run": loaded.info,
                           "closure_decision": {"gain": closure.gain, "bias": closure.bias,
                                                "folded": net is not loaded.net}})
    for f in (path, *step_files):
        _stamp(f, meta)
    for stale in path.parent.glob(f"{path.stem}.step*.onnx"):  # another block size's graph from before
        if stale not in step_files:
            stale.unlink()
    off_err = step_err = None
    if check:
        off_err, step_err = parity(net, loaded.features, path, feats.numpy(), audio, meta.block_hops)
        log.info("parity: offline %.2e, step %s", off_err, step_err)
        worst = max(off_err, step_err or 0.0)
        if worst > PARITY_TOL:
            raise AnimafaceError(f"ONNX parity check failed: max abs error {worst:.2e} > {PARITY_TOL:g}")
    size = sum(f.stat().st_size for f in (path, *step_files))
    return ExportReport(str(path), [str(f) for f in step_files], float(off_err or 0.0),
                        step_err, count_parameters(net), size)


def parity(net: nn.Module, cfg: FeatureConfig, path: str | Path, feats: np.ndarray, audio: np.ndarray,
           block: int = 1) -> tuple[float, float | None]:
    """Max abs difference torch vs onnxruntime: the offline graph on `feats` (1, T, F); each step
    graph (one hop, and `block` hops if > 1) on `audio`, against torch's step and against the
    offline net on `audio`'s numpy features (so the graph's own front end is checked too)."""
    net.eval()
    with torch.no_grad():
        ref = net(torch.from_numpy(feats), None).numpy()
    sess = _session(Path(path))
    off = float(np.abs(sess.run(None, {"features": feats})[0] - ref).max())
    if not getattr(net, "streamable", False):
        return off, None
    worst = 0.0
    for hops in step_hops(block):
        worst = max(worst, _step_parity(net, cfg, step_path(path, hops), ref, audio, hops))
    return off, worst


def _step_parity(net: nn.Module, cfg: FeatureConfig, path: Path, ref: np.ndarray, audio: np.ndarray,
                 hops: int) -> float:
    step_sess = _session(path)
    step = _Step(net, cfg, hops).eval()
    init = step.initial_state()
    names, tstate = list(init), list(init.values())
    state = {n: s.numpy() for n, s in init.items()}
    n = hops * cfg.hop
    worst = 0.0
    with torch.no_grad():
        for k in range(audio.size // n):
            x = audio[None, k * n:(k + 1) * n].astype(np.float32)
            outs = step_sess.run(None, {"hop": x, **state})
            y, *tstate = step(torch.from_numpy(x), *tstate)
            worst = max(worst, float(np.abs(outs[0] - y.numpy()).max()),
                        float(np.abs(outs[0] - ref[0, k * hops:(k + 1) * hops]).max()))
            state = dict(zip(names, outs[1:]))
    return worst


def export_run(run_dir: str | Path, out: str | Path, check: bool = True,
               block_hops: int = DEFAULT_BLOCK_HOPS, closure: ClosureDecision = EXPORTED) -> dict[str, object]:
    """`animaface export`: the best checkpoint of a run → ONNX file(s), parity-checked."""
    return asdict(export_loaded(load_run(run_dir), out, check, block_hops, closure))
