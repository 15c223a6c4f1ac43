"""Small triangle meshes for batched instancing: a sphere and a unit cylinder."""

from __future__ import annotations

import numpy as np
import numpy.typing as npt

Vertices = npt.NDArray[np.float32]
Faces = npt.NDArray[np.uint32]


def uv_sphere(radius: float, *, segments: int = 16, rings: int = 10) -> tuple[Vertices, Faces]:
    """A UV sphere of ``radius`` about the origin: ``(vertices (V, 3), faces (F, 3))``."""
    polar = np.linspace(0.0, np.pi, rings + 1)
    azimuth = np.linspace(0.0, 2 * np.pi, segments, endpoint=False)
    p, a = np.meshgrid(polar, azimuth, indexing="ij")
    vertices = radius * np.stack([np.sin(p) * np.cos(a), np.sin(p) * np.sin(a), np.cos(p)], -1)
    index = np.arange((rings + 1) * segments).reshape(rings + 1, segments)
    nxt = np.roll(index, -1, axis=1)
    quads_a = np.stack([index[:-1], index[1:], nxt[1:]], -1).reshape(-1, 3)
    quads_b = np.stack([index[:-1], nxt[1:], nxt[:-1]], -1).reshape(-1, 3)
    faces = np.concatenate([quads_a, quads_b])
    # Drop the degenerate triangles at the poles (rows 0 and `rings` collapse to a point).
    points = vertices.reshape(-1, 3)
    edge_1 = points[faces[:, 1]] - points[faces[:, 0]]
    edge_2 = points[faces[:, 2]] - points[faces[:, 0]]
    area = np.linalg.norm(np.cross(edge_1, edge_2), axis=1)
    return points.astype(np.float32), faces[area > 1e-12 * radius**2].astype(np.uint32)


def unit_cylinder(*, segments: int = 20) -> tuple[Vertices, Faces]:
    """A capped cylinder of radius 1 and height 1 along z, centred on the origin.

    Instances scale it by ``(r, r, length)`` and rotate its axis onto the segment.
    """
    a = np.linspace(0.0, 2 * np.pi, segments, endpoint=False)
    ring = np.stack([np.cos(a), np.sin(a)], -1)
    bottom = np.column_stack([ring, np.full(segments, -0.5)])
    top = np.column_stack([ring, np.full(segments, 0.5)])
    vertices = np.vstack([bottom, top, [[0.0, 0.0, -0.5], [0.0, 0.0, 0.5]]])
    i = np.arange(segments)
    j = (i + 1) % segments
    centre_bottom, centre_top = 2 * segments, 2 * segments + 1
    faces = np.concatenate(
        [
            np.stack([i, j, j + segments], -1),
            np.stack([i, j + segments, i + segments], -1),
            np.stack([np.full(segments, centre_bottom), j, i], -1),
            np.stack([np.full(segments, centre_top), i + segments, j + segments], -1),
        ]
    )
    return vertices.astype(np.float32), faces.astype(np.uint32)
