"""Errors of the NDI Aurora driver.

    LabdError
    └── AuroraError (OSError)                 talking to the tracker failed
        ├── AuroraTimeout (TimeoutError)      no complete reply in time
        ├── AuroraDisconnected (ConnectionError)  the port went away or could not be opened
        ├── AuroraCRCError                    a reply failed its CRC-16 check (corrupted bytes)
        ├── AuroraProtocolError               a reply that cannot be parsed
        ├── AuroraReplyError                  the device answered ``ERRORxx``; ``code`` says why
        └── AuroraSetupError                  start-up found no usable sensor

Every error the driver raises is one of these; pyserial's and the OS's errors are translated
once, at the transport, and kept as ``__cause__``.
"""

from __future__ import annotations

from labd.core import LabdError

#: Aurora error codes (ndi-aurora.md section 2; Guide p.70-72).
ERROR_MEANINGS: dict[int, str] = {
    0x01: "invalid command",
    0x02: "command too long",
    0x03: "command too short",
    0x04: "invalid CRC calculated for command",
    0x05: "time-out on command execution",
    0x06: "unable to set up new communication parameters",
    0x07: "incorrect number of parameters",
    0x08: "invalid port handle selected",
    0x09: "invalid mode selected",
    0x0A: "invalid LED selected",
    0x0B: "invalid LED state selected",
    0x0C: "command is invalid while in the current operating mode",
    0x0D: "no tool is assigned to the selected port handle",
    0x0E: "selected port handle not initialised",
    0x0F: "selected port handle not enabled",
    0x10: "system not initialised",
    0x11: "unable to stop tracking",
    0x12: "unable to start tracking",
    0x13: "unable to initialise the port handle",
    0x14: "invalid field generator characterisation or incompatible hardware",
    0x15: "unable to initialise the system",
    0x16: "unable to start diagnostic mode",
    0x17: "unable to stop diagnostic mode",
    0x19: "unable to read the device's firmware revision",
    0x1A: "internal system error",
    0x1D: "unable to search for SROM IDs",
    0x1E: "unable to read SROM device data",
    0x1F: "unable to write SROM device data",
    0x20: "unable to select SROM device",
    0x22: "enabled tools are not supported by the selected volume",
    0x23: "command parameter is out of range",
    0x24: "unable to select the volume",
    0x25: "unable to determine the system's supported features list",
    0x29: "main processor firmware is corrupt",
    0x2A: "no memory is available for dynamic allocation (heap is full)",
    0x2B: "the requested port handle has not been allocated",
    0x2C: "the requested port handle has become unoccupied",
    0x2D: "all handles have been allocated",
    0x2E: "incompatible firmware versions",
    0x31: "invalid input or output state",
    0x32: "invalid operation for the device associated with the specified port handle",
    0x33: "feature not available",
}


class AuroraError(LabdError, OSError):
    """Communication with the NDI Aurora failed."""


class AuroraTimeout(AuroraError, TimeoutError):
    """No complete reply arrived within the allowed time."""


class AuroraDisconnected(AuroraError, ConnectionError):
    """The serial port vanished or could not be opened."""


class AuroraCRCError(AuroraError):
    """A reply's CRC-16 does not match its content (bytes were corrupted on the wire)."""


class AuroraProtocolError(AuroraError):
    """A reply that does not follow the Combined API syntax."""


class AuroraReplyError(AuroraError):
    """The device answered ``ERRORxx``.

    ``code`` is the device's error code, ``command`` the command that was refused.
    """

    def __init__(self, code: int, command: str = "") -> None:
        self.code = code
        self.command = command
        meaning = ERROR_MEANINGS.get(code, "unknown error")
        where = f" to {command}" if command else ""
        super().__init__(f"tracker replied ERROR{code:02X}{where}: {meaning}")


class AuroraSetupError(AuroraError):
    """Start-up could not bring a sensor to the enabled state."""
