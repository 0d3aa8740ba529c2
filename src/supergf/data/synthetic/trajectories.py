"""Camera paths through the town: routes along the streets, sampled like a car (right lane) or a
walker (sidewalk), and the exact world-to-camera poses (COLMAP: x_cam = R X + t, y down, z forward)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from supergf.data.synthetic.scene import TownLayout


def random_route(layout: TownLayout, rng: np.random.Generator, length: float) -> np.ndarray:
    """Junction-to-junction polyline (K, 2) of at least `length` metres: a random walk that never turns back."""
    junctions = layout.junctions()
    neighbours: dict[int, list[int]] = {}
    for a, b in layout.streets():
        neighbours.setdefault(a, []).append(b)
        neighbours.setdefault(b, []).append(a)
    path = [int(rng.integers(len(junctions)))]
    travelled = 0.0
    while travelled < length:
        options = [n for n in neighbours[path[-1]] if len(path) < 2 or n != path[-2]]
        path.append(int(rng.choice(options)))
        travelled += layout.pitch
    return junctions[path].astype(np.float64)


def _along(route: np.ndarray, s: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Points (N, 2) at arc lengths s (N,) of the polyline and the unit direction (N, 2) of their segment."""
    segments = np.diff(route, axis=0)
    lengths = np.linalg.norm(segments, axis=1)
    ends = np.cumsum(lengths)
    index = np.clip(np.searchsorted(ends, s, side="right"), 0, len(segments) - 1)
    local = s - (ends[index] - lengths[index])
    direction = segments[index] / lengths[index, None]
    return route[index] + local[:, None] * direction, direction


def route_length(route: np.ndarray) -> float:
    return float(np.linalg.norm(np.diff(route, axis=0), axis=1).sum())


def look_at_pose(center: np.ndarray, yaw: np.ndarray, pitch: np.ndarray, roll: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """World-to-camera (R (N, 3, 3), t (N, 3)) of cameras at center (N, 3) looking along yaw (from +x
    towards +y), tilted up by pitch and rolled clockwise by roll (radians), all (N,)."""
    forward = np.stack([np.cos(pitch) * np.cos(yaw), np.cos(pitch) * np.sin(yaw), np.sin(pitch)], axis=1)
    right = np.stack([np.sin(yaw), -np.cos(yaw), np.zeros_like(yaw)], axis=1)
    down = np.cross(forward, right)
    c, s = np.cos(roll)[:, None], np.sin(roll)[:, None]
    right, down = c * right - s * down, s * right + c * down
    R = np.stack([right, down, forward], axis=1)
    t = -np.einsum("nij,nj->ni", R, center)
    return R, t


@dataclass(frozen=True)
class Motion:
    """How a camera moves: lateral offset (metres right of the centreline) and height ranges, jitter in degrees."""

    offset: tuple[float, float]
    height: tuple[float, float]
    heading_jitter_deg: float
    tilt_jitter_deg: float


CAR_LANE = Motion(offset=(1.1, 1.5), height=(1.55, 1.6), heading_jitter_deg=2.0, tilt_jitter_deg=0.5)
QUERY_CAR = Motion(offset=(-2.0, 2.0), height=(1.4, 1.7), heading_jitter_deg=12.0, tilt_jitter_deg=2.0)
WALKER = Motion(offset=(4.8, 6.0), height=(1.6, 1.8), heading_jitter_deg=20.0, tilt_jitter_deg=3.0)


def sample_poses(route: np.ndarray, s: np.ndarray, motion: Motion, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """Poses (R (N, 3, 3), t (N, 3)) at arc lengths s (N,) of `route` moving as `motion` says."""
    n = len(s)
    point, direction = _along(route, s)
    right = np.stack([direction[:, 1], -direction[:, 0]], axis=1)
    offset = rng.uniform(*motion.offset, n)
    center = np.concatenate([point + offset[:, None] * right, rng.uniform(*motion.height, (n, 1))], axis=1)
    yaw = np.arctan2(direction[:, 1], direction[:, 0]) + np.radians(rng.normal(0, motion.heading_jitter_deg, n))
    pitch = np.radians(rng.normal(2.0, motion.tilt_jitter_deg, n))
    roll = np.radians(rng.normal(0, motion.tilt_jitter_deg / 2, n))
    return look_at_pose(center, yaw, pitch, roll)


def intrinsics(width: int, height: int, hfov_deg: float = 70.0) -> np.ndarray:
    """Pinhole K (3, 3) with square pixels and the principal point at the image centre."""
    f = width / (2 * np.tan(np.radians(hfov_deg) / 2))
    return np.array([[f, 0, width / 2], [0, f, height / 2], [0, 0, 1.0]])
