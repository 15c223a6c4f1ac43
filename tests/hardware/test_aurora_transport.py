"""The serial seam the Aurora driver stands on: pyserial URLs, async reads, clean shutdown."""

from __future__ import annotations

import asyncio
import os
import threading
import tty
from collections.abc import Iterator
from pathlib import Path

import pytest

from labd.hardware import TransportError, TransportTimeout, open_transport


@pytest.fixture(autouse=True)
def _no_leaked_reader_threads() -> Iterator[None]:
    yield
    readers = [t for t in threading.enumerate() if t.name.startswith("labd-serial-reader")]
    assert not readers, readers


async def test_loop_url_reads_by_terminator_and_by_length() -> None:
    async with await open_transport("loop://") as transport:
        await transport.write(b"OKAYA896\r\xc4\xa5\x37\x00")
        assert await transport.read_until(b"\r", timeout_s=1.0) == b"OKAYA896\r"
        assert await transport.read_exactly(4, timeout_s=1.0) == b"\xc4\xa5\x37\x00"


async def test_a_late_reply_times_out_and_keeps_what_arrived() -> None:
    async with await open_transport("loop://") as transport:
        await transport.write(b"OKAY")
        with pytest.raises(TransportTimeout) as caught:
            await transport.read_until(b"\r", timeout_s=0.05)
        assert isinstance(caught.value, TimeoutError) and "OKAY" in str(caught.value)
        assert transport.discard_input() == b"OKAY"


async def test_socket_url_talks_to_a_tcp_peer() -> None:
    async def echo_upper(reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        line = await reader.readuntil(b"\r")
        writer.write(line.upper())
        await writer.drain()
        writer.close()
        await writer.wait_closed()

    server = await asyncio.start_server(echo_upper, "127.0.0.1", 0)
    port = server.sockets[0].getsockname()[1]
    async with server, await open_transport(f"socket://127.0.0.1:{port}") as transport:
        await transport.write(b"init:\r")
        assert await transport.read_until(b"\r", timeout_s=2.0) == b"INIT:\r"


async def test_pty_path_and_hangup_becomes_a_transport_error() -> None:
    master, slave = os.openpty()
    tty.setraw(slave)
    transport = await open_transport(os.ttyname(slave), baudrate=115200)
    try:
        os.write(master, b"RESETBE6F\r")
        assert await transport.read_until(b"\r", timeout_s=1.0) == b"RESETBE6F\r"
        await transport.set_baudrate(9600)  # meaningless on a pty, but must not fail
        os.close(master)
        os.close(slave)
        master = slave = -1
        with pytest.raises(TransportError) as caught:
            await transport.read_until(b"\r", timeout_s=1.0)
        assert not isinstance(caught.value, TransportTimeout)
        assert not transport.is_open
    finally:
        await transport.close()
        for fd in (master, slave):
            if fd >= 0:
                os.close(fd)


async def test_opening_a_missing_device_keeps_the_cause(tmp_path: Path) -> None:
    with pytest.raises(TransportError) as caught:
        await open_transport(str(tmp_path / "ttyUSB9"))
    assert isinstance(caught.value, OSError)
    assert caught.value.__cause__ is not None


async def test_close_is_idempotent_and_later_use_is_refused() -> None:
    transport = await open_transport("loop://")
    await transport.close()
    await transport.close()
    with pytest.raises(TransportError, match="closed"):
        await transport.write(b"x")


async def test_reopen_gives_a_fresh_stream() -> None:
    transport = await open_transport("loop://")
    try:
        await transport.write(b"stale")
        await transport.open()
        await transport.write(b"OKAYA896\r")
        assert await transport.read_until(b"\r", timeout_s=1.0) == b"OKAYA896\r"
    finally:
        await transport.close()
