"""The speech model at run time: onnxruntime only, never torch.

`SpeechModel.offline(audio)` turns a whole utterance into a Track (frame k at k·10 ms);
`SpeechModel.streamer()` gives a `Streamer` for a live microphone: `step(hop)` takes exactly 160
new samples and returns one frame of 52 weights; `push(samples)` takes any number and returns
the frames they complete, running the model's block step graph (block_hops hops per call,
cheaper per hop) on each whole block and the one-hop graph on what is left, so no sample waits
for a block to fill. Offline runs animaface.controller.features, the definition the model was
trained with; the step graphs carry the same front end inside them, and all give the same
frames (tested).

Timing: output frame i of a stream is blendshape frame i − delay, delay = lookahead − lead
frames; it is out once the samples of its call are in and the call has run. The algorithmic
latency — how long after a sound the frame for it can be out — is lookahead + the audio of a
call (one hop, or a block when the audio arrives in blocks) + compute − lead.
"""

from __future__ import annotations

import itertools
import logging
import time
from collections.abc import Iterable, Iterator
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from animaface.controller.errors import AnimafaceError
from animaface.controller.features import features, front_end_state
from animaface.controller.model.closure import ClosureDecision
from animaface.controller.model.meta import FORMAT_VERSION, META_KEY, ModelMeta, step_path
from animaface.controller.track import Track

log = logging.getLogger(__name__)

DEFAULT_MODEL_NAME = "default.onnx"
WHOLE_S = 60.0
"""Recordings up to this long run through the offline graph at once (one session, fastest); longer
ones through the step graphs block by block (memory stays flat)."""


def default_model_path() -> Path:
    """Where the shipped default model lives (animaface/controller/model/weights/default.onnx): beside
    this module, as importlib.resources would say of an installed package (which costs 6 ms to import)."""
    return Path(__file__).parent / "weights" / DEFAULT_MODEL_NAME


def _session(path: Path, threads: int):  # noqa: ANN202 - onnxruntime type
    import onnxruntime as ort

    opts = ort.SessionOptions()
    opts.intra_op_num_threads = threads
    opts.inter_op_num_threads = 1
    opts.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
    try:
        return ort.InferenceSession(str(path), opts, providers=["CPUExecutionProvider"])
    except Exception as err:  # onnxruntime raises its own exception types for unreadable models
        raise AnimafaceError(f"{path}: not a loadable ONNX model ({str(err).splitlines()[0][:160]})") from None


def _read_meta(sess: object, path: Path) -> ModelMeta:
    props = sess.get_modelmeta().custom_metadata_map  # type: ignore[attr-defined]
    if META_KEY not in props:
        raise AnimafaceError(f"{path}: an ONNX file without animaface metadata; export it with `animaface export`")
    meta = ModelMeta.from_json(props[META_KEY])
    if meta.format_version != FORMAT_VERSION:
        raise AnimafaceError(f"{path}: model format {meta.format_version}, this runtime reads format "
                             f"{FORMAT_VERSION}; export the run again with `animaface export`")
    return meta


@dataclass(frozen=True)
class Latency:
    """Where the streaming delay comes from, in seconds; `total_s` = lookahead + step + compute − lead
    (`step_s`: the audio one step graph call waits for, block_hops hops)."""

    lookahead_s: float
    step_s: float
    compute_s: float
    lead_s: float

    @property
    def total_s(self) -> float:
        return self.lookahead_s + self.step_s + self.compute_s - self.lead_s


class SpeechModel:
    """A loaded model file: offline inference and streamers, both through `closure` (a closure
    decision on top of the one the export folded in, controller/model/closure.py; default none)."""

    def __init__(self, path: str | Path | None = None, threads: int = 1,
                 closure: ClosureDecision | None = None) -> None:
        p = Path(path) if path is not None else default_model_path()
        if not p.is_file():
            if path is None:
                raise AnimafaceError("no default speech model is installed yet; train and export one "
                                     "(see docs/model.md) and pass --model MODEL.onnx")
            raise AnimafaceError(f"{p}: model file not found")
        self.path = p
        self.threads = threads
        self.closure = closure if closure is not None else ClosureDecision()
        self._sess = _session(p, threads)
        self.meta = _read_meta(self._sess, p)
        if self.meta.input_kind != "mel":
            raise AnimafaceError(f"{p}: input kind {self.meta.input_kind!r} is not supported by this runtime")
        self.step_paths = [step_path(p, h) for h in self.meta.step_hops]

    @property
    def can_stream(self) -> bool:
        return all(f.is_file() for f in self.step_paths)

    def frames(self, audio: np.ndarray) -> np.ndarray:
        """(len(audio) // hop, 52) weights for a whole utterance, on the model clock, unsmoothed."""
        m = self.meta
        hop = m.features.hop
        x = np.asarray(audio, np.float32)
        n = x.size // hop
        if n == 0:
            raise AnimafaceError(f"audio shorter than one {hop}-sample hop: nothing to animate")
        pad = max(m.delay_frames, 0)
        padded = np.concatenate([x[: n * hop], np.zeros(pad * hop, np.float32)])
        feats = features(padded, m.features)[None]
        out = self._sess.run(None, {"features": feats})[0][0]
        idx = np.clip(np.arange(n) + m.delay_frames, 0, out.shape[0] - 1)
        return self.closure.apply(np.clip(out[idx], 0.0, 1.0).astype(np.float32))

    def offline(self, audio: np.ndarray, smooth: bool = True) -> Track:
        """A whole utterance (16 kHz mono) → Track at the model's fps; smoothed by `smooth_offline`."""
        from animaface.controller.model.smoothing import smooth_offline

        values = self.frames(audio)
        if smooth:
            values = smooth_offline(values)
        return Track.from_fps(self.meta.fps, self.meta.names, values)

    def offline_blocks(self, blocks: Iterable[np.ndarray], smooth: bool = True) -> Iterator[Track]:
        """Audio blocks (16 kHz mono, any sizes) → consecutive Track chunks that, joined, are
        `offline(whole audio)` — in constant memory, for recordings of any length.

        A model that streams runs its step graphs, which carry the model's state from block to
        block and give the offline graph's frames (within 1e-4, tested); smoothing follows block
        by block (`smooth_blocks`). An offline-only model sees the whole utterance at once: its
        blocks are joined first (memory grows with the recording)."""
        from animaface.controller.model.smoothing import smooth_blocks

        it = iter(blocks)
        head: list[np.ndarray] = []
        seen = 0
        while seen <= WHOLE_S * self.meta.features.sample_rate or not self.can_stream:
            block = next(it, None)
            if block is None:  # short (or offline-only): the offline graph on the whole, one session
                yield self.offline(np.concatenate(head) if head else np.zeros(0, np.float32), smooth)
                return
            head.append(np.asarray(block, np.float32))
            seen += head[-1].size
        raw = self._frame_blocks(itertools.chain(head, it))
        first = 0
        for values in (smooth_blocks(raw) if smooth else raw):
            if values.shape[0]:
                yield Track((first + np.arange(values.shape[0])) / self.meta.fps, self.meta.names, values)
                first += values.shape[0]

    def _frame_blocks(self, blocks: Iterable[np.ndarray]) -> Iterator[np.ndarray]:
        """`frames(whole audio)`, block by block, through a streamer: audio frame i is stream output
        i + delay (clipped at the ends, as `frames` does); trailing silence gives the last ones."""
        m = self.meta
        hop, delay, pad = m.features.hop, m.delay_frames, max(m.delay_frames, 0)
        stream = self.streamer(smooth=False)
        outputs = np.zeros((0, len(m.names)), np.float32)
        out_start = 0  # stream output index of outputs[0]
        given = samples = 0

        def emit(upto: int) -> np.ndarray:
            nonlocal outputs, out_start, given
            last = out_start + outputs.shape[0] - 1
            idx = np.clip(np.arange(given, upto) + delay, 0, last)
            values = outputs[idx - out_start]
            given = upto
            keep = min(max(given + delay, 0), last) - out_start
            outputs, out_start = outputs[keep:], out_start + keep
            return values

        for block in blocks:
            x = np.asarray(block, np.float32)
            samples += x.size
            outputs = np.concatenate([outputs, stream.push(x)])
            ready = min(samples // hop, out_start + outputs.shape[0] - pad)
            if ready > given:
                yield emit(ready)
        n = samples // hop
        if n == 0:
            raise AnimafaceError(f"audio shorter than one {hop}-sample hop: nothing to animate")
        stream.discard_partial()  # `frames` drops a trailing part-hop before its silence, as here
        outputs = np.concatenate([outputs, stream.push(np.zeros(pad * hop, np.float32))])
        if n > given:
            yield emit(n)

    def streamer(self, smooth: bool = False) -> "Streamer":
        """A fresh streaming state (one per live stream)."""
        missing = [f.name for f in self.step_paths if not f.is_file()]
        if missing:
            raise AnimafaceError(f"{self.path}: this model has no streaming step graph ({', '.join(missing)}); "
                                 f"the {self.meta.arch} model is offline-only, or export it again")
        return Streamer(self, [_session(f, self.threads) for f in self.step_paths], smooth)

    def latency(self, compute_s: float = 0.0, hops: int = 1) -> Latency:
        """Algorithmic latency of streaming with this model, fed `hops` hops at a time, given the
        compute time of one call."""
        m = self.meta
        frame_s = 1.0 / m.fps
        return Latency(max(m.lookahead_frames, 0) * frame_s, hops * m.hop_s, compute_s, m.lead_frames * frame_s)


class _Graph:
    """One step graph bound to the stream's two state sets: its own sample input and frame output."""

    def __init__(self, sess: object, hops: int, hop: int, n_out: int, sets: tuple[dict, dict]) -> None:
        self.sess, self.hops = sess, hops
        self.samples = np.zeros((1, hops * hop), np.float32)
        self.frames = np.zeros((hops, n_out), np.float32)
        self.bindings = [self._bind(sets[i], sets[1 - i]) for i in (0, 1)]

    def _bind(self, inputs: dict[str, np.ndarray], outputs: dict[str, np.ndarray]) -> object:
        """An IO binding reading `inputs` and writing `outputs` (the arrays must outlive it)."""
        io = self.sess.io_binding()  # type: ignore[attr-defined]
        io.bind_cpu_input("hop", self.samples)
        for name, arr in inputs.items():
            io.bind_cpu_input(name, arr)
        for name, arr in (("weights", self.frames), *((n + "_out", a) for n, a in outputs.items())):
            io.bind_output(name, "cpu", 0, np.float32, list(arr.shape), arr.ctypes.data)
        return io


class Streamer:
    """Stateful streaming: `step(160 samples)` → one (52,) frame; `push(samples)` → the (n, 52)
    frames they complete.

    Output frame i (counted from 0 over the stream) is audio frame i − delay. Each call goes
    through pre-bound buffers (IO binding): the samples are copied into the bound input and the
    state ping-pongs between two bound sets, shared by the one-hop and the block graph, so per
    call no arrays are made and no numpy work is done beyond copying samples in and frames out
    (and a run-time closure decision, when one is asked for)."""

    def __init__(self, model: SpeechModel, sessions: list[object], smooth: bool) -> None:
        from animaface.controller.model.smoothing import OneEuro

        self.model = model
        self.meta = model.meta
        init = front_end_state(self.meta.features)
        states = [(s.name, init.get(s.name, np.zeros(s.shape, np.float32))) for s in self.meta.states]
        self._sets = ({n: v.copy() for n, v in states}, {n: np.zeros_like(v) for n, v in states})
        hop, n_out = self.meta.features.hop, len(self.meta.names)
        graphs = [_Graph(s, h, hop, n_out, self._sets) for s, h in zip(sessions, self.meta.step_hops)]
        self._one, self._block = graphs[0], graphs[-1]
        self.block_hops = self._block.hops
        self._smoother = OneEuro(n_out, self.meta.fps) if smooth else None
        self._pending = np.zeros(0, np.float32)  # samples pushed but short of a whole hop
        self.steps = 0
        self.last_compute_s = 0.0

    @property
    def delay_frames(self) -> int:
        return self.meta.delay_frames

    def frame_time_s(self, frame_index: int) -> float:
        """Audio time (s) of output frame `frame_index` (0-based over the stream)."""
        return (frame_index - self.meta.delay_frames) / self.meta.fps

    def _call(self, g: _Graph, samples: np.ndarray, out: np.ndarray) -> None:
        """Run graph `g` on `samples` (its hops · 160); its frames into `out` (hops, 52)."""
        t0 = time.perf_counter()
        g.samples[0] = samples
        g.sess.run_with_iobinding(g.bindings[self.steps & 1])  # type: ignore[attr-defined]
        out[:] = g.frames  # in [0, 1]: every net ends in a sigmoid
        self.model.closure.apply(out)  # nothing to do unless a run-time decision was asked for
        if self._smoother is not None:
            for i, row in enumerate(out):
                out[i] = self._smoother(row)
        self.steps += 1
        self.last_compute_s = time.perf_counter() - t0

    def discard_partial(self) -> None:
        """Forget pushed samples short of a whole hop (the end of a recording)."""
        self._pending = np.zeros(0, np.float32)

    def step(self, hop: np.ndarray) -> np.ndarray:
        """Exactly `hop` new samples (160 at 16 kHz) → the next (52,) frame of weights in [0, 1]."""
        if np.shape(hop) != self._one.samples.shape[1:]:
            raise AnimafaceError(f"a streaming step takes exactly {self._one.samples.shape[1]} samples, "
                                 f"got {np.shape(hop)}")
        if self._pending.size:
            raise AnimafaceError(f"{self._pending.size} pushed samples are pending: keep feeding this stream "
                                 "with push(), or step() a fresh one")
        y = np.empty_like(self._one.frames)
        self._call(self._one, hop, y)
        return y[0]

    def push(self, samples: np.ndarray) -> np.ndarray:
        """Any number of new samples (1-D, 16 kHz) → the (n, 52) frames they complete (n may be 0):
        whole blocks through the block graph, the hops left over one at a time."""
        x = np.asarray(samples, np.float32)
        if x.ndim != 1:
            raise AnimafaceError(f"push takes mono samples (1-D), got shape {x.shape}")
        if self._pending.size:
            x = np.concatenate([self._pending, x])
        hop = self._one.samples.shape[1]
        n = x.size // hop
        out = np.empty((n, self._one.frames.shape[1]), np.float32)
        k = 0
        while k < n:
            g = self._block if n - k >= self._block.hops else self._one
            self._call(g, x[k * hop:(k + g.hops) * hop], out[k:k + g.hops])
            k += g.hops
        self._pending = x[n * hop:].copy()
        return out

    def run(self, audio: np.ndarray) -> Track:
        """Stream a whole recording and return the frames as a Track on the audio clock.

        Frames for the last `delay` hops' worth of audio come from trailing silence, as a live
        stream would produce them once the talker stops."""
        hop = self.meta.features.hop
        x = np.asarray(audio, np.float32)
        n = x.size // hop
        d = max(self.meta.delay_frames, 0)
        out = self.push(np.concatenate([x[: n * hop], np.zeros(d * hop, np.float32)]))
        idx = np.clip(np.arange(n) + self.meta.delay_frames, 0, out.shape[0] - 1)
        return Track.from_fps(self.meta.fps, self.meta.names, out[idx])


def infer(audio: np.ndarray, model: SpeechModel | str | Path | None = None, streaming: bool = False,
          smooth: bool | None = None) -> Track:
    """Audio (16 kHz mono float32) → blendshape track, offline by default or through the streamer.

    `smooth` None takes each mode's default: Savitzky–Golay offline (it costs nothing there), none
    when streaming (the GRU's output is smooth already and a causal filter adds lag: One Euro
    measured +9 ms of lag on the toy test voices)."""
    m = model if isinstance(model, SpeechModel) else SpeechModel(model)
    if streaming:
        return m.streamer(smooth=bool(smooth)).run(audio)
    return m.offline(audio, smooth=True if smooth is None else smooth)
