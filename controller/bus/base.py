"""The Bus seam: what every servo bus (Dynamixel, Feetech, bridge, sim) offers the controller.

Everything above the bus speaks in servo names and joint degrees; a driver turns those into
IDs, ticks and packets. Nothing above this seam knows which bus it has.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field
from types import TracebackType
from typing import Protocol, Self, runtime_checkable


@dataclass(frozen=True)
class ServoState:
    """One servo's present state, read back from the bus."""

    name: str
    position_deg: float
    velocity_dps: float = 0.0
    load: float = 0.0  # fraction of the torque limit, signed
    voltage_v: float = float("nan")
    temperature_c: float = float("nan")
    alarms: tuple[str, ...] = field(default_factory=tuple)
    faulted: bool = False  # the servo did not answer this read


@dataclass(frozen=True)
class Found:
    """A servo that answered a scan."""

    protocol: str  # "2.0", "sts" or "scs"
    baud: int
    id: int
    model_number: int
    model: str | None  # None when the model number is not one we have a table for


@dataclass(frozen=True)
class Probe:
    """What PINGs of one ID at one baud rate got back (see `SerialBus.probe`).

    `garbled` counts answers that failed their CRC/checksum: on a bus where nothing else is wrong,
    that is two servos with the same ID answering at once.
    """

    answered: int  # clean answers
    garbled: int
    model_number: int | None = None  # from a clean answer


@dataclass
class BusReport:
    """What happened on a bus while it was driven: for a command's end report."""

    stats: dict[str, int]
    torque_lost: dict[str, int] = field(default_factory=dict)  # by servo: times found limp
    torque_restored: dict[str, int] = field(default_factory=dict)  # by servo: times torque came back
    faulted: tuple[str, ...] = ()

    def lines(self) -> list[str]:
        """One line per thing a user should know, empty when all went well."""
        out = [f"servo {n!r} lost torque {k}× (power cut or reset?)"
               + (f"; restored {self.torque_restored.get(n, 0)}×" if self.torque_restored.get(n) else
                  "; left limp (set restore_torque: true in the profile to restore it)")
               for n, k in self.torque_lost.items()]
        if self.faulted:
            out.append(f"not answering at the end: {', '.join(self.faulted)}")
        if self.stats.get("late"):
            out.append(f"{self.stats['late']} late replies discarded")
        return out


@runtime_checkable
class Bus(Protocol):
    """A set of named servos that take goal positions in joint degrees."""

    @property
    def servo_names(self) -> tuple[str, ...]: ...

    def connect(self) -> None:
        """Open the port (or model) and check that every servo of the profile answers."""

    def close(self) -> None:
        """Release the port; call safe_shutdown first if the servos were driven."""

    def ping(self, name: str) -> bool:
        """True when the named servo answers."""

    def read(self, name: str, register: str) -> int:
        """Read one control-table register by name, raw units."""

    def write(self, name: str, register: str, value: int) -> None:
        """Write one control-table register by name, raw units."""

    def sync_write_goal(self, targets_deg: Mapping[str, float]) -> None:
        """Send every goal position of this control cycle in one transaction."""

    def sync_read_state(self) -> dict[str, ServoState]:
        """Read present state of every servo in one transaction where the bus allows."""

    def set_torque(self, enabled: bool, names: tuple[str, ...] | None = None) -> None:
        """Enable or release torque on the named servos (all when None)."""

    def safe_shutdown(self) -> None:
        """Move to neutral, then release torque. Must never raise for a servo that is gone."""

    def __enter__(self) -> Self: ...

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None: ...
