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
