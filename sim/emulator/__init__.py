"""Servo emulator: Dynamixel and Feetech servos answering on a pseudo-terminal."""
