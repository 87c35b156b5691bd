"""Head profiles: the one YAML file that says what servos a head has and how the face maps to them.

Calibration writes a profile; everything else reads it. Every angle is in joint degrees
(after direction and homing, which only the hardware drivers apply).
"""

from __future__ import annotations

from pathlib import Path
from typing import Literal

import numpy as np
import yaml
from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator, model_validator

from animaface.controller.arkit import canonical_name, suggest
from animaface.controller.bus.tables import models_of
from animaface.controller.errors import ProfileError

SCHEMA_VERSION = 1

DYNAMIXEL_MODELS = tuple(m.name for m in models_of("dynamixel"))  # X series and the PWM bridge
FEETECH_MODELS = tuple(m.name for m in models_of(("sts", "scs")))
SIM_MODELS = ("sim",)
MODELS_BY_BUS: dict[str, tuple[str, ...]] = {
    "sim": SIM_MODELS,
    "dynamixel": DYNAMIXEL_MODELS,
    "feetech": FEETECH_MODELS,
}


class _Strict(BaseModel):
    # inf and NaN are refused everywhere: a range of ±inf would let any angle through
    model_config = ConfigDict(extra="forbid", frozen=True, allow_inf_nan=False)


class Latency(_Strict):
    """Servo response model: a pure dead time, then a first-order lag."""

    dead_time_s: float = Field(ge=0.0, le=0.5)
    time_constant_s: float = Field(ge=0.0, le=1.0)

    @property
    def total_s(self) -> float:
        """The lead that compensation gives this servo: dead time plus time constant."""
        return self.dead_time_s + self.time_constant_s


class Mapping(_Strict):
    """Blendshapes → one servo: activation = Σ weight·value, then a piecewise-linear curve.

    The curve's points are (activation, degrees from neutral); between points it is linear and
    beyond the ends it holds the end value, so it can describe a linkage's nonlinearity.
    """

    weights: dict[str, float]
    curve: list[tuple[float, float]] = Field(default=[(0.0, 0.0), (1.0, 1.0)], min_length=2)

    @field_validator("weights")
    @classmethod
    def _known_channels(cls, weights: dict[str, float]) -> dict[str, float]:
        out: dict[str, float] = {}
        for name, w in weights.items():
            canon = canonical_name(name)
            if canon is None:
                raise ValueError(f"{name!r} is not an ARKit blendshape name{suggest(name)}")
            if not np.isfinite(w):
                raise ValueError(f"weight of {name!r} must be a finite number")
            out[canon] = float(w)
        if not out:
            raise ValueError("needs at least one blendshape weight")
        return out

    @field_validator("curve")
    @classmethod
    def _increasing(cls, curve: list[tuple[float, float]]) -> list[tuple[float, float]]:
        xs = [p[0] for p in curve]
        if not all(np.isfinite(v) for p in curve for v in p):
            raise ValueError("curve points must be finite numbers")
        if any(b <= a for a, b in zip(xs, xs[1:])):
            raise ValueError("curve activations (first numbers) must strictly increase")
        return curve


class Servo(_Strict):
    """One servo: identity on the bus, calibrated range, motion limits, latency, mapping."""

    name: str = Field(pattern=r"^[A-Za-z][A-Za-z0-9_]*$")
    id: int = Field(ge=0, le=252)
    model: str
    direction: Literal[1, -1] = 1
    neutral_deg: float = Field(ge=-360.0, le=360.0)
    min_deg: float = Field(ge=-360.0, le=360.0)
    max_deg: float = Field(ge=-360.0, le=360.0)
    max_speed_dps: float = Field(gt=0.0, le=5000.0)
    max_accel_dps2: float = Field(gt=0.0, le=1e6)
    latency: Latency
    torque_limit_nm: float = Field(default=0.5, gt=0.0)
    homing_offset: int = 0
    # The value calibration left in the servo's own Homing Offset register (ticks, in the servo's
    # convention); `calibrate verify` checks the servo still holds it. None: not calibrated, not checked.
    eeprom_homing_offset: int | None = None
    mapping: Mapping | None = None
    sim_joint: str | None = None  # the MuJoCo face joint this servo stands for; default: its name
    # A servo found limp while driven (its power was cut, it was reset): False leaves it limp and
    # reports it; True prepares it again and restores its torque (it then moves to its next goal
    # at the speed limit). Only for joints that are safe to re-energise unattended.
    restore_torque: bool = False

    @property
    def joint(self) -> str:
        """The sim face joint that plays this servo (`sim_joint`, or the servo's own name)."""
        return self.sim_joint or self.name

    @model_validator(mode="after")
    def _range(self) -> "Servo":
        if not self.min_deg < self.max_deg:
            raise ValueError(f"min_deg ({self.min_deg}) must be below max_deg ({self.max_deg})")
        if not self.min_deg <= self.neutral_deg <= self.max_deg:
            raise ValueError(
                f"neutral_deg ({self.neutral_deg}) must lie within min_deg..max_deg "
                f"({self.min_deg}..{self.max_deg})"
            )
        if self.mapping is not None:
            for _, deg in self.mapping.curve:
                angle = self.neutral_deg + deg
                if not self.min_deg - 1e-9 <= angle <= self.max_deg + 1e-9:
                    raise ValueError(
                        f"mapping curve reaches {angle:g}° (neutral {self.neutral_deg:g} + {deg:g}), "
                        f"outside min_deg..max_deg ({self.min_deg:g}..{self.max_deg:g}); "
                        "shrink the curve or widen the calibrated range"
                    )
        return self


class BusSettings(_Strict):
    """How to reach the servos: which bus, which port, how fast."""

    kind: Literal["sim", "dynamixel", "feetech"]
    port: str | None = None
    baud: int = Field(default=1_000_000, gt=0)
    protocol: Literal["2.0", "sts", "scs"] | None = None
    timeout_ms: float = Field(default=10.0, gt=0.0, le=1000.0)
    # The USB adapter's latency timer: replies are waited for 2 × this + 1 ms beyond wire time
    # (capped by timeout_ms). 1 for an FTDI adapter set as docs/hardware.md says; 16 if it is not.
    latency_timer_ms: float = Field(default=1.0, gt=0.0, le=500.0)


class HeadProfile(_Strict):
    """A whole head: bus, servos (with their mappings) and control rate."""

    schema_version: int = SCHEMA_VERSION
    name: str
    description: str = ""
    bus: BusSettings
    control_rate_hz: float = Field(default=100.0, gt=1.0, le=1000.0)
    servos: list[Servo] = Field(min_length=1)
    # Named poses from `calibrate pose`: pose name → servo name → joint degrees. "neutral" is the
    # rest pose; an ARKit name ("jawOpen", or "jawOpen@0.5" for a partial one) is that blendshape's
    # pose, from which the servos' mappings are derived. None: no poses recorded.
    poses: dict[str, dict[str, float]] | None = None

    @field_validator("schema_version")
    @classmethod
    def _version(cls, v: int) -> int:
        if v != SCHEMA_VERSION:
            raise ValueError(f"this animaface reads schema_version {SCHEMA_VERSION}, not {v}")
        return v

    @model_validator(mode="after")
    def _consistent(self) -> "HeadProfile":
        names = [s.name for s in self.servos]
        dup = {n for n in names if names.count(n) > 1}
        if dup:
            raise ValueError(f"servo names must be unique; repeated: {', '.join(sorted(dup))}")
        joints = [s.joint for s in self.servos]
        shared = {j for j in joints if joints.count(j) > 1}
        if shared:
            raise ValueError(f"two servos play the same sim joint ({', '.join(sorted(shared))}); give each "
                             "its own sim_joint")
        ids = [s.id for s in self.servos]
        dup_ids = {i for i in ids if ids.count(i) > 1}
        if dup_ids:
            raise ValueError(f"servo ids must be unique on one bus; repeated: {sorted(dup_ids)}")
        for pose, angles in (self.poses or {}).items():
            unknown = sorted(set(angles) - set(names))
            if unknown:
                raise ValueError(f"pose {pose!r} names servo(s) {', '.join(unknown)}, which this head does not "
                                 f"have; its servos are {', '.join(names)}")
            if not all(np.isfinite(v) for v in angles.values()):
                raise ValueError(f"pose {pose!r}: angles must be finite numbers")
        allowed = MODELS_BY_BUS[self.bus.kind]
        for s in self.servos:
            if s.model not in allowed:
                raise ValueError(
                    f"servo {s.name!r} has model {s.model!r}, which a {self.bus.kind} bus does not "
                    f"drive; use one of {', '.join(allowed)}"
                )
        return self

    def servo(self, name: str) -> Servo:
        """The servo called `name`."""
        for s in self.servos:
            if s.name == name:
                return s
        raise KeyError(name)

    @property
    def servo_names(self) -> tuple[str, ...]:
        return tuple(s.name for s in self.servos)

    @property
    def control_period_s(self) -> float:
        return 1.0 / self.control_rate_hz


def shipped_profiles() -> dict[str, Path]:
    """The head profiles that ship with animaface, by name (file stem): in heads/ beside this module,
    where importlib.resources would find them in an installed package (it costs 6 ms to import)."""
    heads = Path(__file__).parent / "heads"
    return {p.stem: p for p in heads.iterdir() if p.name.endswith(".yaml")}


def resolve_profile_path(name_or_path: str | Path) -> Path:
    """A shipped profile's name (`sim`) or a path to a YAML file → the file's path."""
    path = Path(name_or_path)
    looks_like_file = path.suffix.lower() in (".yaml", ".yml") or len(path.parts) > 1 or path.is_file()
    if looks_like_file:
        if not path.is_file():
            raise ProfileError(f"{path}: head profile not found; give a YAML file or one of: "
                               f"{', '.join(sorted(shipped_profiles()))}")
        return path
    shipped = shipped_profiles()
    if str(name_or_path) in shipped:
        return shipped[str(name_or_path)]
    raise ProfileError(f"{name_or_path!r} is neither a head profile file nor a shipped profile; "
                       f"use a .yaml path or one of: {', '.join(sorted(shipped))}")


def _loc(loc: tuple[int | str, ...], raw: object) -> str:
    """A pydantic error location as a YAML path, naming servos by name where possible."""
    parts: list[str] = []
    node = raw
    for key in loc:
        if isinstance(key, int):
            name = node[key].get("name") if isinstance(node, list) and key < len(node) and isinstance(node[key], dict) else None
            parts[-1] += f"[{key}]" + (f" ({name})" if name else "")
        else:
            parts.append(str(key))
        try:
            node = node[key]  # type: ignore[index]
        except (KeyError, IndexError, TypeError):
            node = None
    return ".".join(parts) or "(top level)"


def parse_profile(raw: object, source: str) -> HeadProfile:
    """Validate a profile already read from YAML; errors name `source`, the field and the fix."""
    if not isinstance(raw, dict):
        raise ProfileError(f"{source}: a head profile is a YAML mapping (name:, bus:, servos:); see docs/head-profile.md")
    try:
        return HeadProfile.model_validate(raw)
    except ValidationError as err:
        lines = []
        for e in err.errors():
            msg = e["msg"].removeprefix("Value error, ")
            if e["type"] == "extra_forbidden":
                msg = "unknown field; remove it or check its spelling in docs/head-profile.md"
            elif e["type"] == "missing":
                msg = "required field is missing; add it (see docs/head-profile.md)"
            lines.append(f"{source}: {_loc(tuple(e['loc']), raw)}: {msg}")
        raise ProfileError("\n".join(lines)) from None


def load_profile(name_or_path: str | Path) -> HeadProfile:
    """Read and validate a head profile by shipped name or path."""
    path = resolve_profile_path(name_or_path)
    try:
        raw = yaml.safe_load(path.read_text(encoding="utf-8"))
    except yaml.YAMLError as err:
        mark = getattr(err, "problem_mark", None)
        where = f" line {mark.line + 1}, column {mark.column + 1}" if mark else ""
        raise ProfileError(f"{path}:{where}: not valid YAML ({getattr(err, 'problem', err)}); fix the syntax") from None
    except (OSError, UnicodeDecodeError) as err:
        raise ProfileError(f"{path}: cannot read head profile ({err})") from None
    return parse_profile(raw, str(path))


def dump_profile(profile: HeadProfile) -> str:
    """The profile as YAML text, in field order, that load_profile reads back unchanged."""
    data = profile.model_dump(mode="json", exclude_none=True)
    return yaml.safe_dump(data, sort_keys=False, allow_unicode=True)
