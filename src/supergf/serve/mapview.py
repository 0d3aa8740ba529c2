"""What the service says about its map: counts, bounds and settings (`GET /map`), and a top-down
plan of the points and database cameras for the web page."""

from __future__ import annotations

import numpy as np

from supergf.geometry import camera_center

PLAN_POINTS = 4000  # the most map points the plan carries (an even subsample)


def map_summary(localizer, run_name: str) -> dict:
    """The map of `localizer` (a `supergf.Localizer`): image and point counts, the bounds of its
    points and camera centres, the run's settings and a top-down plan."""
    model = localizer.model
    centres = np.array([camera_center(R, t) for R, t in model.poses.values()]).reshape(-1, 3)
    up = plan_up(model.poses)
    return {
        "run": run_name,
        "num_images": len(model.poses),
        "num_points": int(len(model.points3D)),
        "bounds": {"points": _bounds(model.points3D), "cameras": _bounds(centres)},
        "settings": localizer.config.to_dict(),
        "plan": plan(model.points3D, model.poses, up),
    }


def plan_up(poses: dict[str, tuple[np.ndarray, np.ndarray]]) -> np.ndarray:
    """The world's up direction as the database cameras see it: the mean of their image-up axes
    (minus COLMAP's camera y, which points down in the image)."""
    up = -np.mean([R[1] for R, _ in poses.values()], axis=0)
    norm = np.linalg.norm(up)
    return up / norm if norm > 1e-9 else np.array([0.0, 0.0, 1.0])


def plan_axes(up: np.ndarray) -> np.ndarray:
    """Two unit axes spanning the ground plane perpendicular to `up`, as rows (2, 3)."""
    helper = np.eye(3)[int(np.argmin(np.abs(up)))]
    east = np.cross(helper, up)
    east /= np.linalg.norm(east)
    return np.stack([east, np.cross(up, east)])


def plan(points: np.ndarray, poses: dict[str, tuple[np.ndarray, np.ndarray]], up: np.ndarray) -> dict:
    """The plan's axes, an even subsample of the points and each database camera's centre and
    viewing direction, in plan coordinates."""
    axes = plan_axes(up)
    flat = _central(points @ axes.T)
    step = max(1, int(np.ceil(len(flat) / PLAN_POINTS)))
    cameras = [{"name": name, "xy": _round(axes @ camera_center(R, t)), "dir": _round(axes @ R[2])}
               for name, (R, t) in poses.items()]
    return {"axes": _round(axes), "points": _round(flat[::step]), "cameras": cameras}


def _central(xy: np.ndarray, keep: float = 96.0) -> np.ndarray:
    """The plan points inside the box of the central `keep` percent of each coordinate (far stray
    triangulations would shrink the rest to a dot)."""
    if not len(xy):
        return xy
    low, high = np.percentile(xy, [(100 - keep) / 2, (100 + keep) / 2], axis=0)
    return xy[np.all((xy >= low) & (xy <= high), axis=1)]


def _bounds(xyz: np.ndarray) -> dict:
    if not len(xyz):
        return {"min": None, "max": None}
    return {"min": _round(xyz.min(axis=0)), "max": _round(xyz.max(axis=0))}


def _round(array: np.ndarray) -> list:
    return np.round(np.asarray(array, dtype=np.float64), 3).tolist()
