"""``labd serve --foxglove``: Foxglove's own client (npm ``@foxglove/ws-protocol``, run in Node)
sees the robot live, in the same messages as the exported file, and foreign pages are refused.
"""

from __future__ import annotations

import json
import socket
import subprocess
import sys
from pathlib import Path
from typing import Any

import pytest
from served import Served

pytestmark = pytest.mark.timeout(240)
CLIENT = Path(__file__).parents[1] / "support" / "foxglove_client"


def foxglove_client() -> Path:
    """The Node client; its locked packages installed with ``npm ci`` if missing."""
    if not (CLIENT / "node_modules" / "@foxglove" / "ws-protocol").is_dir():
        subprocess.run(["npm", "ci", "--no-audit", "--no-fund", "--silent"], cwd=CLIENT,
                       check=True, timeout=300)
    return CLIENT / "client.mjs"


def upgrade(port: int, host: str, origin: str | None = None,
            keep: list[socket.socket] | None = None, protocol: str = "foxglove.sdk.v1",
            target: str = "/", headers: tuple[str, ...] = ()) -> str:
    """The reply's head (and body) to a WebSocket upgrade naming ``host`` and ``origin``.

    ``keep``: the connection is left open and appended there.
    """
    lines = [f"GET {target} HTTP/1.1", f"Host: {host}", *headers, "Upgrade: websocket",
             "Connection: Upgrade",
             "Sec-WebSocket-Version: 13", "Sec-WebSocket-Key: dGhlIHNhbXBsZSBub25jZQ==",
             f"Sec-WebSocket-Protocol: {protocol}"]
    if origin is not None:
        lines.append(f"Origin: {origin}")
    sock = socket.create_connection(("127.0.0.1", port), timeout=10)
    sock.sendall(("\r\n".join(lines) + "\r\n\r\n").encode())
    reply = b""
    while chunk := sock.recv(4096):
        reply += chunk
        if reply.startswith(b"HTTP/1.1 101") and b"\r\n\r\n" in reply:
            break
    if keep is not None:
        keep.append(sock)
    else:
        sock.close()
    return reply.decode(errors="replace")


def exported_ticks(served: Served, run_id: str, out: Path) -> dict[int, dict[str, Any]]:
    from mcap.reader import make_reader

    result = subprocess.run(
        [sys.executable, "-m", "labd", "export", run_id, "--mcap", str(out),
         "--data-dir", str(served.data_dir)], capture_output=True, text=True, timeout=120)
    assert result.returncode == 0, result.stderr
    with out.open("rb") as stream:
        return {message["tick"]: message for message in (
            json.loads(m.data) for _, _, m in make_reader(stream).iter_messages(
                topics=["/labd/tick"]))}


def test_foxglove_sees_the_robot_live_as_the_file_shows_it(tmp_path: Path) -> None:
    client = foxglove_client()
    with Served(tmp_path / "data", extra_args=("--foxglove", "0")) as served:
        url = served.status()["foxglove_url"]
        assert url.startswith("ws://127.0.0.1:") and f"Foxglove live {url}" in served.log()
        port = int(url.rsplit(":", 1)[1])
        served.http.put("/api/setpoint", json={"theta_rad": 0.4}).raise_for_status()
        run_id = served.http.post("/api/runs", json={"note": "live"}).json()["id"]
        served.http.post("/api/arm").raise_for_status()
        served.wait(lambda s: s["state"] == "RUNNING"
                    and abs(s["measurement"]["theta_rad"] - 0.4) < 0.03, 30, "theta near 0.4")
        seen = subprocess.run(["node", str(client), url, "40", "30000"], capture_output=True,
                              text=True, timeout=60)
        status = served.status()
        served.http.post("/api/runs/current/stop").raise_for_status()
        served.http.post("/api/disarm").raise_for_status()
        assert seen.returncode == 0, seen.stderr
        summary = json.loads(seen.stdout)
        # Foxglove's npm client as it is: it offers the protocol's first name, which labd
        # answers although foxglove-sdk's server knows it as foxglove.sdk.v1 only.
        assert summary["subprotocol"] == "foxglove.websocket.v1"

        assert {c["topic"]: (c["encoding"], c["schemaName"]) for c in summary["channels"]} == {
            "/labd/tick": ("json", "labd.Tick"), "/labd/events": ("protobuf", "foxglove.Log"),
            "/labd/tf": ("protobuf", "foxglove.FrameTransforms"),
            "/labd/scene": ("protobuf", "foxglove.SceneUpdate")}
        ticks = summary["ticks"]
        numbers = [t["message"]["tick"] for t in ticks]
        assert numbers == list(range(numbers[0], numbers[0] + 40))  # every tick, none lost
        # Stamped with each tick's own time on the daemon's clock, not when it was published
        # (a loaded machine delays the publishing, and the loop's own ticks jitter too).
        first_t, first_ns = ticks[0]["message"]["t"], ticks[0]["log_time_ns"]
        for tick in ticks:
            since_ns = (tick["message"]["t"] - first_t) * 1e9
            assert tick["log_time_ns"] - first_ns == pytest.approx(since_ns, abs=2e3)
        theta_now = status["measurement"]["theta_rad"]
        for tick in ticks:
            message = tick["message"]
            assert message["state"] == "RUNNING" and message["theta_d"] == 0.4
            assert abs(message["theta"] - theta_now) < 0.03  # the daemon's own theta, settled
            assert tick["tip_angle"] == pytest.approx(tick["q_sum"], abs=1e-6)  # decoded 3D
            assert tick["plane_angle"] == pytest.approx(message["phi"], abs=1e-6)
            assert tick["setpoint_angle"] == pytest.approx(message["phi_d"], abs=1e-6)
            assert tick["frames"] == {"base": "tracker", "plane": "base", "setpoint": "base",
                                      "link_1": "plane", "link_2": "plane", "link_3": "plane",
                                      "tip": "plane"}
            assert tick["link_cylinders"] > 0 and 0 < tick["ghost_alpha"] < 1
        assert any('"state": "RUNNING"' in entry["message"] for entry in summary["logs"])
        assert status["api"]["foxglove"]["published"] >= 40

        # The file of the same run says the same, tick for tick.
        recorded = exported_ticks(served, run_id, tmp_path / "live.mcap")
        for tick in ticks:
            message = tick["message"]
            assert recorded[message["tick"]] == message

        # Other sites' pages and names are refused, as on the API's own WebSocket.
        origin = upgrade(port, f"127.0.0.1:{port}", "http://evil.example")
        assert origin.startswith("HTTP/1.1 403") and "may not read this daemon" in origin
        rebound = upgrade(port, f"evil.example:{port}")
        assert rebound.startswith("HTTP/1.1 403") and "not one this daemon answers to" in rebound
        for protocol in ("foxglove.sdk.v1", "foxglove.websocket.v1"):
            reply = upgrade(port, f"127.0.0.1:{port}", protocol=protocol).lower()
            assert reply.startswith("http/1.1 101")
            assert f"sec-websocket-protocol: {protocol}\r\n" in reply
        # At most 16 clients at once; the next is told so.
        clients: list[socket.socket] = []
        try:
            for _ in range(16):
                assert upgrade(port, f"127.0.0.1:{port}", keep=clients).startswith("HTTP/1.1 101")
            full = upgrade(port, f"127.0.0.1:{port}")
            assert full.startswith("HTTP/1.1 503") and "at most 16 Foxglove clients" in full
        finally:
            for client in clients:
                client.close()
    # labd serve stopped cleanly, the Foxglove server with it: nothing listens on its port
    # (the clients' closed connections may linger in TIME_WAIT, as for any server).
    assert served.proc is not None and served.proc.returncode == 0, served.log()
    with socket.socket() as again:
        again.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        again.bind(("127.0.0.1", port))
        again.listen()


def test_a_foxglove_port_in_use_is_said_in_one_line(tmp_path: Path) -> None:
    with socket.socket() as taken:
        taken.bind(("127.0.0.1", 0))
        taken.listen()
        port = taken.getsockname()[1]
        served = Served(tmp_path / "data", extra_args=("--foxglove", str(port)))
        with pytest.raises(AssertionError, match="exited 1"):
            served.start()
        assert (f"labd serve: [Errno 98] port {port} on 127.0.0.1 is in use (another labd serve?"
                " choose one with --foxglove)") in served.log()
        served.http.close()


def test_foxglove_is_off_by_default(tmp_path: Path) -> None:
    with Served(tmp_path / "data") as served:
        status = served.status()
        assert status["foxglove_url"] is None and status["api"]["foxglove"] is None
        assert "Foxglove" not in served.log()


def test_private_reads_ask_foxglove_for_a_token_too(tmp_path: Path,
                                                    monkeypatch: pytest.MonkeyPatch) -> None:
    # Reads are private (as when bound beyond loopback): the Foxglove port is a read like any
    # other. A Foxglove app cannot send a header, so the token may come in its URL.
    client = foxglove_client()
    monkeypatch.setenv("LABD_VIEWER_TOKEN", "viewer-secret")
    with Served(tmp_path / "data", extra_args=("--foxglove", "0", "--private-reads")) as served:
        url = served.status()["foxglove_url"]
        port = int(url.rsplit(":", 1)[1])
        host = f"127.0.0.1:{port}"
        missing = upgrade(port, host)
        assert missing.startswith("HTTP/1.1 401") and "?token=" in missing
        assert upgrade(port, host, target="/?token=wrong").startswith("HTTP/1.1 401")
        for target, headers in (("/?token=viewer-secret", ()),
                                ("/", ("Authorization: Bearer viewer-secret",)),
                                ("/", ("Cookie: labd_token=viewer-secret",)),
                                (f"/?token={served.token}", ())):
            reply = upgrade(port, host, target=target, headers=headers)
            assert reply.startswith("HTTP/1.1 101"), (target, headers, reply)

        seen = subprocess.run(["node", str(client), f"{url}/?token=viewer-secret", "5", "30000"],
                              capture_output=True, text=True, timeout=60)
        assert seen.returncode == 0, seen.stderr
        assert len(json.loads(seen.stdout)["ticks"]) == 5
        refused = subprocess.run(["node", str(client), url, "5", "10000"],
                                 capture_output=True, text=True, timeout=60)
        assert refused.returncode == 1 and "refused: HTTP 401" in refused.stderr

        # Guesses at the Foxglove port count with the API's: after ten wrong tokens the peer
        # is held back at both, whatever it sends, and the e-stop stays open.
        for _ in range(9):
            assert upgrade(port, host, target="/?token=guess").startswith("HTTP/1.1 401")
        held = upgrade(port, host, target="/?token=viewer-secret")
        assert held.startswith("HTTP/1.1 429"), held
        api = served.http.get("/api/status", headers={"Authorization": "Bearer guess"})
        assert api.status_code == 429
        assert served.http.post("/api/estop").status_code == 200
