"""Procedural meshes: tactile geometry (fine detail the gel can feel) and
low-poly visual copies (cheap for the software renderer).

Every builder returns ``(vertices (V, 3) in metres, faces (F, 3) int)``, closed
and with outward winding; :func:`merge_meshes` joins several into one (one mesh
geom renders in one draw call) and :func:`to_binary_stl` encodes one. Meshes
are handed to MuJoCo as in-memory binary STL files (``assets=``; see
:func:`mesh_assets`), so nothing is read from or written to disk. Meshes that
only one task needs and that follow its dimensions (a gear, a threaded lamp
base) stay in the task's module, built from the pieces here.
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


def wrapped_grid_faces(rows: int, cols: int) -> np.ndarray:
    """Triangles of a (rows, cols) vertex grid whose columns wrap around; outward
    winding when rows go up (+z) and columns counter-clockwise."""
    r, c = np.meshgrid(np.arange(rows - 1), np.arange(cols), indexing="ij")
    a = r * cols + c
    b = r * cols + (c + 1) % cols
    up_a, up_b = a + cols, b + cols
    return np.concatenate(
        [np.stack([a, b, up_b], -1).reshape(-1, 3), np.stack([a, up_b, up_a], -1).reshape(-1, 3)]
    )


def closed_tube(side: np.ndarray, bottom, top) -> tuple[np.ndarray, np.ndarray]:
    """A closed mesh from its side: a (rows, cols, 3) grid of vertices, rows going
    up, columns counter-clockwise seen from above and wrapping around, closed by
    fans to the points ``bottom`` and ``top`` (e.g. a cylinder, a screw thread, a
    globe whose first and last rings surround its poles)."""
    rows, cols = side.shape[:2]
    n = rows * cols
    verts = np.concatenate([side.reshape(-1, 3), [bottom, top]])
    i = np.arange(cols)
    j = (i + 1) % cols
    last = (rows - 1) * cols
    faces = np.concatenate([
        wrapped_grid_faces(rows, cols),
        np.stack([np.full(cols, n), j, i], 1),  # bottom cap, facing -z
        np.stack([np.full(cols, n + 1), last + i, last + j], 1),  # top cap, facing +z
    ])
    return verts, faces


def prism_mesh(radius: float, half_height: float, sides: int = 16):
    """A low-poly closed z-aligned cylinder centred at 0 (cheaper to render than
    MuJoCo's cylinder primitive, which the software renderer draws with many
    slices)."""
    a = np.arange(sides) * 2 * np.pi / sides
    ring = radius * np.stack([np.cos(a), np.sin(a)], axis=1)
    side = np.stack([np.column_stack([ring, np.full(sides, z)])
                     for z in (-half_height, half_height)])
    return closed_tube(side, [0.0, 0.0, -half_height], [0.0, 0.0, half_height])


_BOX_CORNERS = np.array([[x, y, z] for x in (-1, 1) for y in (-1, 1) for z in (-1, 1)], float)
_BOX_FACES = np.array([[0, 1, 3], [0, 3, 2], [4, 6, 7], [4, 7, 5], [0, 4, 5], [0, 5, 1],
                       [2, 3, 7], [2, 7, 6], [0, 2, 6], [0, 6, 4], [1, 5, 7], [1, 7, 3]])


def box_mesh(boxes) -> tuple[np.ndarray, np.ndarray]:
    """A set of axis-aligned boxes ``[(centre, half_sizes), ...]`` as one mesh.

    One mesh geom renders in one draw call where separate box geoms take one
    each: a task's looks and tactile details cost less rendering time.
    """
    vertices = [np.asarray(pos) + _BOX_CORNERS * np.asarray(half) for pos, half in boxes]
    faces = [_BOX_FACES + 8 * i for i in range(len(boxes))]
    return np.concatenate(vertices), np.concatenate(faces)


def spherical_cap(centre: np.ndarray, side: float, radius: float, height: float,
                  rings: int = 4, sides: int = 16) -> tuple[np.ndarray, np.ndarray]:
    """A spherical cap (e.g. a grip dot) of sphere ``radius`` and ``height``
    standing on a face whose outward normal is ``side`` (+1 or -1) times y, its
    base centred at ``centre``; closed by its base."""
    theta_max = np.arccos(1.0 - height / radius)
    theta = theta_max * np.arange(rings + 1)[::-1] / rings  # base ring first, apex last
    angle = 2 * np.pi * np.arange(sides) / sides
    sin_t, cos_t = np.sin(theta)[:, None], np.cos(theta)[:, None]
    y = np.broadcast_to(radius * (cos_t - 1.0) + height, (rings + 1, sides))  # y is up here
    rings_xyz = np.stack([radius * sin_t * np.cos(angle), y, radius * sin_t * np.sin(angle)], -1)
    vertices = np.concatenate([rings_xyz[:-1].reshape(-1, 3), [[0, height, 0], [0, 0, 0]]])
    apex, base = rings * sides, rings * sides + 1
    i, j = np.arange(sides), (np.arange(sides) + 1) % sides
    faces = [np.stack([np.full(sides, base), i, j], 1)]
    for r in range(rings - 1):
        a, b = r * sides, (r + 1) * sides
        faces += [np.stack([a + i, b + i, a + j], 1), np.stack([a + j, b + i, b + j], 1)]
    a = (rings - 1) * sides
    faces.append(np.stack([a + i, np.full(sides, apex), a + j], 1))
    faces = np.concatenate(faces)
    if side < 0:  # mirror onto the -y face, keeping the winding outward
        vertices = vertices * [1, -1, 1]
        faces = faces[:, ::-1]
    return vertices + centre, faces


def merge_meshes(parts) -> tuple[np.ndarray, np.ndarray]:
    """One mesh of several ``[(vertices, faces), ...]``."""
    offsets = np.cumsum([0] + [len(v) for v, _ in parts[:-1]])
    return (np.concatenate([v for v, _ in parts]),
            np.concatenate([f + o for (_, f), o in zip(parts, offsets)]))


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


def mesh_assets(mesh_files: dict[str, bytes], indent: str = "\n    ") -> str:
    """MJCF ``<mesh>`` assets for in-memory STL files: ``name.stl`` as mesh ``name``."""
    return "".join(f'{indent}<mesh name="{name[:-4]}" file="{name}"/>' for name in mesh_files)
