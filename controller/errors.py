"""User-facing errors: one line that names the thing that is wrong and the fix.

The CLI prints these without a traceback; anything else that escapes is a bug.
"""

from __future__ import annotations


class AnimafaceError(Exception):
    """A mistake in the user's input (file, config, audio, flag) with a fix to suggest."""


class TrackError(AnimafaceError):
    """A blendshape track file or value that cannot be used."""


class ProfileError(AnimafaceError):
    """A head profile that fails validation."""


class BusError(AnimafaceError):
    """A bus that cannot be opened or driven."""


class OutputError(AnimafaceError):
    """An output file that cannot be written where asked (full disk, no permission, an input)."""
