"""Pose evaluation: recall at (position, rotation) thresholds and median errors.

Failed or missing queries count as misses at every threshold and are left out of the medians (the
number of evaluated queries is reported next to them).
"""

from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np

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
    """Cameras and world-to-camera poses of Strecha-format `.camera` files (`<name>.camera`).

    Each file holds K (3 lines), distortion (1 line, zero), R camera-to-world (3 lines), the centre C
    and `W H`, so the pose is (R^T, -R^T C). R is printed to 6 digits, so it is projected onto the
    nearest rotation (otherwise its non-orthogonality reads as ~0.05 degree of rotation error). K puts pixel centres at integers; COLMAP's principal
    point is half a pixel further. max_side: the cameras of images downscaled to that longer side.
    """
    cameras, poses = {}, {}
    for name in names:
        path = Path(camera_dir) / f"{name}.camera"
        values = np.array(path.read_text().split(), dtype=np.float64)
        if values.size != 26:
            raise ValueError(f"{path}: a Strecha .camera file has 26 numbers, found {values.size}")
        K, R, C, (w, h) = values[:9].reshape(3, 3), values[12:21].reshape(3, 3), values[21:24], values[24:26]
        scale = 1.0 if not max_side or max(w, h) <= max_side else max_side / max(w, h)
        size = (max(1, round(w * scale)), max(1, round(h * scale)))
        sx, sy = size[0] / w, size[1] / h
        params = np.array([K[0, 0] * sx, K[1, 1] * sy, (K[0, 2] + 0.5) * sx, (K[1, 2] + 0.5) * sy])
        cameras[name] = Camera("PINHOLE", size[0], size[1], params)
        R = _nearest_rotation(R)
        poses[name] = (R.T, -R.T @ C)
    return cameras, poses


def _nearest_rotation(M: np.ndarray) -> np.ndarray:
    """The rotation closest to M in the Frobenius norm (SVD projection)."""
    U, _, Vt = np.linalg.svd(M)
    return U @ np.diag([1.0, 1.0, np.linalg.det(U @ Vt)]) @ Vt
