"""What a model file says about itself: read by the runtime, written by the exporter.

The metadata is JSON under one key of the ONNX file's metadata_props, so a model is one
self-describing file (plus its `.step.onnx` / `.stepN.onnx` siblings for streaming): the feature definition it
was trained with, its frame clock, lookahead and lead, and the shapes of its streaming state.
"""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

from animaface.controller.features import FeatureConfig

META_KEY = "animaface"
FORMAT_VERSION = 2  # 2: the step graph takes raw samples ("hop") and holds the front end's state


@dataclass(frozen=True)
class StateSpec:
    """One recurrent state tensor of the step graph: its input name (output is `name + '_out'`)."""

    name: str
    shape: tuple[int, ...]


@dataclass(frozen=True)
class ModelMeta:
    """The contract between an exported model and the runtime."""

    arch: str
    names: tuple[str, ...]
    features: FeatureConfig
    input_kind: str = "mel"  # "mel": (1, T, n_mels) features; "audio": (1, samples) waveform
    fps: float = 100.0
    lookahead_frames: int = 0  # audio frames after frame k the model has seen when it emits k
    lead_frames: int = 0  # frames ahead of the audio the output is trained to be
    delay_frames: int = 0  # output j of the graph is blendshape frame j − delay (negative: ahead)
    parameters: int = 0
    states: tuple[StateSpec, ...] = field(default_factory=tuple)
    block_hops: int = 1  # > 1: a second step graph takes this many hops per call (`step_path(…, block_hops)`)
    info: dict[str, Any] = field(default_factory=dict)
    format_version: int = FORMAT_VERSION

    @property
    def step_hops(self) -> tuple[int, ...]:
        """Hops per call of each step graph the model has: (1,) or (1, block_hops)."""
        return step_hops(self.block_hops)

    @property
    def hop_s(self) -> float:
        return self.features.hop / self.features.sample_rate

    def to_json(self) -> str:
        d = asdict(self)
        d["features"] = self.features.to_dict()
        return json.dumps(d, sort_keys=True)

    @classmethod
    def from_json(cls, text: str) -> "ModelMeta":
        d = json.loads(text)
        d["features"] = FeatureConfig.from_dict(d["features"])
        d["names"] = tuple(d["names"])
        d["states"] = tuple(StateSpec(s["name"], tuple(s["shape"])) for s in d.get("states", ()))
        return cls(**d)


def step_hops(block_hops: int) -> tuple[int, ...]:
    """The step graphs a model exported with `block_hops` has: one hop per call, and the block."""
    return (1,) if block_hops == 1 else (1, block_hops)


def step_path(model_path: str | Path, hops: int = 1) -> Path:
    """Where the streaming step graphs of `MODEL.onnx` live, beside it: `MODEL.step.onnx` (one hop
    per call) and, for a model exported with block_hops N > 1, `MODEL.stepN.onnx` (N hops)."""
    p = Path(model_path)
    return p.with_name(p.stem + (".step.onnx" if hops == 1 else f".step{hops}.onnx"))
