"""A viser client over the websocket, as the browser is one.

The client speaks viser's own wire protocol (viser-notes.md section 8): subprotocol
``viser-v<version>``, one ``ViewerCameraMessage`` to register, then frames of
``[8 B raw length][8 B compressed length][zstd msgpack][8-byte aligned raw arrays]``. It
applies every scene message to a table of nodes, so a test reads the scene the page would draw.
The format is viser's private one (``viser._messages``): keep this in tests only.
"""

from __future__ import annotations

import asyncio
import math
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import msgspec
import numpy as np
import pytest
import viser
import zstandard
from websockets.asyncio.client import ClientConnection, connect
from websockets.typing import Subprotocol

from labd.model import Chain, quat_to_matrix

PAPER = Chain.paper(3, length=0.1, mass=1.5, stiffness=5.0, damping=0.01)


@dataclass
class Node:
    """One scene node as the client holds it: message type, props, pose and visibility."""

    kind: str
    props: dict[str, Any]
    position: np.ndarray = field(default_factory=lambda: np.zeros(3))
    wxyz: np.ndarray = field(default_factory=lambda: np.array([1.0, 0.0, 0.0, 0.0]))
    visible: bool = True

    def array(self, prop: str, width: int) -> np.ndarray:
        """A numeric prop as float64 rows of ``width`` (arrays arrive flat on the wire)."""
        return np.asarray(self.props[prop], dtype=np.float64).reshape(-1, width)

    @property
    def rotation(self) -> np.ndarray:
        return quat_to_matrix(self.wxyz)


def decode_frame(frame: bytes) -> list[dict[str, Any]]:
    """One websocket frame from viser -> its messages, arrays restored as numpy views."""
    raw_length = int.from_bytes(frame[0:8], "little")
    compressed_length = int.from_bytes(frame[8:16], "little")
    inner = zstandard.ZstdDecompressor().decompress(
        frame[16 : 16 + compressed_length], max_output_size=raw_length
    )
    payload = msgspec.msgpack.decode(inner)
    buffers: list[bytes] = []
    offset = 16 + compressed_length
    for length in payload["binaryBufferLengths"]:
        offset += (8 - offset % 8) % 8
        buffers.append(frame[offset : offset + length])
        offset += length

    def restore(value: Any) -> Any:
        if isinstance(value, dict):
            if "__binary_index" in value and "dtype" in value:
                return np.frombuffer(buffers[value["__binary_index"]], dtype=value["dtype"])
            return {k: restore(v) for k, v in value.items()}
        if isinstance(value, list):
            return [restore(v) for v in value]
        return value

    messages: list[dict[str, Any]] = restore(payload["messages"])
    return messages


class SceneClient:
    """A registered viser client holding the scene it has been sent."""

    def __init__(self, url: str) -> None:
        self.ws_url = url.replace("http://", "ws://").rstrip("/")
        self.nodes: dict[str, Node] = {}
        self.gui: dict[str, dict[str, Any]] = {}
        self.frames = 0
        self._ws: ClientConnection | None = None

    async def __aenter__(self) -> SceneClient:
        self._ws = await connect(
            self.ws_url,
            subprotocols=[Subprotocol(f"viser-v{viser.__version__}")],
            max_size=None,
            compression=None,
        )
        camera = {
            "type": "ViewerCameraMessage",
            "wxyz": (1.0, 0.0, 0.0, 0.0),
            "position": (300.0, -300.0, 200.0),
            "fov": 1.0,
            "near": 1.0,
            "far": 10000.0,
            "image_height": 720,
            "image_width": 1280,
            "look_at": (0.0, 0.0, 50.0),
            "up_direction": (0.0, 0.0, 1.0),
        }
        await self._ws.send(msgspec.msgpack.encode(camera))
        return self

    async def __aexit__(self, *exc: object) -> None:
        assert self._ws is not None
        await self._ws.close()

    def apply(self, message: dict[str, Any]) -> None:
        kind = message["type"]
        name = message.get("name")
        if "props" in message and name is not None:
            self.nodes[name] = Node(kind, dict(message["props"]))
        elif kind == "SceneNodeUpdateMessage" and name in self.nodes:
            self.nodes[name].props.update(message["updates"])
        elif kind == "SetPositionMessage" and name in self.nodes:
            self.nodes[name].position = np.asarray(message["position"], dtype=np.float64)
        elif kind == "SetOrientationMessage" and name in self.nodes:
            self.nodes[name].wxyz = np.asarray(message["wxyz"], dtype=np.float64)
        elif kind == "SetSceneNodeVisibilityMessage" and name in self.nodes:
            self.nodes[name].visible = bool(message["visible"])
        elif kind == "RemoveSceneNodeMessage":
            self.nodes.pop(name, None)
        elif kind.startswith("Gui") and "props" in message:
            self.gui[message["uuid"]] = dict(message["props"])
        elif kind == "GuiUpdateMessage" and message["uuid"] in self.gui:
            self.gui[message["uuid"]].update(message["updates"])

    async def until(
        self, predicate: Callable[[SceneClient], bool], timeout_s: float = 5.0
    ) -> SceneClient:
        """Apply incoming frames until ``predicate(self)`` holds; fail after ``timeout_s``."""
        assert self._ws is not None
        try:
            async with asyncio.timeout(timeout_s):
                while not _holds(predicate, self):
                    frame = await self._ws.recv()
                    assert isinstance(frame, bytes)
                    self.frames += 1
                    for message in decode_frame(frame):
                        self.apply(message)
        except TimeoutError:
            pytest.fail(f"the served scene did not reach the expected state in {timeout_s} s")
        return self

    # ---- reading the scene back ---------------------------------------------------------

    def world(self, name: str, local_points: np.ndarray) -> np.ndarray:
        """Points given in node ``name``'s frame, in world coordinates (through its parents)."""
        points = np.asarray(local_points, dtype=np.float64)
        parts = name.strip("/").split("/")
        for depth in range(len(parts), 0, -1):
            node = self.nodes.get("/" + "/".join(parts[:depth]))
            if node is not None:
                points = points @ node.rotation.T + node.position
        return points

    def cylinder_ends(self, name: str) -> tuple[np.ndarray, np.ndarray]:
        """Start and end points (world) of the unit-cylinder instances of a batched mesh."""
        node = self.nodes[name]
        positions = node.array("batched_positions", 3)
        wxyzs = node.array("batched_wxyzs", 4)
        lengths = node.array("batched_scales", 3)[:, 2]
        axes = np.array([quat_to_matrix(w)[:, 2] for w in wxyzs])
        half = axes * lengths[:, None] / 2
        return self.world(name, positions - half), self.world(name, positions + half)

    def status_text(self) -> str:
        texts = [p.get("_markdown", p.get("content", "")) for p in self.gui.values()]
        return "\n".join(str(t) for t in texts)


def _holds(predicate: Callable[[SceneClient], bool], client: SceneClient) -> bool:
    try:
        return bool(predicate(client))
    except (KeyError, ValueError, IndexError):  # the node or prop has not arrived yet
        return False


def close(a: np.ndarray, b: np.ndarray, atol: float = 1e-3) -> bool:
    """Equal within ``atol`` (the wire carries float32 millimetres)."""
    a, b = np.asarray(a, dtype=np.float64), np.asarray(b, dtype=np.float64)
    return a.shape == b.shape and bool(np.allclose(a, b, rtol=1e-5, atol=atol))


def rotate_z(points: np.ndarray, phi: float) -> np.ndarray:
    c, s = math.cos(phi), math.sin(phi)
    return np.asarray(points) @ np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]]).T
