"""The 52 ARKit blendshape names in Apple's canonical order, and name normalisation.

Apple's ARFaceAnchor.BlendShapeLocation documentation lists them by region: left eye, right
eye, mouth and jaw, eyebrows, cheeks, nose, tongue. Live Link Face writes the same names in
PascalCase; both spellings are accepted on input, the camelCase one is canonical.
"""

from __future__ import annotations

ARKIT_NAMES: tuple[str, ...] = (
    # left eye
    "eyeBlinkLeft", "eyeLookDownLeft", "eyeLookInLeft", "eyeLookOutLeft", "eyeLookUpLeft",
    "eyeSquintLeft", "eyeWideLeft",
    # right eye
    "eyeBlinkRight", "eyeLookDownRight", "eyeLookInRight", "eyeLookOutRight", "eyeLookUpRight",
    "eyeSquintRight", "eyeWideRight",
    # mouth and jaw
    "jawForward", "jawLeft", "jawRight", "jawOpen",
    "mouthClose", "mouthFunnel", "mouthPucker", "mouthLeft", "mouthRight",
    "mouthSmileLeft", "mouthSmileRight", "mouthFrownLeft", "mouthFrownRight",
    "mouthDimpleLeft", "mouthDimpleRight", "mouthStretchLeft", "mouthStretchRight",
    "mouthRollLower", "mouthRollUpper", "mouthShrugLower", "mouthShrugUpper",
    "mouthPressLeft", "mouthPressRight", "mouthLowerDownLeft", "mouthLowerDownRight",
    "mouthUpperUpLeft", "mouthUpperUpRight",
    # eyebrows
    "browDownLeft", "browDownRight", "browInnerUp", "browOuterUpLeft", "browOuterUpRight",
    # cheeks
    "cheekPuff", "cheekSquintLeft", "cheekSquintRight",
    # nose
    "noseSneerLeft", "noseSneerRight",
    # tongue
    "tongueOut",
)
assert len(ARKIT_NAMES) == 52

ARKIT_INDEX: dict[str, int] = {name: i for i, name in enumerate(ARKIT_NAMES)}

#: The head and eye rotation columns Live Link Face writes after the 52 blendshapes.
LIVELINK_ROTATIONS: tuple[str, ...] = (
    "HeadYaw", "HeadPitch", "HeadRoll",
    "LeftEyeYaw", "LeftEyePitch", "LeftEyeRoll",
    "RightEyeYaw", "RightEyePitch", "RightEyeRoll",
)

_BY_LOWER: dict[str, str] = {name.lower(): name for name in ARKIT_NAMES}


def to_pascal(name: str) -> str:
    """ARKit camelCase → Live Link PascalCase (jawOpen → JawOpen)."""
    return name[0].upper() + name[1:]


def canonical_name(name: str) -> str | None:
    """The canonical ARKit spelling of `name` (camelCase or PascalCase), or None if unknown."""
    return _BY_LOWER.get(name.strip().lower())


def suggest(name: str) -> str:
    """A 'did you mean' hint for an unknown blendshape name, or '' when nothing is close."""
    import difflib

    close = difflib.get_close_matches(name.lower(), list(_BY_LOWER), n=1, cutoff=0.7)
    return f" (did you mean {_BY_LOWER[close[0]]!r}?)" if close else ""
