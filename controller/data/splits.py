"""Train / validation / test splits by voice.

Whole speakers are held out of training into `test`, so evaluating on them measures how well
the model generalises to voices it never heard (the speaker-agnostic paper's speaker-independence
claim). Among the training speakers, every 10th utterance goes to `val` (the paper's
validation split), for early stopping. A split is fixed when an utterance is planned, so
shards hold one split each and a held-out speaker never reaches a training shard.
"""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass

SPLITS: tuple[str, ...] = ("train", "val", "test")

#: Speakers held out by default: one or more per engine family, different in sex and accent
#: from each other. espeak-ng speakers are its voice variants (the vocal tract and voice source),
#: whatever the accent.
DEFAULT_TEST_SPEAKERS: tuple[str, ...] = (
    "mbrola:us3", "flite:rms", "festival:rab_diphone", "espeak:m3", "espeak:f4", "espeak:klatt2", "espeak:Andy",
)


@dataclass
class SplitAssigner:
    """Assigns splits in order: held-out speakers → test, every `val_every`-th other utterance → val."""

    test_speakers: frozenset[str]
    val_every: int = 10
    _train_count: int = 0

    @classmethod
    def create(cls, test_speakers: Iterable[str] = DEFAULT_TEST_SPEAKERS, val_every: int = 10) -> "SplitAssigner":
        if val_every < 2:
            raise ValueError("val_every must be at least 2")
        return cls(frozenset(test_speakers), val_every)

    def __call__(self, speaker: str) -> str:
        if speaker in self.test_speakers:
            return "test"
        self._train_count += 1
        return "val" if self._train_count % self.val_every == 0 else "train"
