"""Small low-poly meshes (trees, poles, cars) and the vertex layouts of the two static buffers.

Meshes are non-indexed triangle lists ``(n, 3, 3)`` in object coordinates: x right, y forward,
z up, metres. Normals are not stored: the shaders take flat normals from screen-space derivatives.
"""

from __future__ import annotations

import numpy as np

#: road surface vertices: position, (u, v) in the edge frame, and three vec4 of cross-section data.
ROAD_DTYPE = np.dtype([("pos", "f4", 2), ("uv", "f4", 2), ("a1", "f4", 4), ("a2", "f4", 4), ("a3", "f4", 4)])
#: every other static vertex: position, colour, material parameters, material id + parameters.
LIT_DTYPE = np.dtype([("pos", "f4", 3), ("col", "u1", 4), ("uv", "f4", 4), ("mat", "f4", 4)])
#: the same with float64 frame positions, while the scene is built: float32 frame metres are 1.6 cm
#: apart at 150 km from the frame's centre, so the scene packs positions relative to its own origin.
ROAD_BUILD_DTYPE = np.dtype([("pos", "f8", 2), *((n, ROAD_DTYPE[n]) for n in ROAD_DTYPE.names[1:])])
LIT_BUILD_DTYPE = np.dtype([("pos", "f8", 3), *((n, LIT_DTYPE[n]) for n in LIT_DTYPE.names[1:])])

# Material ids of LIT_DTYPE["mat"][0]; the fragment shader switches on them.
PLAIN, FACADE, ROOF, SIDEWALK, GROUND, GLASS, LAMP, FOLIAGE = 0, 1, 2, 3, 4, 5, 6, 7
# Road flags (bits of ROAD_DTYPE["a3"][2]).
CROSS0, CROSS1, PARK_L, PARK_R, PLAIN_ASPHALT = 1, 2, 4, 8, 16


def box(x0: float, x1: float, y0: float, y1: float, z0: float, z1: float, *, bottom: bool = False) -> np.ndarray:
    """An axis-aligned box as triangles ``(10 or 12, 3, 3)``: top, -y, +y, -x, +x faces (+ bottom if asked)."""
    c = np.array([[x, y, z] for z in (z0, z1) for y in (y0, y1) for x in (x0, x1)], dtype=np.float64)
    quads = [(4, 5, 7, 6), (0, 1, 5, 4), (2, 6, 7, 3), (0, 4, 6, 2), (1, 3, 7, 5)]  # top, -y, +y, -x, +x
    if bottom:
        quads.append((0, 2, 3, 1))
    return _quads(c, quads)


def frustum(bottom: tuple[float, float, float, float], top: tuple[float, float, float, float], z0: float, z1: float) -> np.ndarray:
    """A box whose bottom rectangle ``(x0, x1, y0, y1)`` at ``z0`` tapers to ``top`` at ``z1`` (no bottom face)."""
    bx0, bx1, by0, by1 = bottom
    tx0, tx1, ty0, ty1 = top
    c = np.array(
        [[bx0, by0, z0], [bx1, by0, z0], [bx0, by1, z0], [bx1, by1, z0],
         [tx0, ty0, z1], [tx1, ty0, z1], [tx0, ty1, z1], [tx1, ty1, z1]], dtype=np.float64,
    )  # fmt: skip
    return _quads(c, [(4, 5, 7, 6), (0, 1, 5, 4), (2, 6, 7, 3), (0, 4, 6, 2), (1, 3, 7, 5)])


def prism(radius: float, z0: float, z1: float, sides: int = 6) -> np.ndarray:
    """A vertical prism (trunk, pole) without caps, ``(2 sides, 3, 3)``."""
    a = np.linspace(0.0, 2 * np.pi, sides + 1)
    x, y = radius * np.cos(a), radius * np.sin(a)
    tris = []
    for i in range(sides):
        p0, p1 = (x[i], y[i]), (x[i + 1], y[i + 1])
        q = [(p0[0], p0[1], z0), (p1[0], p1[1], z0), (p1[0], p1[1], z1), (p0[0], p0[1], z1)]
        tris += [(q[0], q[1], q[2]), (q[0], q[2], q[3])]
    return np.asarray(tris, dtype=np.float64)


def icosahedron(radius: float) -> np.ndarray:
    """A regular icosahedron centred on the origin, ``(20, 3, 3)`` (a tree crown)."""
    t = (1.0 + 5**0.5) / 2.0
    v = np.array([[-1, t, 0], [1, t, 0], [-1, -t, 0], [1, -t, 0], [0, -1, t], [0, 1, t], [0, -1, -t],
                  [0, 1, -t], [t, 0, -1], [t, 0, 1], [-t, 0, -1], [-t, 0, 1]], dtype=np.float64)  # fmt: skip
    v *= radius / np.linalg.norm(v[0])
    f = [(0, 11, 5), (0, 5, 1), (0, 1, 7), (0, 7, 10), (0, 10, 11), (1, 5, 9), (5, 11, 4), (11, 10, 2),
         (10, 7, 6), (7, 1, 8), (3, 9, 4), (3, 4, 2), (3, 2, 6), (3, 6, 8), (3, 8, 9), (4, 9, 5),
         (2, 4, 11), (6, 2, 10), (8, 6, 7), (9, 8, 1)]  # fmt: skip
    return v[np.asarray(f)]


def car() -> tuple[np.ndarray, np.ndarray]:
    """A low-poly car 4.4 m long, 1.8 m wide, facing +y: 36 triangles and a part code per triangle.

    Part codes: 0 body (takes the car's colour), 1 glass, 2 tyres (one dark box per axle, sides only).
    """
    body = box(-0.9, 0.9, -2.2, 2.2, 0.3, 0.95)
    cabin = frustum((-0.85, 0.85, -1.25, 1.0), (-0.72, 0.72, -0.95, 0.45), 0.95, 1.48)
    axles = [box(-0.86, 0.86, sy - 0.33, sy + 0.33, 0.0, 0.62)[2:] for sy in (-1.4, 1.4)]
    tris = np.concatenate([body, cabin, *axles])
    part = np.concatenate([np.zeros(len(body)), np.ones(len(cabin)), np.full(sum(len(a) for a in axles), 2)])
    return tris, part.astype(np.int64)


def place(tris: np.ndarray, x: np.ndarray, y: np.ndarray, heading_grid_deg: np.ndarray, scale: np.ndarray | None = None) -> np.ndarray:
    """Copies of an object mesh at frame positions, turned to grid headings: ``(k, n_tri, 3, 3)``.

    The object's +y axis ends up along the heading (clockwise from grid north).
    """
    h = np.radians(np.asarray(heading_grid_deg, dtype=np.float64))
    c, s = np.cos(h)[:, None, None], np.sin(h)[:, None, None]
    p = np.broadcast_to(tris, (len(h),) + tris.shape)
    if scale is not None:
        p = p * np.asarray(scale)[:, None, None, None]
    # Rotating +y (north) to bearing h: x' = x cos h + y sin h, y' = -x sin h + y cos h.
    out = np.empty(p.shape)
    out[..., 0] = p[..., 0] * c + p[..., 1] * s + np.asarray(x)[:, None, None]
    out[..., 1] = -p[..., 0] * s + p[..., 1] * c + np.asarray(y)[:, None, None]
    out[..., 2] = p[..., 2]
    return out


def lit_vertices(tris: np.ndarray, colour: np.ndarray, material: int, uv: np.ndarray | None = None, mat: np.ndarray | None = None) -> np.ndarray:
    """Pack triangles ``(n, 3, 3)`` into :data:`LIT_BUILD_DTYPE` vertices ``(3 n,)`` (frame metres, float64).

    ``colour`` is RGB(A) uint8, one per triangle or one for all; ``uv`` and ``mat`` (material
    parameters ``mat[1:]``) per vertex ``(3 n, 4)`` or omitted (zeros).
    """
    n = len(tris)
    out = np.zeros(3 * n, dtype=LIT_BUILD_DTYPE)
    out["pos"] = tris.reshape(-1, 3)
    col = np.asarray(colour, dtype=np.uint8)
    if col.shape[-1] == 3:
        col = np.concatenate([col, np.full(col.shape[:-1] + (1,), 255, np.uint8)], axis=-1)
    out["col"] = np.repeat(col.reshape(-1, 4), 3, axis=0) if col.ndim == 2 else col
    if uv is not None:
        out["uv"] = uv
    if mat is not None:
        out["mat"] = mat
    out["mat"][:, 0] = material
    return out


def _quads(corners: np.ndarray, quads: list[tuple[int, int, int, int]]) -> np.ndarray:
    q = np.asarray(quads)  # two triangles per quad, quad after quad (so slicing drops whole faces)
    return np.stack([corners[q[:, [0, 1, 2]]], corners[q[:, [0, 2, 3]]]], axis=1).reshape(-1, 3, 3)


def packed(vertices: np.ndarray, dtype: np.dtype, origin: np.ndarray) -> np.ndarray:
    """Build-time vertices as GPU vertices of ``dtype``: positions minus ``origin`` ``(x, y)``, then float32."""
    out = np.empty(len(vertices), dtype=dtype)
    for name in dtype.names:
        out[name] = vertices[name]
    out["pos"][:, :2] = vertices["pos"][:, :2] - np.asarray(origin, dtype=np.float64)
    return out
