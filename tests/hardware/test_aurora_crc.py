"""CRC-16 against the values printed in the NDI Guide and hard-coded in ndicapi (spec section 3)."""

import pytest

from labd.hardware.aurora import crc16, crc16_hex, encode_command, encode_reply

# (text covered by the CRC, CRC) from the spec's "Verified examples" table.
GUIDE_CRCS = [
    (b"RESET", 0xBE6F),
    (b"OKAY", 0xA896),
    (b"INIT:", 0xE3A5),
    (b"VER:0", 0x65EE),
    (b"GETINFO:Features.Firmware.Version", 0x0492),
    (b"00", 0x1414),
    (b"010A001", 0xC1B5),
    (b"040A01F0B01F0C01F0D01F", 0x2DDB),
    (b"D.001.004", 0x50D4),
    (b"1", 0xD4C1),
    (b"Testing!", 0xA81C),
    (b"006", 0x1994),
    (b"Info.Timeout.PINIT=5\n", 0x96A7),
]


def test_check_value_of_crc16_arc() -> None:
    assert crc16(b"123456789") == 0xBB3D


@pytest.mark.parametrize(("text", "crc"), GUIDE_CRCS)
def test_crc_matches_the_guide(text: bytes, crc: int) -> None:
    assert crc16(text) == crc
    assert crc16_hex(text) == b"%04X" % crc


def test_running_crc_continues_across_chunks() -> None:
    assert crc16(b"Testing!", crc16(b"RESET")) == crc16(b"RESETTesting!")


# Command strings with their CRCs, exactly as the spec lists them (ndicapi / sksurgerynditracker).
SPEC_COMMANDS = [
    ("INIT", "", b"INIT:E3A5\r"),
    ("COMM", "50000", b"COMM:500000048\r"),
    ("PHSR", "00", b"PHSR:0020FF\r"),
    ("PHSR", "01", b"PHSR:01E03E\r"),
    ("PHSR", "02", b"PHSR:02E17E\r"),
    ("PHSR", "03", b"PHSR:0321BF\r"),
    ("PINIT", "0A", b"PINIT:0AD5EB\r"),
    ("PINIT", "0a", b"PINIT:0a0DEA\r"),
    ("PENA", "0AD", b"PENA:0ADAD1E\r"),
    ("PENA", "0aD", b"PENA:0aD6D07\r"),
    ("PHF", "0a", b"PHF:0aF30C\r"),
    ("VER", "0", b"VER:065EE\r"),
    ("VER", "4", b"VER:4A6EF\r"),
    ("VER", "5", b"VER:5662E\r"),
    ("APIREV", "", b"APIREV:443E\r"),
    ("BEEP", "1", b"BEEP:18404\r"),
    ("TSTART", "", b"TSTART:5423\r"),
    ("TSTART", "80", b"TSTART:801B0B\r"),
    ("TSTOP", "", b"TSTOP:2C14\r"),
    ("BX", "0801", b"BX:080100EC\r"),
    ("TX", "0801", b"TX:0801C19B\r"),
    ("BX", "0001", b"BX:0001C26D\r"),
]


@pytest.mark.parametrize(("name", "params", "wire"), SPEC_COMMANDS)
def test_commands_encode_as_the_spec_lists_them(name: str, params: str, wire: bytes) -> None:
    assert encode_command(name, params) == wire


@pytest.mark.parametrize(
    ("text", "wire"),
    [
        ("OKAY", b"OKAYA896\r"),
        ("RESET", b"RESETBE6F\r"),
        ("00", b"001414\r"),
        ("010A001", b"010A001C1B5\r"),
        ("020A0310B031", b"020A0310B031350D\r"),
        ("D.001.007", b"D.001.0075194\r"),
        ("1", b"1D4C1\r"),
        ("ERROR01", b"ERROR016BC2\r"),
        ("ERROR0C", b"ERROR0C4E42\r"),
        ("ERROR04", b"ERROR046802\r"),
    ],
)
def test_replies_encode_as_the_spec_lists_them(text: str, wire: bytes) -> None:
    assert encode_reply(text) == wire


def test_space_format_carries_no_crc() -> None:
    assert encode_command("INIT", with_crc=False) == b"INIT \r"
    assert encode_command("TSTART", with_crc=False) == b"TSTART \r"
