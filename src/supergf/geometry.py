"""Small, vectorised multi-view geometry shared by all stages (numpy, float64).

Poses are world-to-camera (R, t): x_cam = R @ X + t, as in COLMAP and hloc.
Quaternions are (w, x, y, z).
"""

from __future__ import annotations

import numpy as np


def qvec_to_rotmat(q: np.ndarray) -> np.ndarray:
    w, x, y, z = np.asarray(q, dtype=np.float64) / np.linalg.norm(q)
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
            [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
            [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
        ]
    )


def rotmat_to_qvec(R: np.ndarray) -> np.ndarray:
    """Unit quaternion (w >= 0) of a rotation matrix (Shepperd's method via the symmetric K matrix)."""
    R = np.asarray(R, dtype=np.float64)
    K = np.array(
        [
            [R[0, 0] - R[1, 1] - R[2, 2], R[1, 0] + R[0, 1], R[2, 0] + R[0, 2], R[2, 1] - R[1, 2]],
            [R[1, 0] + R[0, 1], R[1, 1] - R[0, 0] - R[2, 2], R[2, 1] + R[1, 2], R[0, 2] - R[2, 0]],
            [R[2, 0] + R[0, 2], R[2, 1] + R[1, 2], R[2, 2] - R[0, 0] - R[1, 1], R[1, 0] - R[0, 1]],
            [R[2, 1] - R[1, 2], R[0, 2] - R[2, 0], R[1, 0] - R[0, 1], R[0, 0] + R[1, 1] + R[2, 2]],
        ]
    ) / 3.0
    eigvals, eigvecs = np.linalg.eigh(K)
    x, y, z, w = eigvecs[:, np.argmax(eigvals)]
    q = np.array([w, x, y, z])
    return q if w >= 0 else -q


def camera_center(R: np.ndarray, t: np.ndarray) -> np.ndarray:
    return -np.asarray(R).T @ np.asarray(t)


def relative_pose(R1, t1, R2, t2) -> tuple[np.ndarray, np.ndarray]:
    """(R, t) taking camera-1 coordinates to camera-2 coordinates."""
    R = R2 @ R1.T
    return R, t2 - R @ t1


def skew(v: np.ndarray) -> np.ndarray:
    return np.array([[0, -v[2], v[1]], [v[2], 0, -v[0]], [-v[1], v[0], 0]], dtype=np.float64)


def fundamental_from_poses(K1, R1, t1, K2, R2, t2) -> np.ndarray:
    """F with x2^T F x1 = 0 for pixel coordinates (pixel centres at integers)."""
    R, t = relative_pose(R1, t1, R2, t2)
    E = skew(t) @ R
    return np.linalg.inv(K2).T @ E @ np.linalg.inv(K1)


def sampson_error(F: np.ndarray, x1: np.ndarray, x2: np.ndarray) -> np.ndarray:
    """Sampson distance in pixels of each correspondence (x1[i], x2[i]), both (N, 2)."""
    h1 = np.concatenate([x1, np.ones((len(x1), 1))], axis=1)
    h2 = np.concatenate([x2, np.ones((len(x2), 1))], axis=1)
    Fx1 = h1 @ F.T
    Ftx2 = h2 @ F
    num = np.sum(h2 * Fx1, axis=1) ** 2
    den = Fx1[:, 0] ** 2 + Fx1[:, 1] ** 2 + Ftx2[:, 0] ** 2 + Ftx2[:, 1] ** 2
    return np.sqrt(num / np.maximum(den, 1e-12))


def pose_error(R_est, t_est, R_gt, t_gt) -> tuple[float, float]:
    """(position error in world units, rotation error in degrees) of two world-to-camera poses."""
    dc = np.linalg.norm(camera_center(R_est, t_est) - camera_center(R_gt, t_gt))
    cos = (np.trace(R_est @ R_gt.T) - 1.0) / 2.0
    return float(dc), float(np.degrees(np.arccos(np.clip(cos, -1.0, 1.0))))


def project(K: np.ndarray, R: np.ndarray, t: np.ndarray, X: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Pixels (N, 2) and depths (N,) of world points X (N, 3)."""
    cam = X @ R.T + t
    depth = cam[:, 2]
    uv = cam @ K.T
    return uv[:, :2] / np.where(np.abs(depth) < 1e-12, 1e-12, depth)[:, None], depth


def umeyama(src: np.ndarray, dst: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The similarity (s, R, t) minimising sum |dst - (s R src + t)|^2 (Umeyama 1991), for stacks of
    point sets: src, dst (..., N, 3) -> s (...,), R (..., 3, 3), t (..., 3). Degenerate sets (fewer
    than 3 distinct, or collinear points) give an arbitrary rotation about their line, or NaN."""
    src, dst = np.asarray(src, dtype=np.float64), np.asarray(dst, dtype=np.float64)
    mu_src, mu_dst = src.mean(axis=-2), dst.mean(axis=-2)
    a, b = src - mu_src[..., None, :], dst - mu_dst[..., None, :]
    U, D, Vt = np.linalg.svd(np.swapaxes(b, -1, -2) @ a / src.shape[-2])
    signs = np.ones_like(D)
    signs[..., 2] = np.where(np.linalg.det(U) * np.linalg.det(Vt) < 0, -1.0, 1.0)
    R = U @ (signs[..., :, None] * Vt)
    with np.errstate(divide="ignore", invalid="ignore"):
        s = (D * signs).sum(axis=-1) / (a**2).sum(axis=(-1, -2)) * src.shape[-2]
    t = mu_dst - s[..., None] * (R @ mu_src[..., :, None])[..., 0]
    return s, R, t
