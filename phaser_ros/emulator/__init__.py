"""The instrument emulator (``phaser-ros emulator``): the simulated transducer as an instrument.

:mod:`phaser_ros.emulator.server` holds the emulated instrument and its
servers; :mod:`phaser_ros.emulator.cli` the command line. No rclpy.
"""

from .server import FAULTS, VERSION, EmulatorServer, InstrumentEmulator

__all__ = ["InstrumentEmulator", "EmulatorServer", "FAULTS", "VERSION"]
