"""Servo emulator: Dynamixel and Feetech servos answering on a pseudo-terminal.

    from animaface.sim.emulator import Emulator
    with Emulator.with_servos("dynamixel", ids=range(1, 8), model="XL330-M288") as emu:
        ...  # open emu.port with dynamixel_sdk; emu.drop_replies(3), emu.raise_alarm(2, "overload"), …
"""

from animaface.sim.emulator.server import Emulator, LinkFn
from animaface.sim.emulator.servo import EmulatedServo, Faults

__all__ = ["EmulatedServo", "Emulator", "Faults", "LinkFn"]
