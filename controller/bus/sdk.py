"""What the drivers change in the vendor SDKs' serial ports (dynamixel_sdk, scservo_sdk)."""

from __future__ import annotations

import select


def sdk_port(base: type) -> type:
    """A vendor SDK's PortHandler with a write timeout (a write can never block) and reads that wait
    in select() instead of spinning.

    The SDKs poll a non-blocking port in a tight loop until their packet timeout; that burns a
    core and, in one process with the emulator, starves the emulator's thread of the GIL. Waiting
    in select() for input costs no latency: it returns as soon as a byte arrives.
    """

    class Port(base):  # type: ignore[misc, valid-type]
        def setupPort(self, cflag_baud: int) -> bool:  # noqa: N802 (SDK name)
            ok = super().setupPort(cflag_baud)
            self.ser.write_timeout = 0.1
            return bool(ok)

        def readPort(self, length: int) -> bytes:  # noqa: N802 (SDK name)
            data = self.ser.read(length)
            if data or length <= 0:
                return bytes(data)
            remaining_s = (self.packet_timeout - self.getTimeSinceStart()) / 1000.0
            if remaining_s > 0:
                select.select([self.ser.fileno()], [], [], min(remaining_s, 0.001))
                data = self.ser.read(length)
            return bytes(data)

    Port.__name__ = Port.__qualname__ = f"{base.__module__.split('.')[0]}_Port"
    return Port
