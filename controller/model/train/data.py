"""Utterances → training examples (features, padded audio, delayed targets) → batches of crops.

Features are computed here with animaface.controller.features, the same definition the runtime
calls, on the audio padded with `pad_frames` hops of silence at the end exactly as the runtime
pads it (so a model that looks ahead has frames to look at at the end of an utterance).
Output frame j of a net is trained towards target frame j − delay; frames whose target falls
outside the utterance, and the warm-up at a crop's start, are masked out of the loss. Each
frame also carries the index of the phone it falls in (ARPAbet, −1 where unknown), for the
optional phone loss.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import torch
from animaface.controller.data.phonemes import ARPABET, SILENCE
from animaface.controller.features import FeatureConfig, features
from animaface.controller.model.pairs import FPS, Phones, Utterance, frame_targets

#: Phone label → class index for the phone loss: ARPAbet, any case; "_", "sil", "pau", "sp" are silence.
PHONE_INDEX: dict[str, int] = {**{p: i for i, p in enumerate(ARPABET)},
                               **{s: ARPABET.index(SILENCE) for s in ("_", "PAU", "SP")}}


@dataclass(frozen=True, eq=False)
class Example:
    uid: str
    voice: str
    style: int
    feats: np.ndarray  # (n_in, n_mels) over the padded audio
    audio: np.ndarray  # (n_in · hop,) the padded audio
    targets: np.ndarray  # (n_frames, 52)
    phones: np.ndarray  # (n_frames,) int64 PHONE_INDEX of each target frame, −1 where unknown

    @property
    def n_in(self) -> int:
        return int(self.feats.shape[0])


@dataclass(frozen=True)
class Batch:
    feats: torch.Tensor  # (B, L, n_mels)
    audio: torch.Tensor  # (B, L · hop)
    targets: torch.Tensor  # (B, L, 52), aligned with outputs (already delayed)
    mask: torch.Tensor  # (B, L) 1 where the loss counts
    phones: torch.Tensor  # (B, L) long, aligned like targets; −1 where unknown or masked
    style: torch.Tensor  # (B,) long

    def inputs(self, kind: str) -> torch.Tensor:
        return self.feats if kind == "mel" else self.audio


def frame_phones(phones: Phones | None, n_frames: int) -> np.ndarray:
    """The phone class under each frame (frame k at k / FPS s), −1 for unknown labels and gaps."""
    out = np.full(n_frames, -1, np.int64)
    for label, start, end in phones or ():
        k = PHONE_INDEX.get(label.upper(), -1)
        out[int(np.ceil(start * FPS - 1e-6)):int(np.ceil(end * FPS - 1e-6))] = k
    return out


def prepare(utts: Sequence[Utterance], cfg: FeatureConfig, pad_frames: int, styles: dict[str, int],
            seed: int = 0, gain_db: float = 0.0, noise_db: float | None = None) -> list[Example]:
    """Features and targets for each utterance, with a fixed random gain/noise per utterance."""
    rng = np.random.default_rng(seed)
    out = []
    for u in utts:
        x = np.concatenate([u.audio.astype(np.float32), np.zeros(pad_frames * cfg.hop, np.float32)])
        if gain_db:
            x = x * np.float32(10 ** (rng.uniform(-gain_db, gain_db) / 20))
        if noise_db is not None:
            x = x + rng.normal(0, 10 ** (rng.uniform(noise_db - 20, noise_db) / 20), x.size).astype(np.float32)
        n_in = x.size // cfg.hop
        x = np.clip(x[: n_in * cfg.hop], -1, 1)
        out.append(Example(u.uid, u.voice, styles.get(u.voice, 0), features(x, cfg), x,
                           frame_targets(u.track, u.n_frames), frame_phones(u.phones, u.n_frames)))
    return out


def aligned_targets(ex: Example, start: int, length: int, delay: int
                    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Targets, mask and phone classes for outputs start … start+length−1: output j ↔ target j − delay."""
    idx = np.arange(start, start + length) - delay
    ok = (idx >= 0) & (idx < ex.targets.shape[0])
    tgt = np.zeros((length, ex.targets.shape[1]), np.float32)
    tgt[ok] = ex.targets[idx[ok]]
    phones = np.full(length, -1, np.int64)
    phones[ok] = ex.phones[idx[ok]]
    return tgt, ok.astype(np.float32), phones


def collate(items: list[tuple[Example, int, int]], delay: int, warmup: int, hop: int) -> Batch:
    """(example, start, length) crops → one zero-padded batch."""
    length = max(n for _, _, n in items)
    n_mels = items[0][0].feats.shape[1]
    b = len(items)
    feats = np.zeros((b, length, n_mels), np.float32)
    audio = np.zeros((b, length * hop), np.float32)
    targets = np.zeros((b, length, 52), np.float32)
    mask = np.zeros((b, length), np.float32)
    phones = np.full((b, length), -1, np.int64)
    for i, (ex, start, n) in enumerate(items):
        feats[i, :n] = ex.feats[start:start + n]
        audio[i, : n * hop] = ex.audio[start * hop:(start + n) * hop]
        tgt, ok, ph = aligned_targets(ex, start, n, delay)
        if start > 0:
            ok[:warmup] = 0.0  # the recurrent state starts from zero mid-utterance: let it settle
        ph[ok == 0] = -1
        targets[i, :n], mask[i, :n], phones[i, :n] = tgt, ok, ph
    return Batch(torch.from_numpy(feats), torch.from_numpy(audio), torch.from_numpy(targets),
                 torch.from_numpy(mask), torch.from_numpy(phones), torch.tensor([ex.style for ex, _, _ in items], dtype=torch.long))


class CropSampler:
    """Random fixed-length crops, examples drawn in proportion to their length."""

    def __init__(self, examples: Sequence[Example], crop: int | None, batch_size: int, delay: int,
                 warmup: int, hop: int, rng: np.random.Generator) -> None:
        self.examples = list(examples)
        self.crop, self.batch_size, self.delay, self.warmup, self.hop = crop, batch_size, delay, warmup, hop
        self.rng = rng
        lengths = np.array([e.n_in for e in self.examples], np.float64)
        self.p = lengths / lengths.sum()
        per_batch = batch_size * (crop or lengths.mean())
        self.batches_per_epoch = max(1, int(np.ceil(lengths.sum() / per_batch)))

    def batch(self) -> Batch:
        picks = self.rng.choice(len(self.examples), size=self.batch_size, p=self.p)
        items = []
        for i in picks:
            ex = self.examples[int(i)]
            if self.crop is None or ex.n_in <= self.crop:
                items.append((ex, 0, ex.n_in))
            else:
                start = int(self.rng.integers(0, ex.n_in - self.crop + 1))
                items.append((ex, start, self.crop))
        return collate(items, self.delay, self.warmup, self.hop)


def whole(ex: Example, delay: int, hop: int) -> Batch:
    """One whole utterance as a batch of one (validation, prediction)."""
    return collate([(ex, 0, ex.n_in)], delay, 0, hop)
