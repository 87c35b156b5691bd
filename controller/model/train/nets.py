"""The speech-to-blendshape networks. Each maps audio to (B, T, 52) ARKit weights in [0, 1].

Every net has one call, `net(inputs, n_frames, targets=None, style=None)`: `inputs` are the
project's features (B, T, n_mels) or the waveform (B, T·hop) as `net.input_kind` says; targets
feed teacher forcing in the autoregressive nets, style the speaker embedding.

- StreamingNet (the default, for live use): causal dilated convolutions + a GRU. It is trained
  with its targets delayed by `lookahead − lead` frames, so when it emits frame k it has heard
  `lookahead` frames past k (bounded lookahead) and the frame is `lead` frames ahead of the
  sound (latency hiding). `step()` runs it one hop at a time with its state explicit.
- FeedForwardNet (speaker-agnostic paper): a GRU reads a fixed window around each frame, an MLP decodes.
- Seq2seqNet (speaker-agnostic paper): GRU encoder, GRU decoder with dot-product attention.
- the blendshape paper's cross-modal transformer lives in transformer.py.
"""

from __future__ import annotations

from collections.abc import Callable

import torch
import torch.nn.functional as F
from animaface.controller.arkit import ARKIT_INDEX
from animaface.controller.model.train.config import ModelConfig
from animaface.controller.model.train.encoders import build_encoder
from torch import nn

N_OUT = 52
#: Output bias at start: sigmoid(-3) ≈ 0.05, since most blendshapes rest near zero most of the time.
INIT_BIAS = -3.0


#: The speech-presence output's bias at start: sigmoid(2) ≈ 0.88, so the face is not gated shut at first.
PRESENCE_INIT_BIAS = 2.0


def output_layer(width: int, extra: int = 0) -> nn.Linear:
    """The final Linear before the sigmoid, biased towards a resting face so training starts near it
    (`extra` outputs after the 52, e.g. speech presence, start near 'present')."""
    layer = nn.Linear(width, N_OUT + extra)
    nn.init.constant_(layer.bias, INIT_BIAS)
    if extra:
        nn.init.constant_(layer.bias[N_OUT:], PRESENCE_INIT_BIAS)
    return layer


class CloseFromJaw(nn.Module):
    """Sigmoid outputs → the same with mouthClose replaced by (its output) · jawOpen.

    ARKit's mouthClose only means something against an open jaw: the lips meet when the two are
    equal. Predicting the ratio makes a closure a confident yes/no instead of two regressions
    that must agree within 0.03.
    """

    def __init__(self) -> None:
        super().__init__()
        close = torch.zeros(N_OUT)
        close[ARKIT_INDEX["mouthClose"]] = 1.0
        self.register_buffer("close", close)
        jaw = torch.zeros(N_OUT)
        jaw[ARKIT_INDEX["jawOpen"]] = 1.0
        self.register_buffer("jaw", jaw, persistent=False)

    def forward(self, y: torch.Tensor) -> torch.Tensor:
        # y times a multiplier that is 1 everywhere but jawOpen in the mouthClose slot: written as
        # one affine map of y, it exports as one Gemm and a Mul
        pick = self.close[:, None] * self.jaw[None, :]  # (52, 52): the mouthClose row reads jawOpen
        return y * F.linear(y, pick, 1.0 - self.close)


class CausalConv(nn.Module):
    """Conv1d that sees only the present and the past: left padding of (kernel − 1)·dilation."""

    def __init__(self, c_in: int, c_out: int, kernel: int, dilation: int) -> None:
        super().__init__()
        self.conv = nn.Conv1d(c_in, c_out, kernel, dilation=dilation)
        self.context = (kernel - 1) * dilation

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.conv(F.pad(x, (self.context, 0)))

    def step(self, x: torch.Tensor, buf: torch.Tensor, act: Callable[[torch.Tensor], torch.Tensor] = F.relu
             ) -> tuple[torch.Tensor, torch.Tensor]:
        """T time steps: x (B, T·C), frames side by side, and the last `context` inputs, oldest first,
        flat (B, context·C) → act(outputs) (B, T·C'), new buffer. (The activation is applied here,
        next to the product, so that onnxruntime fuses the two.)

        A time step of the convolution is a matrix product over its K taps (every dilation-th
        input): exported, one Gemm instead of a Conv over a tiny window, which onnxruntime runs
        faster. Time-major flat buffers keep a single step to a Concat, the taps and a Slice (for
        dilation 1 buffer + x are the taps as they stand); T steps gather their taps at once."""
        c, d, k = self.conv.in_channels, self.conv.dilation[0], self.conv.kernel_size[0]
        b, t = x.shape[0], x.shape[1] // c
        full = torch.cat([buf, x], dim=1)  # (B, (context + T)·C)
        w = self.conv.weight.permute(0, 2, 1).reshape(self.conv.out_channels, -1)  # (C', K·C), tap-major
        if t == 1:
            taps = full if d == 1 else full.reshape(b, -1, c)[:, ::d].reshape(b, -1)
            return act(F.linear(taps, w, self.conv.bias)), full[:, c:]
        rows = torch.arange(t)[:, None] + d * torch.arange(k)[None, :]  # (T, K): output j's inputs in `full`
        taps = full.reshape(b, -1, c)[:, rows].reshape(b * t, k * c)
        return act(F.linear(taps, w, self.conv.bias)).reshape(b, -1), full[:, t * c:]


class StreamingNet(nn.Module):
    """Causal conv encoder over log-mel + GRU + sigmoid head; stateful `step` for streaming."""

    input_kind = "mel"
    streamable = True

    def __init__(self, cfg: ModelConfig, n_mels: int) -> None:
        super().__init__()
        p = cfg.streaming
        self.n_mels = n_mels
        chans = [n_mels] + [p.channels] * len(p.dilations)
        self.convs = nn.ModuleList(CausalConv(chans[i], chans[i + 1], p.kernel, d) for i, d in enumerate(p.dilations))
        self.gru = nn.GRU(p.channels, p.hidden)  # time-first: a single step needs no transposes
        self.drop = nn.Dropout(p.dropout)
        self.presence = p.presence
        self.head = output_layer(p.hidden, 1 if p.presence else 0)
        self.out = CloseFromJaw() if p.close_from_jaw else nn.Identity()
        self.lookahead_frames = cfg.lookahead_frames
        self.delay_frames = cfg.lookahead_frames - cfg.lead_frames

    def _conv_stack(self, x: torch.Tensor) -> torch.Tensor:
        for i, conv in enumerate(self.convs):
            y = F.relu(conv(x))
            x = y if i == 0 else x + y
        return x

    def forward(self, inputs: torch.Tensor, n_frames: int | None = None, targets: torch.Tensor | None = None,
                style: torch.Tensor | None = None) -> torch.Tensor:
        return self.decode(self.hidden(inputs))

    def hidden(self, inputs: torch.Tensor) -> torch.Tensor:
        """(B, T, n_mels) features → the GRU's output (B, T, hidden), after dropout: what the head
        reads (and, in training, the phone loss's classifier)."""
        h = self._conv_stack(inputs.transpose(1, 2)).permute(2, 0, 1)  # (T, B, C)
        y, _ = self.gru(h)
        return self.drop(y.transpose(0, 1))

    def decode(self, hidden: torch.Tensor) -> torch.Tensor:
        """Hidden states → (…, 52) weights (with a presence output: the face times it)."""
        return self.decode_parts(hidden)[0]

    def decode_parts(self, hidden: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor | None]:
        """Hidden states → (…, 52) weights and the speech presence (…, 1) in [0, 1] (None without one)."""
        y = torch.sigmoid(self.head(hidden))
        if not self.presence:
            return self.out(y), None
        present = y[..., N_OUT:]
        return self.out(y[..., :N_OUT]) * present, present

    def initial_state(self, batch: int = 1) -> list[torch.Tensor]:
        """Zero state: one flat buffer per convolution (`CausalConv.step`), then the GRU hidden state (1, B, H)."""
        bufs = [torch.zeros(batch, c.context * c.conv.in_channels) for c in self.convs]
        return bufs + [torch.zeros(1, batch, self.gru.hidden_size)]

    def state_names(self) -> list[str]:
        return [f"conv{i}" for i in range(len(self.convs))] + ["gru"]

    def step(self, frames: torch.Tensor, *state: torch.Tensor) -> tuple[torch.Tensor, ...]:
        """T feature frames side by side (B, T·n_mels) and the state → (B, T, 52) weights (T = 1:
        (B, 52)) and the new state."""
        x = frames
        t = frames.shape[1] // self.n_mels
        new: list[torch.Tensor] = []
        for i, conv in enumerate(self.convs):
            y, buf = conv.step(x, state[i], F.relu)
            new.append(buf)
            x = y if i == 0 else x + y
        if t == 1:  # one time step: the output is the new hidden state
            _, h = self.gru(x[None], state[-1])
            last = h[0]
        else:
            out, h = self.gru(x.reshape(x.shape[0], t, -1).transpose(0, 1), state[-1])
            last = out.transpose(0, 1)
        return (self.decode(last), *new, h)


class FeedForwardNet(nn.Module):
    """GRU over the window [t − past, t + future] of encoder frames, last state → MLP → frame t."""

    streamable = False

    def __init__(self, cfg: ModelConfig, n_mels: int) -> None:
        super().__init__()
        p = cfg.feedforward
        self.encoder = build_encoder(cfg.encoder, n_mels)
        self.input_kind = self.encoder.input_kind
        self.past, self.future = p.past_frames, p.future_frames
        self.gru = nn.GRU(self.encoder.dim, p.hidden, batch_first=True)
        self.mlp = nn.Sequential(nn.Linear(p.hidden, p.mlp), nn.ReLU(), nn.Dropout(p.dropout), output_layer(p.mlp))
        self.lookahead_frames = p.future_frames
        self.delay_frames = -cfg.lead_frames

    def forward(self, inputs: torch.Tensor, n_frames: int | None = None, targets: torch.Tensor | None = None,
                style: torch.Tensor | None = None) -> torch.Tensor:
        t = inputs.shape[1] if n_frames is None else n_frames
        x = self.encoder(inputs, t)  # (B, T, D)
        b, t, d = x.shape
        win = self.past + 1 + self.future
        padded = F.pad(x, (0, 0, self.past, self.future))  # (B, T + win − 1, D)
        idx = torch.arange(t)[:, None] + torch.arange(win)[None, :]  # (T, win)
        windows = padded[:, idx]  # (B, T, win, D)
        _, h = self.gru(windows.reshape(b * t, win, d))
        return torch.sigmoid(self.mlp(h[-1])).reshape(b, t, N_OUT)


class Seq2seqNet(nn.Module):
    """Bidirectional GRU encoder; GRU-cell decoder fed its previous output and a dot-product
    attention context over the encoder states, its first state from the encoder's last."""

    streamable = False

    def __init__(self, cfg: ModelConfig, n_mels: int) -> None:
        super().__init__()
        p = cfg.seq2seq
        self.encoder = build_encoder(cfg.encoder, n_mels)
        self.input_kind = self.encoder.input_kind
        self.rnn = nn.GRU(self.encoder.dim, p.hidden, batch_first=True, bidirectional=True)
        self.init = nn.Linear(2 * p.hidden, p.hidden)
        self.cell = nn.GRUCell(N_OUT + 2 * p.hidden, p.hidden)
        self.query = nn.Linear(p.hidden, 2 * p.hidden, bias=False)
        self.out = output_layer(p.hidden + 2 * p.hidden)
        self.window = p.attention_window
        self.teacher_forcing = p.teacher_forcing
        self.lookahead_frames = -1  # the whole utterance
        self.delay_frames = -cfg.lead_frames

    def forward(self, inputs: torch.Tensor, n_frames: int | None = None, targets: torch.Tensor | None = None,
                style: torch.Tensor | None = None) -> torch.Tensor:
        t = inputs.shape[1] if n_frames is None else n_frames
        enc, h_n = self.rnn(self.encoder(inputs, t))  # (B, T, 2H)
        b = enc.shape[0]
        h = torch.tanh(self.init(torch.cat([h_n[0], h_n[1]], dim=-1)))
        prev = enc.new_zeros(b, N_OUT)
        scale = enc.shape[-1] ** -0.5
        frames = torch.arange(t, device=enc.device)
        outs = []
        for k in range(t):
            scores = torch.einsum("bd,btd->bt", self.query(h), enc) * scale
            if self.window is not None:
                scores = scores.masked_fill((frames - k).abs()[None] > self.window, float("-inf"))
            ctx = torch.einsum("bt,btd->bd", torch.softmax(scores, dim=-1), enc)
            h = self.cell(torch.cat([prev, ctx], dim=-1), h)
            y = torch.sigmoid(self.out(torch.cat([h, ctx], dim=-1)))
            outs.append(y)
            use_truth = self.training and targets is not None and float(torch.rand(())) < self.teacher_forcing
            prev = targets[:, k] if use_truth else y
        return torch.stack(outs, dim=1)


def has_closure_head(net: nn.Module) -> bool:
    """Whether `net` emits mouthClose as a share of jawOpen (the closure head, `CloseFromJaw`)."""
    return isinstance(getattr(net, "out", None), CloseFromJaw)


def build_net(cfg: ModelConfig, n_mels: int) -> nn.Module:
    """The configured architecture, randomly initialised."""
    if cfg.arch == "streaming":
        return StreamingNet(cfg, n_mels)
    if cfg.arch == "feedforward":
        return FeedForwardNet(cfg, n_mels)
    if cfg.arch == "seq2seq":
        return Seq2seqNet(cfg, n_mels)
    from animaface.controller.model.train.transformer import CrossModalTransformer

    return CrossModalTransformer(cfg, n_mels)


def count_parameters(net: nn.Module) -> int:
    """All parameters, trainable or frozen (what the papers' tables count)."""
    return sum(p.numel() for p in net.parameters())
