"""ONNX export: the offline graph (features (1, T, n_mels) → weights (1, T, 52)) and, for the
streaming model, the step graph (one frame + state in → one frame of weights + state out), with
the model's metadata inside, and a parity check of both against torch (max abs error ≤ 1e-4).

The autoregressive nets (Seq2seq, the cross-modal transformer) and wav2vec 2.0 input are not
exported: they are evaluated from their run folder with torch (`evaluate --model RUN`).
"""

from __future__ import annotations

import logging
import warnings
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import torch
from animaface.controller.arkit import ARKIT_NAMES
from animaface.controller.errors import AnimafaceError
from animaface.controller.model.meta import META_KEY, ModelMeta, StateSpec, step_path
from animaface.controller.model.pairs import TEST_VOICES, synthetic_utterance
from animaface.controller.model.train.nets import count_parameters
from animaface.controller.model.train.train import LoadedRun, load_run
from torch import nn

log = logging.getLogger(__name__)

OPSET = 17
PARITY_TOL = 1e-4


@dataclass
class ExportReport:
    model: str
    step_model: str | None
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
    def __init__(self, net: nn.Module) -> None:
        super().__init__()
        self.net = net

    def forward(self, frame: torch.Tensor, *state: torch.Tensor) -> tuple[torch.Tensor, ...]:
        return self.net.step(frame, *state)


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


def _probe_features(loaded: LoadedRun) -> np.ndarray:
    """Realistic features for the parity check: a held-out toy utterance plus random frames."""
    from animaface.controller.features import features

    u = synthetic_utterance(TEST_VOICES[0], 7)
    f = features(u.audio, loaded.features)[:250]
    rng = np.random.default_rng(0)
    return np.concatenate([f, rng.normal(0, 1, (40, f.shape[1])).astype(np.float32)])[None]


def export_loaded(loaded: LoadedRun, out: str | Path, check: bool = True) -> ExportReport:
    """Write `out` (offline graph) and, for streaming nets, `out` with `.step.onnx` (step graph)."""
    net, cfg = loaded.net, loaded.config
    if net.input_kind != "mel" or cfg.model.arch in ("seq2seq", "transformer"):
        raise AnimafaceError(f"{cfg.model.arch} with {cfg.model.encoder.kind} input is not exported to ONNX "
                             "(autoregressive or wav2vec 2.0): evaluate its run folder directly")
    path = Path(out)
    path.parent.mkdir(parents=True, exist_ok=True)
    net.eval()
    n_mels = loaded.features.n_mels
    feats = torch.from_numpy(_probe_features(loaded))
    _export(_Offline(net), (feats,), path, ["features"], ["weights"],
            {"features": {1: "frames"}, "weights": {1: "frames"}})
    states: tuple[StateSpec, ...] = ()
    step_file = None
    if getattr(net, "streamable", False):
        init = net.initial_state(1)
        names = net.state_names()
        states = tuple(StateSpec(n, tuple(int(d) for d in s.shape)) for n, s in zip(names, init))
        step_file = step_path(path)
        _export(_Step(net), (torch.zeros(1, n_mels), *init), step_file, ["frame", *names],
                ["weights", *(n + "_out" for n in names)], None)
    meta = ModelMeta(arch=cfg.model.arch, names=ARKIT_NAMES, features=loaded.features, input_kind="mel",
                     lookahead_frames=int(net.lookahead_frames), lead_frames=cfg.model.lead_frames,
                     delay_frames=int(net.delay_frames), parameters=count_parameters(net), states=states,
                     info={"config": cfg.model_dump(mode="json"), "run": loaded.info})
    _stamp(path, meta)
    if step_file is not None:
        _stamp(step_file, meta)
    off_err = step_err = None
    if check:
        off_err, step_err = parity(net, path, feats.numpy())
        log.info("parity: offline %.2e, step %s", off_err, step_err)
        worst = max(off_err, step_err or 0.0)
        if worst > PARITY_TOL:
            raise AnimafaceError(f"ONNX parity check failed: max abs error {worst:.2e} > {PARITY_TOL:g}")
    size = path.stat().st_size + (step_file.stat().st_size if step_file else 0)
    return ExportReport(str(path), str(step_file) if step_file else None, float(off_err or 0.0),
                        step_err, count_parameters(net), size)


def parity(net: nn.Module, path: str | Path, feats: np.ndarray) -> tuple[float, float | None]:
    """Max abs difference torch vs onnxruntime: offline graph on `feats` (1, T, F), step graph frame by frame."""
    net.eval()
    with torch.no_grad():
        ref = net(torch.from_numpy(feats), None).numpy()
    sess = _session(Path(path))
    off = float(np.abs(sess.run(None, {"features": feats})[0] - ref).max())
    if not getattr(net, "streamable", False):
        return off, None
    step_sess = _session(step_path(path))
    names = net.state_names()
    state = {n: s.numpy() for n, s in zip(names, net.initial_state(1))}
    worst = 0.0
    tstate = net.initial_state(1)
    with torch.no_grad():
        for k in range(feats.shape[1]):
            frame = feats[:, k]
            outs = step_sess.run(None, {"frame": frame, **state})
            y, *tstate = net.step(torch.from_numpy(frame), *tstate)
            worst = max(worst, float(np.abs(outs[0] - y.numpy()).max()), float(np.abs(outs[0] - ref[:, k]).max()))
            state = dict(zip(names, outs[1:]))
    return off, worst


def export_run(run_dir: str | Path, out: str | Path, check: bool = True) -> dict[str, object]:
    """`animaface export`: the best checkpoint of a run → ONNX file(s), parity-checked."""
    return asdict(export_loaded(load_run(run_dir), out, check))
