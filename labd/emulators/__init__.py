"""Emulated devices that speak the real wire protocols over pseudo-terminals."""

from labd.emulators._aurora import (
    AuroraDevice,
    AuroraEmulator,
    AuroraEmulatorConfig,
    DeviceCounters,
    PoseSource,
    SensorPose,
    sensor_pose_from_bending,
)
from labd.emulators._bench import Bench, BenchPorts, BenchState
from labd.emulators._board import (
    BoardEmulator,
    BoardFirmware,
    FirmwareCounters,
    RegulatorBank,
)

__all__ = [
    "AuroraDevice",
    "AuroraEmulator",
    "AuroraEmulatorConfig",
    "Bench",
    "BenchPorts",
    "BenchState",
    "BoardEmulator",
    "BoardFirmware",
    "DeviceCounters",
    "FirmwareCounters",
    "PoseSource",
    "RegulatorBank",
    "SensorPose",
    "sensor_pose_from_bending",
]
