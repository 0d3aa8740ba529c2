"""Vectorised triangle soup for the town: quads and boxes as vertex arrays in the renderer's
layout (position 3, normal 3, uv 2, tint 3, flags 2; see gl.VERTEX_FORMAT)."""

from __future__ import annotations

import numpy as np

# Corner weights (along edge_u, along edge_v) of the two triangles of a quad.
_QUAD_CORNERS = np.array([[0, 0], [1, 0], [1, 1], [0, 0], [1, 1], [0, 1]], dtype=np.float64)


def quads(
    origin: np.ndarray,
    edge_u: np.ndarray,
    edge_v: np.ndarray,
    *,
    uv_period: np.ndarray | None = None,
    uv_map: np.ndarray | None = None,
    tint: np.ndarray | None = None,
    flags: np.ndarray | None = None,
) -> np.ndarray:
    """Vertices (6Q, 13) float32 of Q parallelograms origin + a * edge_u + b * edge_v, a, b in [0, 1].

    origin, edge_u, edge_v: (Q, 3) world metres. uv_period: (Q, 2) metres per texture repeat along
    u and v; None maps each quad onto the texture once. uv_map: (Q, 3, 2) instead of uv_period, the
    texture coordinates map[0] + a * map[1] + b * map[2] (crops, offsets, mirrors, rotations). tint: (Q, 3) colour multipliers (1 = none).
    flags: (Q, 2) (emissive selector, kind), see shaders.py.
    """
    origin, edge_u, edge_v = np.broadcast_arrays(*(np.atleast_2d(np.asarray(a, dtype=np.float64)) for a in (origin, edge_u, edge_v)))
    count = len(origin)
    if count == 0:
        return np.zeros((0, 13), np.float32)
    normal = np.cross(edge_u, edge_v)
    normal = normal / np.linalg.norm(normal, axis=1, keepdims=True)
    a, b = _QUAD_CORNERS[:, 0][None, :, None], _QUAD_CORNERS[:, 1][None, :, None]
    position = origin[:, None] + a * edge_u[:, None] + b * edge_v[:, None]
    uv = _periodic_uv(edge_u, edge_v, uv_period, a, b) if uv_map is None else _mapped_uv(uv_map, count, a, b)
    tint = np.ones((count, 3)) if tint is None else np.broadcast_to(np.asarray(tint, np.float64).reshape(-1, 3), (count, 3))
    flags = np.zeros((count, 2)) if flags is None else np.broadcast_to(np.asarray(flags, np.float64).reshape(-1, 2), (count, 2))
    per_vertex = [position, np.repeat(normal[:, None], 6, 1), uv, np.repeat(tint[:, None], 6, 1), np.repeat(flags[:, None], 6, 1)]
    return np.concatenate(per_vertex, axis=2).reshape(-1, 13).astype(np.float32)


def _periodic_uv(edge_u: np.ndarray, edge_v: np.ndarray, uv_period: np.ndarray | None, a: np.ndarray, b: np.ndarray) -> np.ndarray:
    if uv_period is None:
        repeats = np.ones((len(edge_u), 2))
    else:
        lengths = np.stack([np.linalg.norm(edge_u, axis=1), np.linalg.norm(edge_v, axis=1)], axis=1)
        repeats = lengths / np.asarray(uv_period, dtype=np.float64).reshape(-1, 2)
    # Texture row 0 is the image's top row: v runs downwards, so the quad's bottom edge gets v = repeats.
    return np.concatenate([a * repeats[:, None, :1], (1 - b) * repeats[:, None, 1:]], axis=2)


def _mapped_uv(uv_map: np.ndarray, count: int, a: np.ndarray, b: np.ndarray) -> np.ndarray:
    uv_map = np.broadcast_to(np.asarray(uv_map, np.float64), (count, 3, 2))
    return uv_map[:, None, 0] + a * uv_map[:, None, 1] + b * uv_map[:, None, 2]


def box_faces(
    center: np.ndarray, size: np.ndarray, yaw: np.ndarray
) -> tuple[tuple[np.ndarray, np.ndarray, np.ndarray], tuple[np.ndarray, np.ndarray, np.ndarray]]:
    """The 4 walls and the top of B boxes standing on z = center_z.

    center: (B, 3) the middle of the bottom face; size: (B, 3) length along the yaw direction,
    width, height; yaw: (B,) radians. Returns (origin, edge_u, edge_v) of the walls (4B quads, in
    the order front, right, back, left of each box, edge_v pointing up) and of the tops (B quads).
    """
    center, size = np.atleast_2d(center).astype(np.float64), np.atleast_2d(size).astype(np.float64)
    yaw = np.atleast_1d(yaw).astype(np.float64)
    along = np.stack([np.cos(yaw), np.sin(yaw), np.zeros_like(yaw)], axis=1) * size[:, :1]
    across = np.stack([-np.sin(yaw), np.cos(yaw), np.zeros_like(yaw)], axis=1) * size[:, 1:2]
    up = np.zeros_like(center)
    up[:, 2] = size[:, 2]
    c0 = center - along / 2 - across / 2  # corners counter-clockwise seen from above
    corners = np.stack([c0, c0 + along, c0 + along + across, c0 + across], axis=1)
    edges = np.roll(corners, -1, axis=1) - corners
    walls = (corners.reshape(-1, 3), edges.reshape(-1, 3), np.repeat(up, 4, axis=0))
    tops = (c0 + up, along, across)
    return walls, tops
