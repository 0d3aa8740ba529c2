"""Pose evaluation: recall at (position, rotation) thresholds and median errors.

Failed or missing queries count as misses at every threshold and are left out of the medians (the
number of evaluated queries is reported next to them).
"""

from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np

from supergf.data.readers.strecha import read_strecha_camera
from supergf.geometry import pose_error
from supergf.io.text import Camera, read_poses

DEFAULT_THRESHOLDS = ((0.25, 2.0), (0.5, 5.0), (5.0, 10.0))

Poses = dict[str, tuple[np.ndarray, np.ndarray]]


def evaluate_poses(
    poses: Poses, ground_truth: Poses, thresholds: tuple[tuple[float, float], ...] = DEFAULT_THRESHOLDS
) -> dict:
    """Recall of the ground-truth queries at each (metres, degrees) threshold, and median errors.

    poses, ground_truth: {name: (R, t)} world-to-camera. Returns a JSON-ready dict with
    `recall` {"0.25m,2deg": fraction}, `median_position_error`, `median_rotation_error_deg` (NaN
    when nothing was localized), `num_queries`, `num_localized` and per-query `errors`.
    """
    if not ground_truth:
        raise ValueError("evaluate_poses: the ground truth has no queries")
    errors = {name: pose_error(*poses[name], *gt) for name, gt in ground_truth.items() if name in poses}
    table = np.array(list(errors.values()), dtype=np.float64).reshape(-1, 2)
    recall = {
        f"{dist:g}m,{angle:g}deg": float(np.sum((table[:, 0] <= dist) & (table[:, 1] <= angle)) / len(ground_truth))
        for dist, angle in thresholds
    }
    return {
        "recall": recall,
        "median_position_error": float(np.median(table[:, 0])) if len(table) else float("nan"),
        "median_rotation_error_deg": float(np.median(table[:, 1])) if len(table) else float("nan"),
        "num_queries": len(ground_truth),
        "num_localized": len(errors),
        "errors": {name: {"position": e[0], "rotation_deg": e[1]} for name, e in errors.items()},
    }


def evaluate_pose_files(
    poses_path: str | os.PathLike,
    gt_path: str | os.PathLike,
    *,
    thresholds: tuple[tuple[float, float], ...] = DEFAULT_THRESHOLDS,
    out_path: str | os.PathLike | None = None,
) -> dict:
    """`evaluate_poses` on two poses files; the result is also written as JSON to out_path if given."""
    result = evaluate_poses(read_poses(poses_path), read_poses(gt_path), thresholds)
    if out_path is not None:
        Path(out_path).write_text(json.dumps(result, indent=2) + "\n")
    return result


def format_table(result: dict) -> str:
    """The recall and the medians as a plain-text table."""
    lines = [f"{'threshold':>16}  recall", *(f"{key:>16}  {value:6.1%}" for key, value in result["recall"].items())]
    lines.append(
        f"localized {result['num_localized']}/{result['num_queries']}; median error "
        f"{result['median_position_error']:.3f} (map units), {result['median_rotation_error_deg']:.2f} deg"
    )
    return "\n".join(lines)


def read_strecha_cameras(camera_dir: str | os.PathLike, names: list[str], max_side: int | None = None) -> tuple[dict[str, Camera], Poses]:
    """Cameras (COLMAP's pixel convention) and world-to-camera poses of the Strecha `.camera` files
    `<name>.camera` (`data.readers.strecha.read_strecha_camera`); max_side: the cameras of images
    downscaled to that longer side."""
    cameras, poses = {}, {}
    for name in names:
        cameras[name], R, t = read_strecha_camera(Path(camera_dir) / f"{name}.camera", max_side)
        poses[name] = (R, t)
    return cameras, poses
