"""SimBus: the Bus seam implemented by the MuJoCo face, in simulated time.

Goals written to the bus go through each servo's ServoDynamics (dead time, first-order lag,
speed limit) into the face's position actuators, so the controller sees the same late, smooth
response it gets from real servos. Time only moves in `advance(dt_s)`.

Virtual control table (raw integers, joint degrees — no direction or homing in the sim):

    register               access  raw unit
    id                     r       the servo's bus id from the profile
    torque_enable          rw      0 = limp (actuator gives no force), 1 = holding / driving
    goal_position          rw      0.01 degree, signed (writes are clamped to the limits)
    present_position       r       0.01 degree, signed
    present_velocity       r       0.01 degree/s, signed
    present_load           r       0.1 % of the torque limit, signed (-1000..1000)
    moving                 r       1 while |velocity| > 1 degree/s, else 0
    min_position_limit     r       0.01 degree (profile min_deg)
    max_position_limit     r       0.01 degree (profile max_deg)
    hardware_error_status  r       always 0: the sim servo has no faults

Safety: a goal outside the profile's min_deg..max_deg is clamped, +/-inf goes to the nearer
limit, NaN keeps the previous goal; each is logged as a warning (once per servo until a good
goal arrives). So no input, however bad, moves a joint outside its limits.
"""

from __future__ import annotations

import logging
import math
from collections.abc import Mapping
from dataclasses import dataclass
from types import TracebackType
from typing import Literal, Self

import mujoco

from animaface.controller.profile import HeadProfile, Servo
from animaface.controller.bus.base import ServoState
from animaface.controller.errors import AnimafaceError, BusError
from animaface.sim.face import FaceModel
from animaface.sim.servo import ServoDynamics

log = logging.getLogger(__name__)

CENTI = 100.0  # raw position units per degree (and velocity units per degree/s)
MOVING_THRESHOLD_DPS = 1.0
SHUTDOWN_TOLERANCE_DEG = 0.5
SHUTDOWN_MAX_S = 0.5


@dataclass(frozen=True)
class Register:
    """One entry of the SimBus virtual control table."""

    name: str
    access: Literal["r", "rw"]
    unit: str


REGISTERS: dict[str, Register] = {
    r.name: r
    for r in (
        Register("id", "r", "bus id"),
        Register("torque_enable", "rw", "0 or 1"),
        Register("goal_position", "rw", "0.01 deg"),
        Register("present_position", "r", "0.01 deg"),
        Register("present_velocity", "r", "0.01 deg/s"),
        Register("present_load", "r", "0.1 % of torque limit"),
        Register("moving", "r", "0 or 1"),
        Register("min_position_limit", "r", "0.01 deg"),
        Register("max_position_limit", "r", "0.01 deg"),
        Register("hardware_error_status", "r", "bit field, always 0"),
    )
}


def deg_to_raw(deg: float) -> int:
    """Joint degrees → raw position units (0.01 degree)."""
    return int(round(deg * CENTI))


def raw_to_deg(raw: int) -> float:
    """Raw position units (0.01 degree) → joint degrees."""
    return raw / CENTI


class SimBus:
    """A Bus whose servos are the joints of the MuJoCo face (see the module doc for registers)."""

    def __init__(self, profile: HeadProfile, face: FaceModel | None = None) -> None:
        self.profile = profile
        self._servos: dict[str, Servo] = {s.name: s for s in profile.servos}
        self._joint: dict[str, str] = {s.name: s.joint for s in profile.servos}  # servo → face joint
        self._face = face
        self._dyn: dict[str, ServoDynamics] = {}
        self._actuator: dict[str, int] = {}
        self._torque: dict[str, bool] = {name: False for name in self._servos}
        self._goal: dict[str, float] = {s.name: s.neutral_deg for s in profile.servos}
        self._warned: set[tuple[str, str]] = set()
        self._connected = False
        self._t0_s = 0.0
        self._steps = 0
        self._until_s = 0.0

    # ---- the Bus protocol -------------------------------------------------------------------

    @property
    def servo_names(self) -> tuple[str, ...]:
        return tuple(self._servos)

    def connect(self) -> None:
        """Build (or adopt) the face, check every servo has a joint, hold where each joint is.

        Like a servo that powers up where it stands, each joint keeps its present angle; torque
        is on, so the controller can drive at once.
        """
        if self._connected:
            return
        try:
            face = self._face if self._face is not None else FaceModel(self.profile)
        except AnimafaceError as err:
            raise BusError(str(err)) from None
        missing = [n for n in self._servos if self._joint[n] not in face.joint_names]
        if missing:
            raise BusError(
                f"sim face has no joint for servo(s) {', '.join(missing)}; its joints are: "
                f"{', '.join(face.joint_names)}"
            )
        self._face = face
        dt = face.timestep_s
        self._t0_s = self._until_s = face.time_s
        self._steps = 0
        self._actuator = {n: face.actuator_id(self._joint[n]) for n in self._servos}
        for name, servo in self._servos.items():
            here = self._clamp_quiet(name, face.joint_deg(self._joint[name]))
            self._dyn[name] = ServoDynamics.from_servo(
                servo, dt, start_deg=here, plant_lag_s=face.tracking_lag_s
            )
            self._goal[name] = here
            face.set_setpoint_deg(self._joint[name], here)
            face.set_torque(self._joint[name], True)
            self._torque[name] = True
        self._connected = True
        log.debug("sim bus connected: %d servos, timestep %.3g ms", len(self._servos), dt * 1e3)

    def close(self) -> None:
        """Detach from the face; the model stays as it is (inspect it or render it after)."""
        self._connected = False

    def ping(self, name: str) -> bool:
        self._check_names((name,))
        return self._connected

    def read(self, name: str, register: str) -> int:
        """Read one virtual register (see the module doc for units)."""
        self._check_names((name,))
        reg = self._register(register)
        face = self._require_face()
        servo = self._servos[name]
        match reg.name:
            case "id":
                return servo.id
            case "torque_enable":
                return int(self._torque[name])
            case "goal_position":
                return deg_to_raw(self._goal[name])
            case "present_position":
                return deg_to_raw(face.joint_deg(self._joint[name]))
            case "present_velocity":
                return int(round(face.joint_dps(self._joint[name]) * CENTI))
            case "present_load":
                return int(round(self._load(name) * 1000.0))
            case "moving":
                return int(abs(face.joint_dps(self._joint[name])) > MOVING_THRESHOLD_DPS)
            case "min_position_limit":
                return deg_to_raw(servo.min_deg)
            case "max_position_limit":
                return deg_to_raw(servo.max_deg)
            case _:  # hardware_error_status: the sim servo never faults
                return 0

    def write(self, name: str, register: str, value: int) -> None:
        """Write one virtual register; read-only registers and bad values raise BusError."""
        self._check_names((name,))
        reg = self._register(register)
        self._require_face()
        if reg.access != "rw":
            raise BusError(f"register {register!r} of servo {name!r} is read-only")
        if register == "torque_enable":
            if value not in (0, 1):
                raise BusError(f"torque_enable of servo {name!r} takes 0 or 1, not {value!r}")
            self.set_torque(bool(value), (name,))
        else:
            self._set_goal(name, raw_to_deg(value))

    def sync_write_goal(self, targets_deg: Mapping[str, float]) -> None:
        """Goal positions for some or all servos, sent at the present sim time."""
        self._check_names(tuple(targets_deg))
        self._require_face()
        for name, deg in targets_deg.items():
            self._set_goal(name, deg)

    def sync_read_state(self) -> dict[str, ServoState]:
        """Every servo's joint angle, velocity and load, as the sim has them now."""
        face = self._require_face()
        return {
            name: ServoState(
                name=name,
                position_deg=face.joint_deg(self._joint[name]),
                velocity_dps=face.joint_dps(self._joint[name]),
                load=self._load(name),
            )
            for name in self._servos
        }

    def set_torque(self, enabled: bool, names: tuple[str, ...] | None = None) -> None:
        """Torque off: the actuator gives no force. Torque on: hold the present angle."""
        chosen = self.servo_names if names is None else tuple(names)
        self._check_names(chosen)
        face = self._require_face()
        for name in chosen:
            if enabled and not self._torque[name]:
                here = self._clamp_quiet(name, face.joint_deg(self._joint[name]))
                self._dyn[name].hold(self.time_s, here)
                self._goal[name] = here
                face.set_setpoint_deg(self._joint[name], here)
            face.set_torque(self._joint[name], enabled)
            self._torque[name] = enabled

    def safe_shutdown(self) -> None:
        """Drive to neutral (at most ~0.5 s of sim time), then release torque. Never raises."""
        if not self._connected:
            return
        try:
            face = self._require_face()
            driven = [n for n in self._servos if self._torque[n]]
            self.sync_write_goal({n: self._servos[n].neutral_deg for n in driven})
            waited = 0.0
            while waited < SHUTDOWN_MAX_S:
                self.advance(0.01)
                waited += 0.01
                if all(abs(face.joint_deg(self._joint[n]) - self._servos[n].neutral_deg) < SHUTDOWN_TOLERANCE_DEG for n in driven):
                    break
            self.set_torque(False)
        except Exception:  # shutdown must not raise, whatever went wrong before it
            log.exception("sim bus: safe shutdown failed")

    def __enter__(self) -> Self:
        self.connect()
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.safe_shutdown()
        self.close()

    # ---- sim only ---------------------------------------------------------------------------

    @property
    def face(self) -> FaceModel:
        """The MuJoCo face this bus drives (to render or inspect it, also after close)."""
        if self._face is None:
            raise BusError("sim bus has no face yet; call connect() first")
        return self._face

    @property
    def time_s(self) -> float:
        """Sim time in seconds; goals written now are stamped with it."""
        return self._t0_s + self._steps * (self._face.timestep_s if self._face else 0.0)

    def advance(self, dt_s: float) -> None:
        """Run dt_s of sim time: servo dynamics, then physics, one timestep at a time.

        Fractions of a timestep carry over, so many small advances add up exactly.
        """
        if not math.isfinite(dt_s) or dt_s < 0.0:
            raise ValueError(f"advance needs a finite, non-negative dt_s, not {dt_s!r}")
        face = self._require_face()
        ts = face.timestep_s
        self._until_s += dt_s
        target = int(round((self._until_s - self._t0_s) / ts))
        if target <= self._steps:
            return
        model, data = face.model, face.data
        ctrl = data.ctrl
        driven = [(self._dyn[n], self._actuator[n]) for n in self._servos if self._torque[n]]
        rad = math.pi / 180.0
        for k in range(self._steps, target):
            t = self._t0_s + k * ts
            for dyn, a in driven:
                ctrl[a] = dyn.step(t) * rad
            mujoco.mj_step(model, data)
        self._steps = target

    # ---- internals --------------------------------------------------------------------------

    def _require_face(self) -> FaceModel:
        if not self._connected or self._face is None:
            raise BusError("sim bus is not connected; call connect() first (or use it in a with block)")
        return self._face

    def _check_names(self, names: tuple[str, ...]) -> None:
        unknown = [n for n in names if n not in self._servos]
        if unknown:
            raise BusError(
                f"unknown servo {', '.join(map(repr, unknown))} on the sim bus of profile "
                f"{self.profile.name!r}; servos are: {', '.join(self._servos)}"
            )

    def _register(self, register: str) -> Register:
        try:
            return REGISTERS[register]
        except KeyError:
            raise BusError(
                f"the sim bus has no register {register!r}; registers are: {', '.join(REGISTERS)}"
            ) from None

    def _load(self, name: str) -> float:
        torque = self._face.actuator_force_nm(self._joint[name]) if self._face else 0.0
        return max(-1.0, min(1.0, torque / self._servos[name].torque_limit_nm))

    def _clamp_quiet(self, name: str, deg: float) -> float:
        servo = self._servos[name]
        return min(max(deg, servo.min_deg), servo.max_deg)

    def _warn(self, name: str, reason: str, message: str) -> None:
        """Warn once per servo and reason until that servo gets a good goal again."""
        if (name, reason) in self._warned:
            log.debug(message)
        else:
            self._warned.add((name, reason))
            log.warning(message)

    def _set_goal(self, name: str, deg: float) -> None:
        servo = self._servos[name]
        try:
            deg = float(deg)
        except (TypeError, ValueError):
            raise BusError(f"goal for servo {name!r} must be a number, not {deg!r}") from None
        if math.isnan(deg):
            self._warn(name, "nan", f"sim bus: NaN goal for {name!r} ignored; holding {self._goal[name]:g} deg")
            return
        if not servo.min_deg <= deg <= servo.max_deg:
            clamped = self._clamp_quiet(name, deg)
            self._warn(
                name,
                "range",
                f"sim bus: goal {deg:g} deg for {name!r} is outside {servo.min_deg:g}..{servo.max_deg:g}; "
                f"clamped to {clamped:g}",
            )
            deg = clamped
        else:
            self._warned.discard((name, "nan"))
            self._warned.discard((name, "range"))
        self._goal[name] = deg
        self._dyn[name].command(self.time_s, deg)
