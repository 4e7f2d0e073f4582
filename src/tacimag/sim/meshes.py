"""Procedural meshes for tactile-only geometry (fine detail the gel can feel).

Meshes are handed to MuJoCo as in-memory binary STL files (``assets=``), so
nothing is read from or written to disk.
"""

from __future__ import annotations

import numpy as np

_ICOSAHEDRON_FACES = np.array(
    [[0, 11, 5], [0, 5, 1], [0, 1, 7], [0, 7, 10], [0, 10, 11], [1, 5, 9], [5, 11, 4],
     [11, 10, 2], [10, 7, 6], [7, 1, 8], [3, 9, 4], [3, 4, 2], [3, 2, 6], [3, 6, 8],
     [3, 8, 9], [4, 9, 5], [2, 4, 11], [6, 2, 10], [8, 6, 7], [9, 8, 1]]
)


def icosphere(subdivisions: int) -> tuple[np.ndarray, np.ndarray]:
    """Unit sphere: (V, 3) float vertices and (F, 3) int faces, outward winding.

    ``subdivisions=5`` gives 10,242 vertices (edges ~3.5% of the radius).
    """
    t = (1.0 + 5**0.5) / 2.0
    verts = np.array(
        [[-1, t, 0], [1, t, 0], [-1, -t, 0], [1, -t, 0], [0, -1, t], [0, 1, t],
         [0, -1, -t], [0, 1, -t], [t, 0, -1], [t, 0, 1], [-t, 0, -1], [-t, 0, 1]], dtype=float
    )
    verts /= np.linalg.norm(verts, axis=1, keepdims=True)
    faces = _ICOSAHEDRON_FACES.copy()
    for _ in range(subdivisions):
        edges = np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]])
        edges.sort(axis=1)
        unique, inverse = np.unique(edges, axis=0, return_inverse=True)
        mid = verts[unique[:, 0]] + verts[unique[:, 1]]
        mid /= np.linalg.norm(mid, axis=1, keepdims=True)
        mid_index = len(verts) + inverse.reshape(3, -1).T  # (F, 3): mids of edges 01, 12, 20
        verts = np.concatenate([verts, mid])
        a, b, c = faces.T
        ab, bc, ca = mid_index.T
        faces = np.concatenate(
            [np.stack(f, axis=1) for f in ([a, ab, ca], [b, bc, ab], [c, ca, bc], [ab, bc, ca])]
        )
    return verts, faces


def fibonacci_sphere(n: int) -> np.ndarray:
    """(n, 3) nearly uniform unit vectors."""
    i = np.arange(n) + 0.5
    phi = np.arccos(1.0 - 2.0 * i / n)
    theta = np.pi * (1.0 + 5**0.5) * i
    return np.stack([np.cos(theta) * np.sin(phi), np.sin(theta) * np.sin(phi), np.cos(phi)], 1)


def dimpled_sphere(radius: float, n_dimples: int = 330, dimple_radius: float = 0.0018,
                   dimple_depth: float = 0.0003, subdivisions: int = 5):
    """A golf ball: sphere of ``radius`` (m) with spherical-cap dimples.

    Returns (vertices (V, 3) in metres, faces (F, 3)).
    """
    unit, faces = icosphere(subdivisions)
    centres = fibonacci_sphere(n_dimples)
    cos_nearest = (unit @ centres.T).max(axis=1)
    angle = np.arccos(np.clip(cos_nearest, -1.0, 1.0))
    reach = dimple_radius / radius
    inside = angle < reach
    depth = np.where(inside, dimple_depth * (1.0 - (angle / reach) ** 2), 0.0)
    return unit * (radius - depth)[:, None], faces


def smooth_sphere(radius: float, subdivisions: int = 5):
    unit, faces = icosphere(subdivisions)
    return unit * radius, faces


def to_binary_stl(vertices: np.ndarray, faces: np.ndarray) -> bytes:
    """Encode a triangle mesh as binary STL bytes."""
    tri = vertices[faces].astype(np.float32)
    normals = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    normals /= np.maximum(np.linalg.norm(normals, axis=1, keepdims=True), 1e-12)
    record = np.dtype([("n", "<f4", 3), ("v", "<f4", (3, 3)), ("attr", "<u2")])
    data = np.zeros(len(faces), dtype=record)
    data["n"] = normals
    data["v"] = tri
    header = b"tacimag procedural mesh".ljust(80, b" ")
    return header + np.uint32(len(faces)).tobytes() + data.tobytes()
