"""Training configurations: one validated YAML file per run, stored with its checkpoints.

Pydantic with extra fields forbidden, so a misspelt key in a config is an error that names the
key, not a silently ignored setting. Shipped configs live in animaface/controller/model/configs.
"""

from __future__ import annotations

from importlib import resources
from pathlib import Path
from typing import Any, Literal, Optional

import yaml
from animaface.controller.errors import AnimafaceError
from pydantic import BaseModel, ConfigDict, Field, ValidationError, model_validator


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid")


class StreamingParams(_Strict):
    """The default live model: causal dilated convolutions over log-mel, then a GRU."""

    channels: int = Field(128, ge=4)
    hidden: int = Field(128, ge=4)
    kernel: int = Field(3, ge=2)
    dilations: list[int] = Field(default_factory=lambda: [1, 2, 4])
    dropout: float = Field(0.0, ge=0.0, lt=1.0)
    # mouthClose = sigmoid(its output) · jawOpen: the lips close whenever the net is sure of a
    # closure, however far off its jawOpen is (a free mouthClose must match jawOpen within 0.03)
    close_from_jaw: bool = False
    # one more output, the share the net gives to speech being heard now, multiplies the whole face:
    # in a pause or a noise the mouth rests because one confident unit says so (loss.presence_weight)
    presence: bool = False


class FeedForwardParams(_Strict):
    """The speaker-agnostic paper's FeedForward: a GRU over a fixed window of features, then an MLP."""

    past_frames: int = Field(12, ge=0)
    future_frames: int = Field(6, ge=0)
    hidden: int = Field(128, ge=4)
    mlp: int = Field(256, ge=4)
    dropout: float = Field(0.1, ge=0.0, lt=1.0)


class Seq2seqParams(_Strict):
    """The speaker-agnostic paper's Seq2seq: GRU encoder, GRU decoder with dot-product attention."""

    hidden: int = Field(128, ge=4)
    attention_window: Optional[int] = Field(None, ge=1)  # frames each side; None: the whole utterance
    teacher_forcing: float = Field(0.5, ge=0.0, le=1.0)


class TransformerParams(_Strict):
    """The blendshape paper's cross-modal decoder (FaceFormer-style), autoregressive."""

    d_model: int = Field(64, ge=4)
    heads: int = Field(4, ge=1)
    layers: int = Field(1, ge=1)
    ff: int = Field(128, ge=4)
    styles: int = Field(8, ge=1)  # speaker-style embeddings (one per training voice)
    period: int = Field(25, ge=1)  # periodic positional encoding period, frames
    max_frames: int = Field(6000, ge=10)
    align_window: Optional[int] = Field(2, ge=0)  # cross-attention to audio frames within ±window; None: all
    teacher_forcing: bool = True  # False: train autoregressively like FaceFormer (slow)

    @model_validator(mode="after")
    def _heads_divide(self) -> "TransformerParams":
        if self.d_model % self.heads:
            raise ValueError(f"d_model {self.d_model} must be a multiple of heads {self.heads}")
        return self


class EncoderConfig(_Strict):
    """Audio representation: the project's log-mel features, or wav2vec 2.0 over the waveform."""

    kind: Literal["mel", "wav2vec2"] = "mel"
    preset: Literal["base", "large", "tiny"] = "base"  # torchaudio's wav2vec2_base / _large, or a test size
    overrides: dict[str, Any] = Field(default_factory=dict)  # any torchaudio wav2vec2_model argument
    checkpoint: Optional[str] = None  # a local state_dict (.pt/.pth) of torchaudio's Wav2Vec2Model
    freeze: Literal["all", "feature_extractor", "none"] = "feature_extractor"
    layer: Optional[int] = None  # take this transformer layer's output (None: the last)


class ModelConfig(_Strict):
    arch: Literal["streaming", "feedforward", "seq2seq", "transformer"] = "streaming"
    lookahead_frames: int = Field(4, ge=0, le=50)  # streaming: future frames seen before emitting one
    lead_frames: int = Field(0, ge=0, le=20)  # predict this many frames ahead of the audio
    encoder: EncoderConfig = Field(default_factory=EncoderConfig)
    streaming: StreamingParams = Field(default_factory=StreamingParams)
    feedforward: FeedForwardParams = Field(default_factory=FeedForwardParams)
    seq2seq: Seq2seqParams = Field(default_factory=Seq2seqParams)
    transformer: TransformerParams = Field(default_factory=TransformerParams)

    @model_validator(mode="after")
    def _encoder_fits(self) -> "ModelConfig":
        if self.arch == "streaming" and self.encoder.kind != "mel":
            raise ValueError("the streaming model is causal: it needs encoder.kind mel (wav2vec 2.0 looks ahead)")
        return self


class LossConfig(_Strict):
    """L = blendshape_weight · MSE(blendshapes) + vertex_weight · MSE(vertices, mm) (blendshape paper: 0.01, 1.0)
    + aperture_weight · MSE(lip gap, mm), frames with closed reference lips weighing closed_boost times more
    + closure_weight · cross-entropy of the closure share (mouthClose / jawOpen) against shut reference lips
    + phone_weight · cross-entropy of a phone classifier on the net's last hidden layer (ARPAbet; streaming
    net; the classifier only trains, it is not exported)
    + presence_weight · binary cross-entropy of the speech-presence output (model.streaming.presence)
    against the frames whose phone is not a silence."""

    blendshape_weight: float = Field(1.0, ge=0.0)
    vertex_weight: float = Field(0.0, ge=0.0)
    aperture_weight: float = Field(0.0, ge=0.0)
    closed_boost: float = Field(1.0, ge=1.0)
    closure_weight: float = Field(0.0, ge=0.0)
    phone_weight: float = Field(0.0, ge=0.0)
    presence_weight: float = Field(0.0, ge=0.0)  # BCE of the presence output against speech frames (phones)
    basis: Optional[str] = None  # .npz or OBJ folder; None: the procedural lip-and-jaw basis


class TrainParams(_Strict):
    lr: float = Field(1e-3, gt=0.0)
    batch_size: int = Field(16, ge=1)
    max_epochs: int = Field(40, ge=1)
    patience: int = Field(6, ge=1)  # early stopping: epochs without a better validation loss
    lr_patience: Optional[int] = Field(None, ge=1)  # halve lr after this many epochs without a better one
    min_delta: float = Field(0.0, ge=0.0)
    crop_frames: Optional[int] = Field(300, ge=20)  # None: whole utterances
    warmup_frames: int = Field(30, ge=0)  # frames at a crop's start left out of the loss (state warm-up)
    batches_per_epoch: Optional[int] = Field(None, ge=1)  # None: about one pass over the data
    grad_clip: float = Field(1.0, gt=0.0)
    weight_decay: float = Field(0.0, ge=0.0)
    ema: Optional[float] = Field(None, gt=0.0, lt=1.0)  # validate, keep and export a moving average of the weights
    seed: int = 0
    threads: int = Field(2, ge=1)
    val_every: int = Field(10, ge=2)  # with a single data source: every n-th utterance per voice validates
    augment_gain_db: float = Field(6.0, ge=0.0)  # random gain ± this much before features
    augment_noise_db: Optional[float] = -45.0  # add white noise up to this level (None: none)
    augment_vtlp: float = Field(0.0, ge=0.0, le=0.3)  # warp each crop's mel axis by α ∈ 1 ± this (log-mel nets)


class TrainConfig(_Strict):
    model: ModelConfig = Field(default_factory=ModelConfig)
    loss: LossConfig = Field(default_factory=LossConfig)
    train: TrainParams = Field(default_factory=TrainParams)
    features: dict[str, Any] = Field(default_factory=dict)  # FeatureConfig overrides (default: the project's)

    @model_validator(mode="after")
    def _phone_loss_fits(self) -> "TrainConfig":
        if self.loss.phone_weight > 0 and self.model.arch != "streaming":
            raise ValueError("loss.phone_weight needs model.arch streaming (its classifier reads the GRU's output)")
        if self.loss.presence_weight > 0 and not (self.model.arch == "streaming" and self.model.streaming.presence):
            raise ValueError("loss.presence_weight needs model.arch streaming with model.streaming.presence: true")
        return self


def shipped_configs() -> dict[str, Path]:
    """name → path of the configs that ship with animaface."""
    root = resources.files("animaface.controller.model") / "configs"
    return {Path(str(p)).stem: Path(str(p)) for p in root.iterdir() if str(p).endswith(".yaml")}


def load_config(spec: str | Path) -> TrainConfig:
    """A config by shipped name (e.g. 'streaming') or YAML path, validated."""
    path = Path(spec)
    if not path.is_file():
        shipped = shipped_configs()
        if str(spec) not in shipped:
            raise AnimafaceError(f"{spec}: neither a config file nor a shipped config "
                                 f"({', '.join(sorted(shipped))})")
        path = shipped[str(spec)]
    try:
        doc = yaml.safe_load(path.read_text(encoding="utf-8")) or {}
    except yaml.YAMLError as err:
        raise AnimafaceError(f"{path}: not valid YAML ({err})") from None
    return parse_config(doc, str(path))


def parse_config(doc: dict[str, Any], where: str = "config") -> TrainConfig:
    """Validate a config mapping; the first problem is reported with its dotted key."""
    try:
        return TrainConfig.model_validate(doc)
    except ValidationError as err:
        first = err.errors()[0]
        key = ".".join(str(k) for k in first["loc"]) or "(top level)"
        raise AnimafaceError(f"{where}: {key}: {first['msg']}") from None


def dump_config(cfg: TrainConfig) -> str:
    """YAML text of a config, every field spelt out (what the run actually used)."""
    return yaml.safe_dump(cfg.model_dump(mode="json"), sort_keys=False)
