"""Malformed traffic on /ws/telemetry is dropped without harm (a real `labd serve`).

Garbage that is still WebSocket (text, binary, huge frames, floods) is ignored and the
connection keeps streaming; broken framing gets the connection closed; a bad `every` is
refused at the handshake or clamped. Whatever one client does, another keeps receiving
fresh ticks, GET /api/status answers, and nothing escapes the daemon's handlers.
"""

import base64
import json
import os
import socket
import struct
from collections.abc import Iterator

import pytest
from security_support import assert_no_app_failure
from served import Served
from websockets.exceptions import InvalidStatus
from websockets.sync.client import connect
from websockets.sync.connection import Connection


def frame(opcode: int, payload: bytes, *, fin: bool = True, rsv: int = 0) -> bytes:
    """One masked client frame (RFC 6455 section 5.2), small payloads only."""
    head = bytes([(0x80 if fin else 0) | rsv << 4 | opcode])
    n = len(payload)
    if n < 126:
        head += bytes([0x80 | n])
    else:
        head += bytes([0x80 | 126]) + n.to_bytes(2, "big")
    key = os.urandom(4)
    return head + key + bytes(b ^ key[i % 4] for i, b in enumerate(payload))


#: Bytes each raw client sends after a clean handshake; every one breaks RFC 6455.
PROTOCOL_VIOLATIONS = {
    "unmasked frame": bytes([0x81, 0x03]) + b"abc",
    "reserved bits set": frame(0x1, b"hello", rsv=0b111),
    "unknown opcode": frame(0x3, b"hello"),
    "text that is not UTF-8": frame(0x1, b"\xff\xfe\xc3\x28"),
    "control frame over 125 bytes": frame(0x9, b"p" * 200),
    "fragmented ping": frame(0x9, b"ping", fin=False),
    "continuation without a start": frame(0x0, b"tail"),
    "length past 2**63": bytes([0x82, 0xFF]) + (2**63).to_bytes(8, "big") + os.urandom(4),
    "plain HTTP after the upgrade": b"GET / HTTP/1.1\r\nHost: x\r\n\r\n",
}


@pytest.fixture(scope="module")
def daemon(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Served]:
    with Served(tmp_path_factory.mktemp("ws")) as served:
        yield served
    assert_no_app_failure(served.log_path)


def ws_url(daemon: Served, query: str = "") -> str:
    return daemon.url.replace("http", "ws", 1) + "/ws/telemetry" + query


def tick(client: Connection) -> int:
    result: int = json.loads(client.recv(timeout=5))["tick"]
    return result


@pytest.fixture
def witness(daemon: Served) -> Iterator[Connection]:
    """A well-behaved client, connected before the abuse and read after it."""
    with connect(ws_url(daemon)) as client:
        tick(client)
        yield client


def assert_unharmed(daemon: Served, witness: Connection) -> None:
    """The daemon runs, answers GET /api/status, and the witness gets ticks made after now."""
    assert daemon.proc is not None and daemon.proc.poll() is None, daemon.log()
    now = daemon.status()["timing"]["ticks"]
    while tick(witness) <= now:  # drain what was queued during the abuse
        pass


def raw_client(daemon: Served) -> socket.socket:
    """A TCP socket that has done a valid WebSocket handshake on /ws/telemetry."""
    sock = socket.create_connection(("127.0.0.1", daemon.port), timeout=5)
    key = base64.b64encode(os.urandom(16)).decode()
    sock.sendall((f"GET /ws/telemetry HTTP/1.1\r\nHost: 127.0.0.1:{daemon.port}\r\n"
                  "Upgrade: websocket\r\nConnection: Upgrade\r\n"
                  f"Sec-WebSocket-Key: {key}\r\nSec-WebSocket-Version: 13\r\n\r\n").encode())
    head = b""
    while b"\r\n\r\n" not in head:
        chunk = sock.recv(4096)
        assert chunk, f"closed during the handshake: {head!r}"
        head += chunk
    assert head.startswith(b"HTTP/1.1 101"), head
    return sock


def closed_by_server(sock: socket.socket) -> bool:
    """Read (telemetry, then the close frame) until the server closes the TCP stream."""
    try:
        while sock.recv(65536):
            pass
    except ConnectionResetError:
        pass
    except TimeoutError:
        return False
    return True


def close_code(sock: socket.socket) -> int | None:
    """Read the server's frames (telemetry first) up to its close frame; return its code."""
    stream = sock.makefile("rb")
    while True:
        head = stream.read(2)
        if len(head) < 2:
            return None  # closed without a close frame
        size = head[1] & 0x7F
        if size >= 126:
            size = int.from_bytes(stream.read(2 if size == 126 else 8), "big")
        payload = stream.read(size)
        if head[0] & 0x0F == 0x8:
            return int.from_bytes(payload[:2], "big")


@pytest.mark.parametrize("message", [
    "not json at all", "{", '{"every": 0, "state": "RUNNING"}', "\x00" * 1000,
    "ünïcödé ☃ \U0001f4a5", b"\x00\xff" * 100, os.urandom(4096), b"",
], ids=["text", "half-json", "json", "nul", "unicode", "binary", "random", "empty"])
def test_garbage_messages_are_ignored_and_the_stream_goes_on(daemon, witness,
                                                              message) -> None:
    with connect(ws_url(daemon)) as client:
        for _ in range(20):
            client.send(message)
        first = tick(client)
        assert tick(client) > first  # still streaming to the sender itself
    assert_unharmed(daemon, witness)


def test_a_flood_of_messages_is_ignored(daemon, witness) -> None:
    with connect(ws_url(daemon)) as client:
        for i in range(5000):
            client.send(f"flood {i}")
        first = tick(client)
        assert tick(client) > first
    assert_unharmed(daemon, witness)


def test_a_large_frame_is_ignored_and_an_oversized_one_closes_only_its_connection(
        daemon, witness) -> None:
    with connect(ws_url(daemon), max_size=None) as client:
        client.send(b"x" * (1 << 20))  # 1 MiB: below the server's limit, ignored
        first = tick(client)
        assert tick(client) > first
    with raw_client(daemon) as sock:
        # A 20 MiB frame (over uvicorn's 16 MiB limit) announced, its first KiB sent: the
        # daemon refuses it from the header, without waiting for (or buffering) the rest.
        sock.sendall(bytes([0x82, 0x80 | 127]) + (20 << 20).to_bytes(8, "big")
                     + os.urandom(4) + os.urandom(1024))
        assert close_code(sock) == 1009  # "message too big"
    assert_unharmed(daemon, witness)


@pytest.mark.parametrize("name", sorted(PROTOCOL_VIOLATIONS))
def test_broken_framing_gets_the_connection_closed(daemon, witness, name) -> None:
    with raw_client(daemon) as sock:
        sock.sendall(PROTOCOL_VIOLATIONS[name])
        assert closed_by_server(sock), f"{name}: the server kept the connection open"
    assert_unharmed(daemon, witness)


def test_a_client_vanishing_mid_frame_or_mid_stream_does_no_harm(daemon, witness) -> None:
    with raw_client(daemon) as sock:
        sock.sendall(frame(0x1, b"a" * 100)[:40])  # half a frame, then the cable is pulled
    with raw_client(daemon) as sock:
        sock.recv(4096)  # streaming; then a reset instead of a close handshake
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_LINGER, struct.pack("ii", 1, 0))
    assert_unharmed(daemon, witness)


@pytest.mark.parametrize("every", ["abc", "1.5", "", "NaN", "%00", "1e3"])
def test_an_every_that_is_not_an_integer_is_refused_at_the_handshake(daemon, witness,
                                                                      every) -> None:
    with pytest.raises(InvalidStatus) as refused:
        connect(ws_url(daemon, f"?every={every}")).close()
    assert 400 <= refused.value.response.status_code < 500
    assert_unharmed(daemon, witness)


@pytest.mark.parametrize(("every", "expected"), [("0", 1), ("-7", 1), ("3", 3)])
def test_an_out_of_range_every_is_clamped(daemon, witness, every, expected) -> None:
    with connect(ws_url(daemon, f"?every={every}")) as client:
        first = tick(client)
        assert tick(client) - first == expected
    assert_unharmed(daemon, witness)


def test_a_huge_every_is_clamped_and_the_connection_stays_usable(daemon, witness) -> None:
    with connect(ws_url(daemon, "?every=" + "9" * 40)) as client:
        assert client.ping().wait(timeout=5)  # accepted; a message may be 10 s away
    assert_unharmed(daemon, witness)

