"""Device drivers (NDI Aurora, mbed board) and regulator calibration; the only pyserial user."""

from labd.hardware._regulator import FULL_SCALE_V, RegulatorCalibration, RegulatorChannel
from labd.hardware._transport import (
    SerialTransport,
    TransportError,
    TransportTimeout,
    open_transport,
)
from labd.hardware.aurora import (
    AuroraCRCError,
    AuroraDisconnected,
    AuroraDriver,
    AuroraError,
    AuroraProtocolError,
    AuroraReplyError,
    AuroraSettings,
    AuroraSetupError,
    AuroraStats,
    AuroraTimeout,
    DriverState,
    HandleStatus,
    HandleTransform,
    PortStatus,
    SystemStatus,
    TrackerSample,
)

__all__ = [
    "FULL_SCALE_V",
    "AuroraCRCError",
    "AuroraDisconnected",
    "AuroraDriver",
    "AuroraError",
    "AuroraProtocolError",
    "AuroraReplyError",
    "AuroraSettings",
    "AuroraSetupError",
    "AuroraStats",
    "AuroraTimeout",
    "DriverState",
    "HandleStatus",
    "HandleTransform",
    "PortStatus",
    "RegulatorCalibration",
    "RegulatorChannel",
    "SerialTransport",
    "SystemStatus",
    "TrackerSample",
    "TransportError",
    "TransportTimeout",
    "open_transport",
]
