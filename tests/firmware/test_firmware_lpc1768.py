"""The LPC1768 build: ``make -C firmware lpc1768`` gives an .elf and a .bin the mbed boots.

Needs Debian's gcc-arm-none-eabi and libnewlib-arm-none-eabi (scripts/test installs them).
"""

from __future__ import annotations

import itertools
import struct
import subprocess
from pathlib import Path

import pytest
from boards import FIRMWARE

BUILD = FIRMWARE / "build" / "lpc1768"
FLASH_BYTES = 512 * 1024
SRAM_TOP = 0x1000_0000 + 32 * 1024


@pytest.fixture(scope="module")
def built() -> str:
    done = subprocess.run(["make", "-C", str(FIRMWARE), "lpc1768"], capture_output=True,
                          text=True, timeout=300, check=False)
    assert done.returncode == 0, f"make -C firmware lpc1768 failed:\n{done.stdout}{done.stderr}"
    return done.stdout


def symbols() -> dict[str, int]:
    done = subprocess.run(["arm-none-eabi-nm", str(BUILD / "labd-board.elf")],
                          capture_output=True, text=True, check=True)
    table = {}
    for line in done.stdout.splitlines():
        address, _, name = line.split()
        table[name] = int(address, 16)
    return table


def test_the_build_gives_an_elf_a_bin_and_a_size_report(built: str) -> None:
    elf = (BUILD / "labd-board.elf").read_bytes()
    assert elf[:4] == b"\x7fELF" and elf[4] == 1  # 32-bit
    assert struct.unpack_from("<H", elf, 18)[0] == 40  # e_machine EM_ARM
    text, data, bss = (int(x) for x in (BUILD / "size.txt").read_text().splitlines()[1].split()[:3])
    assert "text" in built and str(text) in built  # the size report is printed
    assert 1000 < text + data <= FLASH_BYTES
    assert data + bss + 2048 <= 32 * 1024  # room for the 2 KiB stack
    # The .bin is the flash image: the vectors, erased flash up to the CRP word, the code.
    assert (BUILD / "labd-board.bin").stat().st_size == text + data


def test_the_vector_table_boots(built: str) -> None:
    image = (BUILD / "labd-board.bin").read_bytes()
    vectors = struct.unpack_from("<51I", image)
    # The boot ROM runs user code only if the first eight words sum to 0 (mod 2**32).
    assert sum(vectors[:8]) % 2**32 == 0
    assert vectors[0] == SRAM_TOP  # the stack starts at the top of the local SRAM
    table = symbols()
    for index, handler in ((1, "reset_handler"), (3, "fault_handler"), (15, "systick_handler"),
                           (16 + 5, "uart0_handler")):
        assert vectors[index] == table[handler] | 1, handler  # Thumb addresses, odd
        assert vectors[index] < len(image)


def vector_words(image: bytes) -> tuple[int, ...]:
    return struct.unpack_from("<8I", image)


def test_the_elf_carries_the_boot_checksum_too(built: str, tmp_path: Path) -> None:
    # A debugger (pyOCD, OpenOCD) flashes the .elf's sections: without the checksum in them
    # the chip stays in its ISP loader.
    flash = tmp_path / "vectors.bin"
    subprocess.run(["arm-none-eabi-objcopy", "-O", "binary", "-j", ".vectors",
                    str(BUILD / "labd-board.elf"), str(flash)], check=True)
    from_elf = vector_words(flash.read_bytes())
    assert sum(from_elf) % 2**32 == 0
    assert from_elf == vector_words((BUILD / "labd-board.bin").read_bytes())


def flash_sections() -> dict[str, tuple[int, int]]:
    """The sections loaded into the chip: name -> (load address, size)."""
    done = subprocess.run(["arm-none-eabi-objdump", "-h", str(BUILD / "labd-board.elf")],
                          capture_output=True, text=True, check=True)
    table = {}
    lines = done.stdout.splitlines()
    for line, flags in itertools.pairwise(lines):
        fields = line.split()
        if len(fields) >= 7 and fields[0].isdigit() and "LOAD" in flags:
            table[fields[1]] = (int(fields[4], 16), int(fields[2], 16))
    return table


CRP_VALUES = {0x12345678: "CRP1", 0x87654321: "CRP2", 0x43218765: "CRP3", 0x4E697370: "NO_ISP"}


def test_the_code_read_protection_word_is_reserved_and_off(built: str) -> None:
    # The boot ROM reads 0x2FC: CRP3 there would lock out SWD and ISP for good. The linker
    # script gives it a section of its own, so no code or constant can ever land on it.
    loaded = flash_sections()
    assert loaded[".crp"] == (0x2FC, 4)
    for name, (address, size) in loaded.items():
        if name != ".crp" and size and address <= 0x2FC < address + size:
            assert name == ".vectors", f"{name} covers the CRP word"
    image = (BUILD / "labd-board.bin").read_bytes()
    (word,) = struct.unpack_from("<I", image, 0x2FC)
    assert word == 0xFFFF_FFFF, CRP_VALUES.get(word, hex(word))
