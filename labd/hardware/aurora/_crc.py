"""CRC-16 of the NDI Combined API (ndi-aurora.md section 3).

The Guide's "running CRC16, polynomial x^16 + x^15 + x^2 + 1, initial value 0" is CRC-16/ARC:
polynomial 0x8005 reflected (0xA001), no final XOR. Check value: ``crc16(b"123456789") == 0xBB3D``.
ASCII frames carry it as 4 upper-case hex digits; BX frames as a little-endian uint16.
"""

from __future__ import annotations


def _build_table() -> tuple[int, ...]:
    table = []
    for byte in range(256):
        crc = byte
        for _ in range(8):
            crc = (crc >> 1) ^ 0xA001 if crc & 1 else crc >> 1
        table.append(crc)
    return tuple(table)


_TABLE = _build_table()


def crc16(data: bytes | bytearray, crc: int = 0) -> int:
    """CRC-16/ARC of ``data``, continuing from ``crc`` (0 starts a new one)."""
    for byte in data:
        crc = (crc >> 8) ^ _TABLE[(crc ^ byte) & 0xFF]
    return crc & 0xFFFF


def crc16_hex(data: bytes | bytearray) -> bytes:
    """Format the CRC as the 4 upper-case hex digits an ASCII command or reply carries."""
    return b"%04X" % crc16(data)
