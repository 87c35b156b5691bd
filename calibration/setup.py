"""Servo set-up, one servo at a time: find it wherever it is, give it the head's ID and baud rate.

A servo out of the box answers at ID 1 and the factory baud rate; one from another project can
be anywhere. Set-up looks at the usual places first (factory ID and baud, then the head's),
then every ID at every baud rate, refuses to go on when more than one servo answers (it could
not know which one to change) or when answers come back garbled (two servos sharing an ID),
then writes ID, Return Delay Time 0, position mode and baud rate, and reads everything back
at the new address.
"""

from __future__ import annotations

import logging
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass, field

from animaface.calibration.busio import (
    POSITION_MODE,
    BusOptions,
    change_baud,
    change_id,
    open_single,
)
from animaface.controller.profile import HeadProfile
from animaface.controller.bus import dynamixel, feetech
from animaface.controller.bus.base import Found, Probe
from animaface.controller.bus.serial_bus import SerialBus
from animaface.controller.bus.tables import FACTORY_BAUD, FACTORY_ID, ServoModel, model_by_number, models_of
from animaface.controller.bus.tables import model as lookup_model
from animaface.controller.errors import AnimafaceError

log = logging.getLogger(__name__)

ALL_IDS = range(0, 253)


class SetupError(AnimafaceError):
    """Set-up cannot go on; the message says what the user has to change on the bench."""


@dataclass(frozen=True)
class Family:
    """How to look for one vendor's servos."""

    kind: str
    label: str
    bauds: tuple[int, ...]
    scan: Callable[[str, Iterable[int], Iterable[int], float], list[Found]]
    probe: Callable[[str, int, int, float, int], Probe]


FAMILIES = {
    "dynamixel": Family("dynamixel", "Dynamixel (Protocol 2.0)", dynamixel.DYNAMIXEL_SCAN_BAUDS,
                        dynamixel.scan, dynamixel.probe),
    "feetech": Family("feetech", "Feetech (STS/SCS)", feetech.FEETECH_SCAN_BAUDS, feetech.scan, feetech.probe),
}


@dataclass
class SetupResult:
    """What set-up found and changed on one servo."""

    name: str
    model: str
    found_id: int
    found_baud: int
    id: int
    baud: int
    changes: list[str] = field(default_factory=list)

    def summary(self) -> str:
        done = "; ".join(self.changes) if self.changes else "already set up, nothing to change"
        return f"{self.name}: {self.model} found at ID {self.found_id}, {self.found_baud} baud → {done}"


def baud_order(kind: str, head_baud: int, extra: Sequence[int] = ()) -> list[int]:
    """Baud rates to look at, most likely first: factory, the head's, then every other."""
    order = [FACTORY_BAUD[kind], head_baud, *extra, *FAMILIES[kind].bauds]
    return list(dict.fromkeys(order))


def describe(found: Sequence[Found]) -> str:
    return ", ".join(f"ID {f.id} at {f.baud} baud ({f.model or f'model number {f.model_number}'})" for f in found)


def _found(kind: str, sid: int, baud: int, probe: Probe) -> Found:
    """A probe's clean answer as a scan result (Feetech: the model number's byte order tells STS from SCS)."""
    number = probe.model_number or 0
    if kind == "dynamixel":
        m = model_by_number("dynamixel", number)
        return Found("2.0", baud, sid, number, m.name if m else None)
    for m in models_of(("sts", "scs")):
        if int.from_bytes(number.to_bytes(2, "little"), m.byteorder) == m.model_number:
            return Found(m.family, baud, sid, m.model_number, m.name)
    return Found("feetech", baud, sid, number, None)


@dataclass
class Search:
    """What a search found, and which (ID, baud) places it probed patiently (and which of those
    answered only with garbage: two servos sharing the ID)."""

    found: list[Found]
    probed: set[tuple[int, int]] = field(default_factory=set)
    garbled: set[tuple[int, int]] = field(default_factory=set)


def find_servos(kind: str, port: str, head_baud: int, *, ids: Iterable[int] = ALL_IDS,
                bauds: Sequence[int] | None = None, likely_ids: Sequence[int] = (FACTORY_ID,),
                options: BusOptions = BusOptions()) -> Search:
    """Every servo of this family that answers at the likely baud rates, or (if none does) at any.

    The likely places (`likely_ids` at the first two baud rates) are probed patiently first, so a
    slow adapter or a busy machine cannot hide a servo that is there; then every ID at those
    two baud rates is scanned quickly, so a second servo left connected is seen; other baud
    rates only when those two are empty.
    """
    fam = FAMILIES[kind]
    id_list = list(ids)
    order = list(bauds) if bauds else baud_order(kind, head_baud)
    likely, rest = order[:2], order[2:]
    search = Search([])
    found: dict[tuple[int, int], Found] = {}
    for baud in likely:
        for sid in dict.fromkeys(likely_ids):
            if sid in id_list:
                p = fam.probe(port, sid, baud, options.probe_timeout_ms, 1)
                search.probed.add((sid, baud))
                if p.answered:
                    found[(sid, baud)] = _found(kind, sid, baud, p)
                elif p.garbled:
                    search.garbled.add((sid, baud))
    for f in fam.scan(port, id_list, likely, options.scan_timeout_ms):
        found.setdefault((f.id, f.baud), f)
    search.found = list(found.values())
    if found or not rest:
        return search
    for baud in rest:
        got = fam.scan(port, id_list, [baud], options.scan_timeout_ms)
        if got:
            search.found = got
            break
    return search


def garbled_at(kind: str, port: str, places: Iterable[tuple[int, int]], options: BusOptions) -> list[tuple[int, int]]:
    """(ID, baud) places where PINGs get only garbled answers: two servos share that ID."""
    bad = []
    for sid, baud in dict.fromkeys(places):
        p = FAMILIES[kind].probe(port, sid, baud, options.probe_timeout_ms, 3)
        if p.garbled and not p.answered:
            bad.append((sid, baud))
    return bad


def _explain_nothing(profile: HeadProfile, name: str, port: str, ids: Sequence[int], options: BusOptions) -> SetupError:
    """No servo of the head's family answered: look for garbling and for the other family."""
    kind = profile.bus.kind
    servo = profile.servo(name)
    places = [(FACTORY_ID, FACTORY_BAUD[kind]), (servo.id, profile.bus.baud)]
    clash = garbled_at(kind, port, places, options)
    if clash:
        where = ", ".join(f"ID {i} at {b} baud" for i, b in clash)
        return SetupError(f"{port}: answers at {where} come back garbled: two or more servos share that ID and "
                          f"talk at once. Connect only the {name} servo and run set-up again")
    other = "feetech" if kind == "dynamixel" else "dynamixel"
    stray = FAMILIES[other].scan(port, [FACTORY_ID, servo.id], [FACTORY_BAUD[other], profile.bus.baud],
                                 options.scan_timeout_ms)
    if stray:
        return SetupError(f"{port}: the servo that answers is a {FAMILIES[other].label} servo ({describe(stray)}), "
                          f"but head {profile.name!r} is on a {kind} bus; connect the {servo.model} for {name} "
                          "or fix bus.kind in the profile")
    return SetupError(f"{port}: no servo answers (IDs {ids[0]}..{ids[-1]}, every {kind} baud rate). Check that "
                      f"only the {name} servo is connected, that it has power (servos need their own supply), "
                      "and the adapter's TTL/RS-485 setting")


def _check_target_free(kind: str, port: str, target: int, bauds: Iterable[int], name: str,
                       options: BusOptions) -> None:
    for baud in dict.fromkeys(bauds):
        p = FAMILIES[kind].probe(port, target, baud, options.probe_timeout_ms, 1)
        if p.answered or p.garbled:
            raise SetupError(f"ID {target} is already taken on {port} (a servo answers there at {baud} baud): two "
                             f"servos would share it. Disconnect every servo but {name} and run set-up again")


def _set_register(bus: SerialBus, name: str, register: str, value: int, label: str, changes: list[str]) -> None:
    """Write a register if it differs (torque off first: EEPROM), noting the change."""
    old = bus.read(name, register)
    if old == value:
        return
    if bus.read(name, "torque_enable"):
        bus.set_torque(False, (name,))
    bus.write(name, register, value)
    changes.append(f"{label} {old} → {value}")


def _verify(bus: SerialBus, name: str, servo_id: int, baud: int, model: ServoModel) -> None:
    """Read back everything set-up wrote; several reads so a second servo at this ID shows up."""
    problems = []
    number = None
    for _ in range(3):
        number = bus.read(name, "model_number")
    if number != model.model_number:
        problems.append(f"model number {number}, expected {model.model_number}")
    if bus.read(name, "id") != servo_id:
        problems.append(f"ID reads {bus.read(name, 'id')}")
    if model.baud_rates.get(bus.read(name, "baud_rate")) != baud:
        problems.append(f"baud rate register reads {bus.read(name, 'baud_rate')}")
    if bus.read(name, "return_delay_time") != 0:
        problems.append("return delay time is not 0")
    if model.family in POSITION_MODE and bus.read(name, "operating_mode") != POSITION_MODE[model.family]:
        problems.append("not in position mode")
    if bus.stats["corrupt"]:
        problems.append(f"{bus.stats['corrupt']} garbled answers (another servo with ID {servo_id}?)")
    if problems:
        raise SetupError(f"servo {name!r} at ID {servo_id}, {baud} baud: read-back failed: {'; '.join(problems)}; "
                         "connect only this servo and run set-up again")


def setup_servo(profile: HeadProfile, name: str, port: str, *, ids: Iterable[int] = ALL_IDS,
                bauds: Sequence[int] | None = None, options: BusOptions = BusOptions()) -> SetupResult:
    """Find the one connected servo and give it `name`'s ID, the head's baud rate, Return Delay
    Time 0 and position mode; read it all back. Raises SetupError with what to do on the bench."""
    kind = profile.bus.kind
    if kind not in FAMILIES:
        raise SetupError(f"head {profile.name!r} has a {kind} bus; set-up is for dynamixel and feetech heads")
    try:
        servo = profile.servo(name)
    except KeyError:
        raise SetupError(f"head {profile.name!r} has no servo {name!r}; it has {', '.join(profile.servo_names)}") from None
    model = lookup_model(servo.model)
    head_baud = profile.bus.baud
    model.baud_register_value(head_baud)  # the head's baud must be one this model can run at
    id_list = list(ids)
    search = find_servos(kind, port, head_baud, ids=id_list, bauds=bauds, likely_ids=(FACTORY_ID, servo.id),
                         options=options)
    found = search.found
    if not found:
        raise _explain_nothing(profile, name, port, id_list, options)
    if len(found) > 1:
        raise SetupError(f"{port}: more than one servo answers: {describe(found)}. Set-up changes one servo at a "
                         f"time; connect only the {name} servo and run it again")
    f = found[0]
    if f.model != model.name:
        what = f.model or f"an unknown servo (model number {f.model_number})"
        raise SetupError(f"the connected servo is {what}, but the profile says {name} is a {model.name}: connect "
                         f"the right servo, or fix servos[{name}].model in the profile")
    if f.id != servo.id:  # patiently, even where the quick scan saw nobody: a slow adapter can hide a servo
        places = [(servo.id, b) for b in (f.baud, head_baud)]
        if any(p in search.garbled for p in places):
            raise SetupError(f"ID {servo.id} is already taken on {port} by two servos at once (garbled answers); "
                             f"disconnect every servo but {name} and run set-up again")
        unprobed = [b for sid, b in places if (sid, b) not in search.probed]
        _check_target_free(kind, port, servo.id, unprobed, name, options)
    result = SetupResult(name, model.name, f.id, f.baud, servo.id, head_baud)
    bus = open_single(kind, port, f.baud, model, f.id, name, options)
    try:
        if bus.read(name, "torque_enable"):
            bus.set_torque(False, (name,))
        if f.id != servo.id:
            bus = change_id(bus, name, servo.id, options)
            result.changes.append(f"ID {f.id} → {servo.id}")
        _set_register(bus, name, "return_delay_time", 0, "return delay", result.changes)
        if model.family in POSITION_MODE:
            _set_register(bus, name, "operating_mode", POSITION_MODE[model.family], "operating mode", result.changes)
        if f.baud != head_baud:
            bus = change_baud(bus, name, head_baud, options)
            result.changes.append(f"baud {f.baud} → {head_baud}")
        _verify(bus, name, servo.id, head_baud, model)
    finally:
        bus.close()
    log.info("%s", result.summary())
    return result
