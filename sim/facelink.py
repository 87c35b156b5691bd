"""The servo emulator linked to the MuJoCo face: the real SDK, through the emulator, moves the sim.

A head profile says which emulated servo (by ID) is which face joint. Each link step takes the
emulated servos' Goal Position registers, drives the face's SimBus with them (so the servos
have the profile's dead time, lag and speed), advances the sim by the elapsed time, and hands
back the face's joint angles as the servos' Present Position.
"""

from __future__ import annotations

import threading
from collections.abc import Mapping

from animaface.controller.profile import HeadProfile
from animaface.controller.bus.tables import model as lookup_model
from animaface.controller.bus.units import AngleMap
from animaface.sim.simbus import SimBus


class FaceLink:
    """A callable for `Emulator.link`: goal ticks by ID → present ticks by ID, through the face."""

    def __init__(self, profile: HeadProfile) -> None:
        self.profile = profile
        self.bus = SimBus(profile)
        self.bus.connect()
        self.lock = threading.Lock()  # hold it to read or render the face from another thread
        self._by_id = {s.id: (s.name, AngleMap.for_servo(s, lookup_model(s.model))) for s in profile.servos}
        self._torque = {s.name: True for s in profile.servos}

    def __call__(self, goals: Mapping[int, int], dt: float) -> dict[int, int]:
        with self.lock:
            driven = {self._by_id[i][0] for i in goals if i in self._by_id}
            for name, on in self._torque.items():
                if (name in driven) != on:
                    self.bus.set_torque(name in driven, (name,))
                    self._torque[name] = name in driven
            self.bus.sync_write_goal({self._by_id[i][0]: self._by_id[i][1].to_degrees(t)
                                      for i, t in goals.items() if i in self._by_id})
            self.bus.advance(max(0.0, dt))
            state = self.bus.sync_read_state()
            return {i: amap.to_ticks(state[name].position_deg) for i, (name, amap) in self._by_id.items()}
