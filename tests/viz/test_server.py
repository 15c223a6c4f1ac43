"""The viser server: what a client connected to it is served, and that publish() never waits."""

from __future__ import annotations

import base64
import fcntl
import math
import os
import socket
import statistics
import struct
import termios
import threading
import time
import urllib.error
import urllib.request
from collections.abc import Iterator
from pathlib import Path

import msgspec
import numpy as np
import pytest
import viser
from _viser_client import PAPER, SceneClient, close, rotate_z

from labd.model import Disturbance, attainable_equilibrium, joint_positions
from labd.runs import Snapshot, State
from labd.viz import VizPortInUse, VizServer, mean_estimate_equilibrium

pytestmark = pytest.mark.timeout(10)

K, LT = PAPER.stiffness, PAPER.total_length
FORCE_MM_PER_N = 1000.0 * 2 * LT**2 / K  # the default arrow scale, 2 lT^2 / k


def snapshot(**overrides: object) -> Snapshot:
    values: dict[str, object] = dict(
        t=1.0,
        tick=40,
        state=State.RUNNING,
        theta=1.1,
        theta_d=math.pi / 2,
        theta_dot=0.0,
        phi=0.7,
        phi_d=0.9,
        u=1.0,
        estimate=-10.0,
        estimate_kind="d0",
        controller="energy_shaping",
        q=(0.5, 0.4, 0.2),
        disturbance="tip_force",
        simulated=True,
    )
    values.update(overrides)
    return Snapshot(**values)  # type: ignore[arg-type]


@pytest.fixture
def viz() -> Iterator[VizServer]:
    server = VizServer(PAPER)
    yield server
    server.stop()


def planar_to_world(points_m: np.ndarray, phi: float) -> np.ndarray:
    """Model (x, y) [m] -> world [mm]: the bending plane is x-z rotated by phi about z."""
    local = 1000.0 * np.column_stack([points_m[:, 0], np.zeros(len(points_m)), points_m[:, 1]])
    return rotate_z(local, phi)


def chain_matches(client: SceneClient, q: np.ndarray, phi: float) -> bool:
    """The links and joints the client holds are the chain at q in the plane phi."""
    expected = planar_to_world(joint_positions(PAPER, q), phi)
    starts, ends = client.cylinder_ends("/robot/links")
    joints = client.world(
        "/robot/joints", client.nodes["/robot/joints"].array("batched_positions", 3)
    )
    return (
        close(starts, expected[:-1]) and close(ends, expected[1:]) and close(joints, expected[1:])
    )


def ghost_matches(client: SceneClient, theta_d: float, phi_d: float) -> bool:
    expected = planar_to_world(joint_positions(PAPER, np.full(3, theta_d / 3)), phi_d)
    starts, ends = client.cylinder_ends("/setpoint/links")
    return close(starts, expected[1:-1]) and close(ends, expected[2:])


def arrow(client: SceneClient) -> np.ndarray:
    node = client.nodes["/robot/force"]
    return client.world("/robot/force", node.array("points", 3))


def sensor_matches(client: SceneClient, tip_world: np.ndarray, theta: float, phi: float) -> bool:
    sensor = client.nodes["/sensor"]
    axis = (math.sin(theta) * math.cos(phi), math.sin(theta) * math.sin(phi), math.cos(theta))
    return close(sensor.position, tip_world) and close(sensor.rotation[:, 2], axis, atol=1e-5)


# ---- the served scene ------------------------------------------------------------------------


async def test_simulated_profile_draws_the_plant_joints(viz):
    snap = snapshot()
    q = np.array(snap.q)
    async with SceneClient(viz.url) as client:  # connected before the first snapshot
        viz.publish(snap)
        await client.until(
            lambda c: chain_matches(c, q, snap.phi) and c.nodes["/robot/force"].visible
        )

        kinds = {name: node.kind for name, node in client.nodes.items()}
        assert kinds["/robot"] == kinds["/setpoint"] == kinds["/sensor"] == "FrameMessage"
        assert kinds["/robot/links"] == kinds["/robot/joints"] == "BatchedMeshesMessage"
        assert kinds["/setpoint/links"] == "BatchedMeshesMessage"
        assert kinds["/robot/force"] == "ArrowMessage"
        assert kinds["/robot/plane"] == "GridMessage"
        assert client.nodes["/robot/plane"].props["plane"] == "xz"  # the bending plane, rotated

        assert ghost_matches(client, snap.theta_d, snap.phi_d)
        assert client.nodes["/setpoint/links"].props["opacity"] < 1  # a translucent ghost
        tip = planar_to_world(joint_positions(PAPER, q), snap.phi)[-1]
        start, end = arrow(client)
        # P = -10 N along the straight axis: an arrow from the tip towards the base.
        assert close(start, tip) and close(end - start, [0.0, 0.0, -10.0 * FORCE_MM_PER_N])
        assert sensor_matches(client, tip, snap.theta, snap.phi)
        colours = client.nodes["/robot/links"].array("batched_colors", 3)
        assert np.all(colours == (52, 110, 190))  # the plant's colour


async def test_bench_shape_comes_from_theta_and_the_mean_estimate():
    # Law (29) on the bench: no q, the mean estimate xi, a tip mass assumed.
    with VizServer(PAPER, assumed_disturbance="tip_force") as viz:
        xi = -0.3
        snap = snapshot(
            q=None,
            simulated=False,
            disturbance="none",
            estimate=xi,
            estimate_kind="mean",
            controller="compact",
            theta=1.0,
        )
        viz.publish(snap)
        assert viz.flush()
        solved = mean_estimate_equilibrium(PAPER, snap.theta, xi, "tip_force")
        assert solved is not None
        q, P = solved
        # Cross-check with the model: (21) with that P gives the same q.
        np.testing.assert_allclose(
            attainable_equilibrium(PAPER, snap.theta, P, Disturbance("tip_force")).q, q, atol=1e-8
        )
        assert np.ptp(q) > 0.01  # not constant curvature
        async with SceneClient(viz.url) as client:  # a late joiner gets the current scene
            await client.until(lambda c: chain_matches(c, q, snap.phi))
            start, end = arrow(client)
            assert close(end - start, [0.0, 0.0, P * FORCE_MM_PER_N])
            colours = client.nodes["/robot/links"].array("batched_colors", 3)
            assert np.all(colours == (225, 130, 30))  # reconstructed through (21)
            assert "through (21)" in client.status_text()


async def test_bench_without_estimate_is_constant_curvature_and_hides_the_arrow(viz):
    async with SceneClient(viz.url) as client:
        viz.publish(snapshot())
        await client.until(lambda c: c.nodes["/robot/force"].visible)
        snap = snapshot(
            q=None,
            disturbance="none",
            estimate=None,
            estimate_kind=None,
            theta=0.8,
            phi=-2.0,
            theta_d=0.3,
            phi_d=-2.0,
        )
        viz.publish(snap)
        await client.until(
            lambda c: (
                chain_matches(c, np.full(3, 0.8 / 3), -2.0)
                and not c.nodes["/robot/force"].visible
                and ghost_matches(c, 0.3, -2.0)
            )
        )


async def test_updates_follow_the_snapshots(viz):
    async with SceneClient(viz.url) as client:
        for i in range(5):
            q = np.array([0.1 * i, -0.05 * i, 0.3])
            viz.publish(snapshot(q=tuple(q), theta=float(q.sum()), phi=0.3 * i))
            await client.until(lambda c, q=q, i=i: chain_matches(c, q, 0.3 * i))
        # The text panel changes at 5 Hz at most, and catches up with the last snapshot.
        viz.publish(snapshot(state=State.ARMED))
        viz.publish(snapshot(state=State.ESTOP))
        await client.until(lambda c: "**ESTOP**" in c.status_text())


def test_the_page_is_served_over_http(viz):
    with urllib.request.urlopen(viz.url, timeout=5) as response:
        assert response.status == 200
        assert response.headers["Content-Type"].startswith("text/html")


def status_for(url: str, headers: dict[str, str]) -> int:
    request = urllib.request.Request(url, headers=headers)
    try:
        with urllib.request.urlopen(request, timeout=5) as response:
            return int(response.status)
    except urllib.error.HTTPError as error:
        return int(error.code)


def test_other_host_names_and_foreign_pages_are_refused(viz):
    own = f"127.0.0.1:{viz.port}"
    assert status_for(viz.url, {"Host": own}) == 200
    assert status_for(viz.url, {"Host": f"localhost:{viz.port}"}) == 200
    assert status_for(viz.url, {"Host": f"evil.example:{viz.port}"}) == 403  # DNS rebinding
    websocket = {"Host": own, "Connection": "Upgrade", "Upgrade": "websocket",
                 "Sec-WebSocket-Version": "13", "Sec-WebSocket-Key": "dGhlIHNhbXBsZSBub25jZQ==",
                 "Sec-WebSocket-Protocol": f"viser-v{viser.__version__}"}
    assert status_for(viz.url, {**websocket, "Origin": "http://evil.example"}) == 403
    with socket.create_connection(("127.0.0.1", viz.port), timeout=5) as sock:
        request = "GET / HTTP/1.1\r\n" + "".join(
            f"{k}: {v}\r\n" for k, v in {**websocket, "Origin": f"http://{own}"}.items())
        sock.sendall((request + "\r\n").encode())
        assert sock.recv(4096).startswith(b"HTTP/1.1 101")  # its own page may connect


# ---- binding -------------------------------------------------------------------------------


def listening_addresses(port: int) -> list[str]:
    """Local addresses of the sockets LISTENing on ``port``, from /proc/net/tcp{,6}."""
    found = []
    for table in ("/proc/net/tcp", "/proc/net/tcp6"):
        if not Path(table).exists():
            continue
        for line in Path(table).read_text().splitlines()[1:]:
            local, state = line.split()[1], line.split()[3]
            address, port_hex = local.split(":")
            if state == "0A" and int(port_hex, 16) == port:
                found.append(address)
    return found


def test_binds_loopback_by_default(viz):
    assert viz.host == "127.0.0.1"
    assert viz.url == f"http://127.0.0.1:{viz.port}/"
    if not Path("/proc/net/tcp").exists():
        pytest.skip("no /proc/net/tcp to read the bound address from")
    assert listening_addresses(viz.port) == ["0100007F"]  # 127.0.0.1, and nothing else


def test_a_given_port_is_used_or_refused():
    with socket.socket() as probe:
        probe.bind(("127.0.0.1", 0))
        port = probe.getsockname()[1]
    with VizServer(PAPER, port=port) as viz:
        assert viz.port == port
        with pytest.raises(VizPortInUse):
            VizServer(PAPER, port=port)  # viser alone would silently take port + 1


# ---- never blocking the loop -----------------------------------------------------------------


def publish_times(viz: VizServer, count: int) -> list[float]:
    times = []
    for i in range(count):
        snap = snapshot(theta=1.0 + 1e-4 * i, q=(0.5 + 1e-4 * i, 0.4, 0.2))
        started = time.perf_counter()
        viz.publish(snap)
        times.append(time.perf_counter() - started)
    return times


def assert_quick(times: list[float]) -> None:
    # Typically a few microseconds; the bounds leave room for GIL hand-overs on a busy box.
    assert statistics.mean(times) < 1e-4, f"mean {statistics.mean(times) * 1e6:.1f} us"
    assert statistics.median(times) < 5e-5
    assert max(times) < 0.05


def test_publish_returns_at_once_with_no_client(viz):
    assert_quick(publish_times(viz, 2000))
    assert viz.flush()
    stats = viz.stats
    assert stats.published == 2000 and stats.errors == 0
    assert stats.rendered < 2000  # coalesced: latest wins


class StuckViz(VizServer):
    """A view whose worker hangs in its first update until released."""

    def __init__(self) -> None:
        self.entered = threading.Event()
        self.release = threading.Event()
        super().__init__(PAPER)

    def _render(self, snapshot):  # type: ignore[no-untyped-def]
        self.entered.set()
        assert self.release.wait(timeout=5.0)
        return super()._render(snapshot)


async def test_publish_does_not_wait_for_a_stuck_worker_and_latest_wins():
    viz = StuckViz()
    try:
        viz.publish(snapshot())
        assert viz.entered.wait(timeout=5.0)
        times = publish_times(viz, 500)  # the worker is stuck in the first update
        assert_quick(times)
        last_q = np.array([0.5 + 1e-4 * 499, 0.4, 0.2])
        viz.release.set()
        assert viz.flush()
        assert viz.stats.rendered == 2  # the first snapshot, then only the latest of 500
        async with SceneClient(viz.url) as client:
            await client.until(lambda c: chain_matches(c, last_q, 0.7))
    finally:
        viz.release.set()
        viz.stop()


def open_slow_client(url: str) -> socket.socket:
    """A websocket client that registers like a browser, then never reads again."""
    host, port = url.removeprefix("http://").rstrip("/").split(":")
    sock = socket.socket()
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 2048)
    sock.connect((host, int(port)))
    key = base64.b64encode(os.urandom(16)).decode()
    sock.sendall(
        (
            f"GET / HTTP/1.1\r\nHost: {host}:{port}\r\nUpgrade: websocket\r\n"
            f"Connection: Upgrade\r\nSec-WebSocket-Key: {key}\r\nSec-WebSocket-Version: 13\r\n"
            f"Sec-WebSocket-Protocol: viser-v{viser.__version__}\r\n\r\n"
        ).encode()
    )
    head = b""
    while b"\r\n\r\n" not in head:
        head += sock.recv(1)  # byte by byte: leave the first frames unread
    assert head.startswith(b"HTTP/1.1 101"), head
    payload = msgspec.msgpack.encode(
        {
            "type": "ViewerCameraMessage",
            "wxyz": (1.0, 0.0, 0.0, 0.0),
            "position": (1.0, 1.0, 1.0),
            "fov": 1.0,
            "near": 0.1,
            "far": 1e4,
            "image_height": 480,
            "image_width": 640,
            "look_at": (0.0, 0.0, 0.0),
            "up_direction": (0.0, 0.0, 1.0),
        }
    )
    mask = os.urandom(4)
    masked = bytes(b ^ mask[i % 4] for i, b in enumerate(payload))
    assert 126 <= len(payload) < 2**16  # a masked binary frame with a 16-bit length
    sock.sendall(bytes([0x82, 0x80 | 126]) + struct.pack("!H", len(payload)) + mask + masked)
    return sock


def unread_bytes(sock: socket.socket) -> int:
    return int(struct.unpack("i", fcntl.ioctl(sock, termios.FIONREAD, b"\0\0\0\0"))[0])


async def test_a_slow_client_holds_up_neither_publish_nor_other_clients(viz):
    slow = open_slow_client(viz.url)
    try:  # close it before the server stops: viser waits for a silent peer's close
        async with SceneClient(viz.url) as client:
            for round_ in range(3):
                assert_quick(publish_times(viz, 300))
                assert viz.flush()  # the worker keeps updating the scene
                q = np.array([0.5 + 1e-4 * 299, 0.4, 0.2])
                await client.until(lambda c, q=q: chain_matches(c, q, 0.7))
                viz.publish(snapshot(q=(0.1 * round_, 0.2, 0.3)))
                await client.until(
                    lambda c, r=round_: chain_matches(c, np.array([0.1 * r, 0.2, 0.3]), 0.7)
                )
        assert unread_bytes(slow) > 0  # it really is behind: frames sit unread in its buffer
    finally:
        slow.close()


# ---- lifecycle -----------------------------------------------------------------------------


def test_stop_is_idempotent_and_publish_after_stop_is_ignored():
    viz = VizServer(PAPER)
    viz.publish(snapshot())
    viz.stop()
    viz.stop()
    viz.publish(snapshot())
    assert viz.stats.published == 1
    assert not viz.flush(timeout_s=0.1)
    # (the autouse fixture checks that the worker and viser's threads are gone)


async def test_a_snapshot_that_cannot_be_drawn_is_skipped(viz):
    viz.publish(snapshot(theta=math.nan, q=None))
    assert viz.flush()
    assert viz.stats.skipped == 1 and viz.stats.errors == 0
    viz.publish(snapshot(q=(0.1, 0.2)))  # the wrong number of joints: reconstructed instead
    assert viz.flush()
    assert viz.stats.rendered == 1 and viz.stats.errors == 0
