"""Reaching servos for calibration: the project's drivers, opened on one servo or a whole head.

Calibration uses the same drivers as the controller (real vendor SDKs, EEPROM rules, Feetech
lock handling), so what it writes is what the controller will read. Two writes the drivers
cannot make are done here: a new ID and a new baud rate. The servo answers those (if at all)
under its new identity, so the write goes out without waiting for a status packet and the
servo is then found again where it now is, and checked there.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Iterable
from dataclasses import dataclass
from typing import Any

from animaface.controller.bus import open_bus
from animaface.controller.bus.serial_bus import SerialBus
from animaface.controller.bus.tables import FACTORY_BAUD, FACTORY_ID, ServoModel
from animaface.controller.bus.tables import model as lookup_model
from animaface.controller.errors import BusError
from animaface.controller.profile import HeadProfile, parse_profile

log = logging.getLogger(__name__)


POSITION_MODE = {"dynamixel": 3, "sts": 0}
"""Operating Mode register value for position control (SCS servos have no such register)."""

EEPROM_SETTLE_S = 0.02  # a servo needs a moment after an EEPROM write before it answers reliably


@dataclass(frozen=True)
class BusOptions:
    """Driver settings calibration passes on: generous by default (calibration is not time-critical;
    a long allowance costs nothing while answers come on time, and survives a busy machine or an
    FTDI adapter still at its 16 ms latency timer)."""

    retries: int = 2
    latency_timer_ms: float = 16.0
    timeout_ms: float = 40.0
    allowance_ms: float = 150.0  # per answer beyond wire time: a laptop busy with other work answers late
    scan_timeout_ms: float = 3.0  # per ID of a wide scan (an absent ID costs this much)
    probe_timeout_ms: float = 30.0  # per look at a likely place: enough for a 16 ms USB latency timer

    def kwargs(self, profile: HeadProfile | None = None) -> dict[str, Any]:
        """Driver arguments; the profile's own latency timer where it asks for a longer wait."""
        timer = max(self.latency_timer_ms, profile.bus.latency_timer_ms if profile is not None else 0.0)
        return {"retries": self.retries, "latency_timer_ms": timer, "shutdown_settle_s": 1.0,
                "allowance_ms": max(self.allowance_ms, 2.0 * timer + 1.0)}


def subset(profile: HeadProfile, names: Iterable[str] | None) -> HeadProfile:
    """The profile with only the named servos (all when None), so a bus can open on part of a head."""
    if names is None:
        return profile
    wanted = list(names)
    unknown = [n for n in wanted if n not in profile.servo_names]
    if unknown:
        raise BusError(f"head {profile.name!r} has no servo {', '.join(map(repr, unknown))}; it has "
                       f"{', '.join(profile.servo_names)}")
    data = profile.model_dump(mode="json", exclude_none=True)
    data["servos"] = [s for s in data["servos"] if s["name"] in wanted]
    if data.get("poses"):
        data["poses"] = {k: {n: v for n, v in a.items() if n in wanted} for k, a in data["poses"].items()}
    return parse_profile(data, profile.name)


def open_head(profile: HeadProfile, port: str | None = None, names: Iterable[str] | None = None, *,
              prepare: bool = True, options: BusOptions = BusOptions()) -> SerialBus:
    """A connected driver for the head (or the named servos of it)."""
    sub = subset(profile, names)
    return open_bus(with_timeout(sub, options.timeout_ms), port, prepare=prepare, **options.kwargs(profile))


def with_timeout(profile: HeadProfile, timeout_ms: float) -> HeadProfile:
    """The profile with at least `timeout_ms` of allowance per answer (a loaded machine answers late)."""
    if profile.bus.timeout_ms >= timeout_ms:
        return profile
    data = profile.model_dump(mode="json", exclude_none=True)
    data["bus"]["timeout_ms"] = timeout_ms
    return parse_profile(data, profile.name)


def single_profile(kind: str, port: str, baud: int, model: ServoModel, sid: int, name: str = "servo",
                   timeout_ms: float = 20.0) -> HeadProfile:
    """A one-servo head for a servo wherever it is (any ID, any baud), with the widest range."""
    half = model.range_deg / 2 - 2 * model.deg_per_tick
    return parse_profile({
        "name": f"setup_{name}",
        "bus": {"kind": kind, "port": port, "baud": baud, "timeout_ms": timeout_ms,
                **({"protocol": model.protocol} if kind == "feetech" else {"protocol": "2.0"})},
        "servos": [{"name": name, "id": sid, "model": model.name, "neutral_deg": 0, "min_deg": -half,
                    "max_deg": half, "max_speed_dps": 100, "max_accel_dps2": 1000,
                    "latency": {"dead_time_s": 0.0, "time_constant_s": 0.0}}],
    }, f"{name} at ID {sid}")


def open_single(kind: str, port: str, baud: int, model: ServoModel | str, sid: int, name: str = "servo",
                options: BusOptions = BusOptions()) -> SerialBus:
    """A connected driver on one servo that changes nothing on connect (prepare=False)."""
    m = lookup_model(model) if isinstance(model, str) else model
    return open_bus(single_profile(kind, port, baud, m, sid, name, options.timeout_ms), prepare=False,
                    **options.kwargs())


def _write_unanswered(bus: SerialBus, name: str, register: str, value: int) -> None:
    """Write a register without waiting for the status packet (which comes, if at all, from the
    servo's new ID or at its new baud rate). Feetech EEPROM: unlock first; the caller locks again
    once it has found the servo where it now is."""
    m = lookup_model(bus.profile.servo(name).model)
    if bus.read(name, "torque_enable"):
        bus.write(name, "torque_enable", 0)
    if m.lock_register is not None:
        bus.write(name, m.lock_register, 0)
    bus.write_unanswered(name, register, value)
    time.sleep(EEPROM_SETTLE_S)
    bus.close()


def _reopen(kind: str, port: str, baud: int, model: ServoModel, sid: int, name: str, what: str,
            options: BusOptions) -> SerialBus:
    """Find the servo at its new ID / baud (a few tries: EEPROM writes take a moment), confirm its ID
    and Baud Rate registers say so, and lock it."""
    last: BusError | None = None
    for _ in range(5):
        try:
            bus = open_single(kind, port, baud, model, sid, name, options)
            break
        except BusError as err:
            last = err
            time.sleep(0.05)
    else:
        raise BusError(f"servo {name!r} does not answer at ID {sid}, {baud} baud after {what} ({last}); "
                       "power-cycle it and run set-up again: it is found at any ID and baud rate")
    for register, want in (("id", sid), ("baud_rate", model.baud_register_value(baud))):
        got = bus.read_confirmed(name, register)
        if got != want:
            bus.close()
            raise BusError(f"servo {name!r} answers at ID {sid}, {baud} baud but its {register} register reads "
                           f"{got}, not {want}; power-cycle it and run set-up again")
    if model.lock_register is not None:
        bus.write(name, model.lock_register, 1)
    return bus


def change_id(bus: SerialBus, name: str, new_id: int, options: BusOptions = BusOptions()) -> SerialBus:
    """Give the servo a new ID; returns a driver on it at that ID (the old one is closed)."""
    servo = bus.profile.servo(name)
    m = lookup_model(servo.model)
    if servo.id == new_id:
        return bus
    kind, port, baud = bus.kind, bus.port_name, bus.baud
    _write_unanswered(bus, name, "id", new_id)
    log.info("servo %r: ID %d → %d", name, servo.id, new_id)
    return _reopen(kind, port, baud, m, new_id, name, f"writing ID {new_id}", options)


def change_baud(bus: SerialBus, name: str, baud: int, options: BusOptions = BusOptions()) -> SerialBus:
    """Set the servo's baud rate; returns a driver on it at that rate (the old one is closed)."""
    servo = bus.profile.servo(name)
    m = lookup_model(servo.model)
    if bus.baud == baud:
        return bus
    try:
        value = m.baud_register_value(baud)
    except ValueError as err:
        raise BusError(f"servo {name!r}: {err}") from None
    kind, port, old = bus.kind, bus.port_name, bus.baud
    _write_unanswered(bus, name, "baud_rate", value)
    log.info("servo %r: %d → %d baud", name, old, baud)
    return _reopen(kind, port, baud, m, servo.id, name, f"setting {baud} baud", options)


def answering(profile: HeadProfile, port: str | None = None, options: BusOptions = BusOptions()) -> tuple[list[str], dict[str, str]]:
    """Which servos of the profile answer at their ID and the head's baud with the right model.

    Returns (names that do, {name: what is wrong} for the others), so a check can go on with
    the servos that are there and name the ones that are not.
    """
    from animaface.controller.bus import dynamixel, feetech

    probe = dynamixel.probe if profile.bus.kind == "dynamixel" else feetech.probe
    where = port or profile.bus.port
    if not where:
        raise BusError(f"head {profile.name!r}: no serial port; set bus.port in the profile or pass --port")
    ok: list[str] = []
    wrong: dict[str, str] = {}
    for s in profile.servos:
        m = lookup_model(s.model)
        p = probe(where, s.id, profile.bus.baud, options.probe_timeout_ms, 2)
        if not p.answered:
            wrong[s.name] = (f"ID {s.id} gives garbled answers at {profile.bus.baud} baud (two servos share it)"
                             if p.garbled else f"no answer at ID {s.id}, {profile.bus.baud} baud")
            continue
        number = p.model_number
        if number is not None and number != m.model_number:
            wrong[s.name] = f"ID {s.id} answers with model number {number}, not {m.model_number} ({m.name})"
            continue
        ok.append(s.name)
    return ok, wrong
