"""A virtual workbench: a head's servos fresh from the box, on the emulator, built into the MuJoCo face.

Calibration is about the things only a real bench has: servos that all answer at ID 1 until
set up, shafts that sit at arbitrary encoder angles when the linkages are assembled (one of
them across the encoder's wrap from 4095 to 0), joints that a hand moves while torque is off,
and mechanics with latency. `VirtualHead` gives the emulator those, so every calibration step
runs against the real vendor SDKs with nothing mocked:

* each servo of a template head is an `EmulatedServo` in factory state (ID 1, factory baud),
  plugged in and unplugged on demand, as the set-up step asks;
* each has a `Linkage`: the shaft's encoder angle at the joint's rest, the joint's stops and
  sense. Present Position is what the servo's encoder would read: the shaft angle plus the
  servo's own Homing Offset register (Dynamixel adds it, Feetech STS subtracts it), wrapped
  into one turn;
* a limp joint sits where the "hand" (`move`, `sweep`) puts it; a joint with torque on is the
  MuJoCo face's joint, driven through a SimBus with the template's latency and speed, so
  latency calibration measures what the sim models.

`animaface calibrate bench` runs one in its own process, with keys to plug servos and sweep.
"""

from __future__ import annotations

import logging
import random
import threading
import time
from collections.abc import Iterable, Mapping
from dataclasses import dataclass
from types import TracebackType
from typing import Any, Self

from animaface.controller.bus.tables import FACTORY_BAUD, FACTORY_ID, ServoModel
from animaface.controller.bus.tables import model as lookup_model
from animaface.controller.profile import HeadProfile, parse_profile
from animaface.sim.emulator import EmulatedServo, Emulator

log = logging.getLogger(__name__)

WRAP_REST_TICKS = 40  # how far before the end of the turn the wrap-straddling linkage rests


@dataclass
class Linkage:
    """One joint as the hand and the face feel it: where the shaft sits at rest, where the stops are."""

    servo: str
    rest_raw: float  # encoder ticks (unwrapped, no homing offset) with the joint at rest
    direction: int  # +1: joint degrees grow with encoder ticks
    lo_deg: float  # mechanical stops, joint degrees from rest
    hi_deg: float
    model: ServoModel
    hand_deg: float = 0.0  # where the hand holds the joint while torque is off
    torque: bool = False

    def raw_at(self, deg: float) -> float:
        """Encoder ticks (unwrapped) with the joint at `deg`."""
        return self.rest_raw + self.direction * deg / self.model.deg_per_tick

    def deg_at(self, raw: float) -> float:
        """Joint degrees at unwrapped encoder ticks `raw`."""
        return self.direction * (raw - self.rest_raw) * self.model.deg_per_tick

    def unwrap(self, ticks: float) -> float:
        """The unwrapped encoder angle nearest the rest angle that reads `ticks` (mod one turn)."""
        r = self.model.resolution
        return self.rest_raw + ((ticks - self.rest_raw + r / 2) % r) - r / 2

    def clamp(self, deg: float) -> float:
        return min(max(deg, self.lo_deg), self.hi_deg)


def register_shift(servo: EmulatedServo) -> int:
    """How the servo's Homing Offset register moves Present Position away from the encoder angle."""
    table = servo.model.table
    if "homing_offset" not in table:
        return 0
    h = servo.get_register("homing_offset")
    return h if servo.model.family == "dynamixel" else -h


def present_ticks(servo: EmulatedServo, raw: float) -> float:
    """Present Position for encoder angle `raw`: shifted by the Homing Offset, wrapped into one turn
    (a potentiometer servo, SCS, cannot wrap: it reads its end stops)."""
    r = servo.model.resolution
    if servo.model.family == "scs":
        return min(max(raw, 0.0), r - 1.0)
    return (raw + register_shift(servo)) % r


def _rest_angles(template: HeadProfile, seed: int, wrap_servo: str | None) -> dict[str, float]:
    """Encoder angles at rest, as assembly left them: arbitrary, but with room for each joint's
    range inside the turn, and one linkage (wrap_servo) across the wrap."""
    rng = random.Random(seed)
    out: dict[str, float] = {}
    for s in template.servos:
        m = lookup_model(s.model)
        r = m.resolution
        lo = abs(min(s.min_deg, 0.0)) / m.deg_per_tick + 20
        hi = max(s.max_deg, 0.0) / m.deg_per_tick + 20
        if s.name == wrap_servo and m.family != "scs":
            out[s.name] = float(r - WRAP_REST_TICKS if s.direction > 0 else WRAP_REST_TICKS)
        else:
            out[s.name] = float(rng.randint(int(lo), int(r - 1 - hi)))
    return out


class VirtualHead:
    """A template head's servos on an emulator, with hands and the MuJoCo face (see the module doc)."""

    def __init__(self, template: HeadProfile, *, factory: bool = True, seed: int = 7,
                 wrap_servo: str | None = "", rest_raw: Mapping[str, float] | None = None,
                 truth: HeadProfile | None = None, link_rate_hz: float = 1000.0,
                 link_path: str | None = None) -> None:
        """`factory`: servos at ID 1 and the factory baud (else already set up as the template says);
        `wrap_servo`: the servo whose linkage straddles the encoder wrap ("" = the second, None = none);
        `truth`: the profile whose latency, speed and stops the mechanics have (default: template)."""
        from animaface.sim.simbus import SimBus  # MuJoCo: only when a bench is built

        if template.bus.kind not in FACTORY_BAUD:
            raise ValueError(f"a bench needs a dynamixel or feetech head, not {template.bus.kind}")
        self.template = template
        self.truth = truth or template
        self.kind = template.bus.kind
        if wrap_servo == "":
            wrap_servo = template.servos[1].name if len(template.servos) > 1 else None
        rest = dict(_rest_angles(template, seed, wrap_servo))
        rest.update(rest_raw or {})
        self.linkages: dict[str, Linkage] = {}
        self.servos: dict[str, EmulatedServo] = {}
        for s in self.truth.servos:
            m = lookup_model(s.model)
            self.linkages[s.name] = Linkage(s.name, rest[s.name], s.direction, s.min_deg - s.neutral_deg,
                                            s.max_deg - s.neutral_deg, m)
            if factory:
                self.servos[s.name] = EmulatedServo(m, FACTORY_ID, baud=FACTORY_BAUD[self.kind])
            else:
                self.servos[s.name] = EmulatedServo(m, s.id, baud=template.bus.baud,
                                                    registers={"return_delay_time": 0})
            servo = self.servos[s.name]
            servo.set_register("present_position", round(present_ticks(servo, rest[s.name])))
        self.sim = SimBus(_at_rest(self.truth))
        self.sim.connect()
        self.emulator = Emulator(self.kind, [], link_path=link_path)
        self.link_rate_hz = link_rate_hz
        self._plugged: tuple[str, ...] = ()
        self._lock = threading.RLock()

    # --- lifecycle ------------------------------------------------------------------------------
    @property
    def port(self) -> str:
        return self.emulator.port

    def start(self) -> Self:
        self.emulator.start()
        self.emulator.link(self._link, rate_hz=self.link_rate_hz)
        return self

    def stop(self) -> None:
        self.emulator.link(None)
        self.emulator.stop()

    def __enter__(self) -> Self:
        return self.start()

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                 tb: TracebackType | None) -> None:
        self.stop()

    # --- the bench: plugging --------------------------------------------------------------------
    @property
    def plugged(self) -> tuple[str, ...]:
        return self._plugged

    def plug(self, *names: str) -> None:
        """Connect these servos to the bus (they keep whatever ID and baud they have)."""
        with self._lock:
            for name in names:
                if name in self._plugged:
                    continue
                servo = self.servos[name]
                try:
                    self.emulator.add_servo(servo)
                except ValueError:
                    raise ValueError(f"cannot plug {name}: another plugged servo already has ID {servo.id} "
                                     "(the emulator cannot model two servos answering as one)") from None
                self._plugged += (name,)

    def unplug(self, *names: str) -> None:
        with self._lock:
            for name in names:
                if name in self._plugged:
                    self.emulator.remove_servo(self.servos[name].id)
                    self._plugged = tuple(n for n in self._plugged if n != name)

    def plug_only(self, name: str) -> None:
        """Unplug every servo, then plug `name`: what set-up asks for."""
        with self._lock:
            self.unplug(*self._plugged)
            self.plug(name)

    def plug_all(self) -> None:
        """Connect every servo (refused, changing nothing, while two of them share an ID)."""
        with self._lock:
            ids = [s.id for s in self.servos.values()]
            shared = sorted({i for i in ids if ids.count(i) > 1})
            if shared:
                names = [n for n, s in self.servos.items() if s.id in shared]
                raise ValueError(f"cannot plug all: {', '.join(names)} share ID {', '.join(map(str, shared))} (out of the "
                                 "box every servo is ID 1); set them up one at a time first")
            self.unplug(*self._plugged)
            self.plug(*self.servos)

    # --- the bench: hands -----------------------------------------------------------------------
    def move(self, name: str, deg: float) -> None:
        """The hand puts a limp joint at `deg` (joint degrees from rest; the stops hold it)."""
        lk = self.linkages[name]
        lk.hand_deg = lk.clamp(deg)

    def sweep(self, names: Iterable[str] | None = None, duration_s: float = 2.0, step_s: float = 0.005,
              overshoot_deg: float = 5.0, max_hold_s: float = 5.0) -> None:
        """Move the limp joints by hand from rest to one stop, to the other, and back to rest (blocking).

        The hand pushes `overshoot_deg` into each stop and holds it there a moment (15 % of the
        sweep), and on until the servos' positions have been read three times since (at most
        `max_hold_s`): a recorder on a busy computer polls now and then, and a person holds a stop
        until the screen shows it.
        """
        chosen = [n for n in (names if names is not None else self._plugged) if not self.linkages[n].torque]
        if not chosen:
            return
        lo = {n: self.linkages[n].lo_deg - overshoot_deg for n in chosen}
        hi = {n: self.linkages[n].hi_deg + overshoot_deg for n in chosen}
        rest = dict.fromkeys(chosen, 0.0)

        def glide(to: Mapping[str, float], seconds: float) -> None:
            start = {n: self.linkages[n].hand_deg for n in chosen}
            t0 = time.monotonic()
            while True:
                f = min(1.0, (time.monotonic() - t0) / seconds)
                for n in chosen:
                    self.move(n, start[n] + (to[n] - start[n]) * f)
                if f >= 1.0:
                    return
                time.sleep(step_s)

        def hold(seconds: float) -> None:
            self.wait_for_reads(chosen, 3, max_hold_s, at_least_s=seconds)

        glide(lo, 0.2 * duration_s)
        hold(0.15 * duration_s)
        glide(hi, 0.35 * duration_s)
        hold(0.15 * duration_s)
        glide(rest, 0.15 * duration_s)
        hold(0.0)  # back at rest: seen there before the sweep is over

    def wait_for_reads(self, names: Iterable[str], reads: int, timeout_s: float, at_least_s: float = 0.0) -> bool:
        """Until each servo's Present Position has been read `reads` more times (a recorder is
        watching), taking `at_least_s` and at most `timeout_s` more; whether the reads came."""
        servos = [self.servos[n] for n in names]
        before = [s.position_reads for s in servos]
        time.sleep(at_least_s)
        deadline = time.monotonic() + timeout_s
        while any(s.position_reads - b < reads for s, b in zip(servos, before)):
            if time.monotonic() > deadline:
                return False
            time.sleep(0.005)
        return True

    def sweep_in_background(self, names: Iterable[str] | None = None, duration_s: float = 2.0,
                            delay_s: float = 0.0, watched_reads: int = 5) -> threading.Thread:
        """`sweep` in a thread, so a calibration step can watch it: after `delay_s` and once the
        servos' positions have been read `watched_reads` times (the recorder is running; 0: at once)."""
        chosen = list(names) if names is not None else None

        def run() -> None:
            self.wait_for_reads(chosen if chosen is not None else list(self._plugged), watched_reads, 30.0,
                                at_least_s=delay_s)  # 0 reads: just the delay
            self.sweep(chosen, duration_s)

        t = threading.Thread(target=run, name="bench-hands", daemon=True)
        t.start()
        return t

    def joint_deg(self, name: str) -> float:
        """Where the joint really is (the face's joint when driven, the hand's when limp)."""
        lk = self.linkages[name]
        if not lk.torque:
            return lk.hand_deg
        with self._lock:
            return self.sim.sync_read_state()[name].position_deg

    # --- the link: servo registers ↔ linkages and face ------------------------------------------
    def _link(self, goals: Mapping[int, int], dt: float) -> dict[int, float]:
        with self._lock:
            plugged = [(n, self.servos[n], self.linkages[n]) for n in self._plugged]
            targets: dict[str, float] = {}
            for name, servo, lk in plugged:
                sid = servo.id
                on = sid in goals
                if on and not lk.torque:
                    pass  # torque came on: the emulator's goal is the present position, no jump
                elif lk.torque and not on:  # torque went off: the limp joint stays where it was
                    lk.hand_deg = lk.clamp(self.sim.sync_read_state()[name].position_deg)
                lk.torque = on
                if on:
                    targets[name] = lk.deg_at(lk.unwrap(goals[sid] - register_shift(servo)))
                else:
                    targets[name] = lk.hand_deg
            if targets:
                self.sim.sync_write_goal(targets)
            self.sim.advance(max(0.0, min(dt, 0.25)))  # a busy machine may leave the link unserved that long
            state = self.sim.sync_read_state()
            out: dict[int, float] = {}
            for name, servo, lk in plugged:
                deg = state[name].position_deg if lk.torque else lk.hand_deg
                out[servo.id] = present_ticks(servo, lk.raw_at(deg))
            return out


def _at_rest(profile: HeadProfile) -> HeadProfile:
    """The truth profile in the frame the face uses: joint zero at rest (neutral 0)."""
    data = profile.model_dump(mode="json", exclude_none=True)
    for s in data["servos"]:
        n = s["neutral_deg"]
        s["min_deg"], s["max_deg"], s["neutral_deg"] = s["min_deg"] - n, s["max_deg"] - n, 0.0
        s.pop("mapping", None)
    data.pop("poses", None)
    return parse_profile(data, profile.name)



LATENCY_TRUTH = {"jaw": (0.020, 0.040, 250.0), "lip_upper": (0.015, 0.025, 400.0)}
"""Dead time (s), time constant (s) and top speed (°/s) the benchmark gives the bench's servos."""


def latency_accuracy(templates: tuple[str, ...] = ("dynamixel_xl330", "feetech_sts3215")) -> dict[str, Any]:
    """`animaface calibrate latency` through the real SDK on the bench, against the truth it was given:
    measured and true dead time, time constant and (Feetech) top speed per servo, and the errors."""
    from animaface.calibration.busio import open_head
    from animaface.calibration.latency import calibrate_latency
    from animaface.controller.profile import load_profile, parse_profile

    out: dict[str, Any] = {}
    for name in templates:
        profile = load_profile(name)
        data = profile.model_dump(mode="json", exclude_none=True)
        for s in data["servos"]:
            if s["name"] in LATENCY_TRUTH:
                td, tau, v = LATENCY_TRUTH[s["name"]]
                s["latency"] = {"dead_time_s": td, "time_constant_s": tau}
                s["max_speed_dps"] = v
        truth = parse_profile(data, "truth")
        names = [n for n in LATENCY_TRUTH if n in profile.servo_names]
        speed = profile.bus.kind == "feetech"
        centre = {s.name: 2048.0 for s in profile.servos}
        with VirtualHead(profile, factory=False, truth=truth, rest_raw=centre, wrap_servo=None) as vh:
            vh.plug_all()
            bus = open_head(profile, vh.port)
            try:
                results = calibrate_latency(bus, names, steps=8, window_s=0.3, speed=speed)
            finally:
                bus.safe_shutdown()
                bus.close()
        for n, r in results.items():
            td, tau, v = LATENCY_TRUTH[n]
            row = {"dead_time_ms": r.dead_time_s * 1e3, "true_dead_time_ms": td * 1e3,
                   "time_constant_ms": r.time_constant_s * 1e3, "true_time_constant_ms": tau * 1e3,
                   "dead_time_error_pct": 100 * (r.dead_time_s - td) / td,
                   "time_constant_error_pct": 100 * (r.time_constant_s - tau) / tau}
            if speed:
                row.update(top_speed_dps=r.max_speed_dps, true_top_speed_dps=v,
                           top_speed_error_pct=100 * ((r.max_speed_dps or 0.0) - v) / v)
            out[f"{name}/{n}"] = row
    return out
