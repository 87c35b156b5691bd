"""Sample recordings shipped with animaface (the demo speaks one; the real-speech evaluation uses it)."""

from __future__ import annotations

from importlib import resources
from pathlib import Path

#: What CMU ARCTIC a0007 (speaker bdl) says.
ARCTIC_A0007_TEXT = "and you always want to see it in the superlative degree"


def arctic_a0007() -> Path:
    """The shipped CMU ARCTIC a0007 recording (from pysptk's example; see arctic_a0007.COPYING)."""
    return Path(str(resources.files(__name__) / "arctic_a0007.wav"))
