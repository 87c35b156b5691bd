"""Poses and the mapping derived from them.

The user poses the face (keyboard nudges with torque on, or by hand with torque off) and saves
named poses: "neutral", and for each blendshape the face should show, its extreme ("jawOpen"
means jawOpen = 1; "jawOpen@0.5" is a half-way pose that bends the curve). Poses are joint
degrees per servo, kept in the profile.

Each servo's mapping then follows from how far it moves from neutral in each blendshape's pose:

* the blendshape that moves it furthest up is its positive reference: weight 1, and the curve
  reaches that pose's angle at activation 1 (the furthest down, likewise, at −1);
* every other blendshape gets the weight that reproduces its own pose on that curve (a pose
  that moves the servo half as far gets weight 0.5; one that moves it the other way a
  negative weight);
* partial poses of a reference blendshape add curve points (a linkage that is not linear);
* where several blendshapes push the same way at once (a smile on both sides), the curve goes on
  rising past activation 1, as the poses add up, until the servo's calibrated limit.

A servo that no blendshape pose moves gets no mapping (it holds neutral).
"""

from __future__ import annotations

import logging
from collections.abc import Mapping
from dataclasses import dataclass, field

from animaface.controller.profile import HeadProfile, Servo, parse_profile
from animaface.controller.arkit import ARKIT_INDEX, canonical_name
from animaface.controller.errors import AnimafaceError

log = logging.getLogger(__name__)

NEUTRAL = "neutral"
MIN_MOVE_DEG = 0.5  # a servo that moves less than this in a pose does not take part in it


class PoseError(AnimafaceError):
    """A pose name or angle that cannot be used."""


@dataclass(frozen=True)
class PoseName:
    """A pose's meaning: neutral, a blendshape at some value, or a free name (kept, not mapped)."""

    text: str
    blendshape: str | None
    value: float = 1.0


def parse_pose_name(text: str) -> PoseName:
    """'neutral', 'jawOpen', 'JawOpen@0.5' (canonicalised) or a free name like 'smile_big'."""
    raw = text.strip()
    if raw.lower() == NEUTRAL:
        return PoseName(NEUTRAL, None)
    base, _, value = raw.partition("@")
    canon = canonical_name(base)
    if canon is None:
        if value:
            raise PoseError(f"pose {raw!r}: {base!r} is not an ARKit blendshape name, so it cannot have a value")
        return PoseName(raw, None)
    v = 1.0
    if value:
        try:
            v = float(value)
        except ValueError:
            raise PoseError(f"pose {raw!r}: the value after @ must be a number in (0, 1]") from None
        if not 0.0 < v <= 1.0:
            raise PoseError(f"pose {raw!r}: the value after @ must be in (0, 1]")
    return PoseName(canon if v == 1.0 else f"{canon}@{v:g}", canon, v)


def pose_checklist(profile: HeadProfile) -> list[str]:
    """The poses to record for this head: neutral, then every blendshape its mappings use
    (in ARKit order), then any other pose already recorded."""
    shapes = {b for s in profile.servos if s.mapping for b in s.mapping.weights}
    shapes |= {p.blendshape for p in map(parse_pose_name, profile.poses or {}) if p.blendshape and p.value == 1.0}
    ordered = [NEUTRAL] + sorted(shapes, key=lambda b: ARKIT_INDEX[b])
    extra = [k for k in (profile.poses or {}) if k not in ordered]
    return ordered + extra


@dataclass
class _Side:
    ref: str | None = None
    reach: float = 0.0
    partial: list[tuple[float, float]] = field(default_factory=list)


def derive_mapping(servo: Servo, neutral_deg: float, poses: Mapping[str, Mapping[str, float]]) -> tuple[dict[str, float], list[tuple[float, float]]] | None:
    """(weights, curve) for one servo from the blendshape poses, or None if none moves it."""
    full: dict[str, float] = {}
    partial: dict[str, list[tuple[float, float]]] = {}
    for text, angles in poses.items():
        p = parse_pose_name(text)
        if p.blendshape is None or servo.name not in angles:
            continue
        delta = angles[servo.name] - neutral_deg
        if p.value == 1.0:
            full[p.blendshape] = delta
        else:
            partial.setdefault(p.blendshape, []).append((p.value, delta))
    moving = {b: d for b, d in full.items() if abs(d) >= MIN_MOVE_DEG}
    if not moving:
        return None
    up, down = _Side(), _Side()
    for b, d in moving.items():
        if d > 0 and d > up.reach:
            up.ref, up.reach = b, d
        elif d < 0 and d < down.reach:
            down.ref, down.reach = b, d
    weights: dict[str, float] = {}
    for b, d in moving.items():
        weights[b] = round(d / up.reach if d > 0 else d / abs(down.reach), 4)
    lo_room, hi_room = servo.min_deg - neutral_deg, servo.max_deg - neutral_deg
    curve: list[tuple[float, float]] = [(0.0, 0.0)]
    if up.ref is not None:
        pts = sorted((v, d) for v, d in partial.get(up.ref, []) if 0 < v < 1)
        curve += pts + [(1.0, up.reach)]
        total = sum(w for w in weights.values() if w > 0)
        if total > 1.0 + 1e-6:
            x0, y0 = curve[-2]
            slope = (up.reach - y0) / (1.0 - x0)
            curve.append((round(total, 4), min(up.reach + slope * (total - 1.0), hi_room)))
    if down.ref is not None:
        pts = sorted((-v, d) for v, d in partial.get(down.ref, []) if 0 < v < 1)
        neg: list[tuple[float, float]] = [(-1.0, down.reach)] + pts
        total = -sum(w for w in weights.values() if w < 0)
        if total > 1.0 + 1e-6:
            x0, y0 = neg[1] if len(neg) > 1 else (0.0, 0.0)
            slope = (y0 - down.reach) / (x0 + 1.0)
            neg.insert(0, (round(-total, 4), max(down.reach - slope * (total - 1.0), lo_room)))
        curve = neg + curve
    curve = [(round(x, 4), round(min(max(y, lo_room), hi_room), 3)) for x, y in curve]
    if len(curve) < 2:
        return None
    return weights, curve


def set_poses(profile: HeadProfile, poses: Mapping[str, Mapping[str, float]], *, derive: bool = True) -> tuple[HeadProfile, list[str]]:
    """The profile with these poses added (same names replaced); neutral sets each servo's
    neutral_deg; with `derive`, the mappings come from the blendshape poses. Returns notes."""
    notes: list[str] = []
    data = profile.model_dump(mode="json", exclude_none=True)
    merged: dict[str, dict[str, float]] = {k: dict(v) for k, v in (data.get("poses") or {}).items()}
    for text, angles in poses.items():
        name = parse_pose_name(text).text
        for servo_name, deg in angles.items():
            s = profile.servo(servo_name) if servo_name in profile.servo_names else None
            if s is None:
                raise PoseError(f"pose {name!r}: no servo {servo_name!r}; this head has {', '.join(profile.servo_names)}")
            if not s.min_deg - 1e-6 <= deg <= s.max_deg + 1e-6:
                raise PoseError(f"pose {name!r}: {servo_name} at {deg:g}° is outside its calibrated "
                                f"{s.min_deg:g}..{s.max_deg:g}°")
        merged.setdefault(name, {}).update({k: round(float(v), 3) for k, v in angles.items()})
    data["poses"] = merged
    neutral = merged.get(NEUTRAL, {})
    by_name = {s.name: s for s in profile.servos}
    for s in data["servos"]:
        if s["name"] in neutral:
            s["neutral_deg"] = neutral[s["name"]]
    has_shapes = any(parse_pose_name(k).blendshape for k in merged)
    if derive and has_shapes:
        for s in data["servos"]:
            servo = by_name[s["name"]]
            n = s["neutral_deg"]
            got = derive_mapping(servo, n, merged)
            if got is None:
                if s.pop("mapping", None) is not None:
                    notes.append(f"{s['name']}: no blendshape pose moves it, so it has no mapping now (holds neutral)")
            else:
                s["mapping"] = {"weights": got[0], "curve": [list(p) for p in got[1]]}
    elif derive:
        notes.append("no blendshape poses yet: mappings left as they were")
    return parse_profile(data, profile.name), notes


def pose_angles(profile: HeadProfile, name: str) -> dict[str, float]:
    """A recorded pose, with every servo it leaves out at neutral."""
    poses = profile.poses or {}
    if name not in poses:
        raise PoseError(f"head {profile.name!r} has no pose {name!r}; recorded: {', '.join(poses) or 'none'}")
    return {s.name: poses[name].get(s.name, s.neutral_deg) for s in profile.servos}


def parse_assignments(text: str) -> tuple[str, dict[str, float]]:
    """'jawOpen: jaw=28, lip_lower=6' → ('jawOpen', {...}) (the --set flag's format)."""
    name, sep, rest = text.partition(":")
    if not sep or not name.strip():
        raise PoseError(f"--set {text!r}: write POSE: SERVO=DEG, SERVO=DEG (e.g. 'jawOpen: jaw=28')")
    angles: dict[str, float] = {}
    for part in rest.split(","):
        if not part.strip():
            continue
        servo, eq, deg = part.partition("=")
        if not eq:
            raise PoseError(f"--set {text!r}: {part.strip()!r} is not SERVO=DEG")
        try:
            angles[servo.strip()] = float(deg)
        except ValueError:
            raise PoseError(f"--set {text!r}: {deg.strip()!r} is not a number of degrees") from None
    return parse_pose_name(name).text, angles


@dataclass
class Poser:
    """The posing screen's state: which servo is selected, where every servo is told to be."""

    profile: HeadProfile
    goals: dict[str, float]
    selected: int = 0
    fine_deg: float = 0.5
    coarse_deg: float = 5.0

    @classmethod
    def at_neutral(cls, profile: HeadProfile, **kw: float) -> Poser:
        return cls(profile, {s.name: s.neutral_deg for s in profile.servos}, **kw)  # type: ignore[arg-type]

    @property
    def name(self) -> str:
        return self.profile.servos[self.selected].name

    def select(self, step: int) -> None:
        self.selected = (self.selected + step) % len(self.profile.servos)

    def nudge(self, steps: float, coarse: bool = False) -> float:
        """Move the selected servo's goal, inside its calibrated range; returns the new goal."""
        s = self.profile.servos[self.selected]
        delta = steps * (self.coarse_deg if coarse else self.fine_deg)
        self.goals[s.name] = round(min(max(self.goals[s.name] + delta, s.min_deg), s.max_deg), 3)
        return self.goals[s.name]

    def load(self, angles: Mapping[str, float]) -> None:
        for k, v in angles.items():
            if k in self.goals:
                s = self.profile.servo(k)
                self.goals[k] = min(max(v, s.min_deg), s.max_deg)

