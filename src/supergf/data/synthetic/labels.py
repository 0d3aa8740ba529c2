"""FoV-overlap soft labels (SuperGF trains on them, after Leyva-Vallina et al.'s GCL): the
fraction of a query's surface pixels whose 3D point a database image sees, by depth
reprojection with an occlusion test. Stored sparse (overlap > 0) in one .npz."""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from supergf.errors import SupergfError


class LabelError(SupergfError):
    pass


def subsample_depth(depth: np.ndarray, K: np.ndarray, factor: int) -> tuple[np.ndarray, np.ndarray]:
    """Every `factor`-th pixel of a z-depth map (H, W) and the intrinsics (3, 3) of that grid.

    Pixel centres sit at integers, so original pixel (factor * i, factor * j) is pixel (i, j) of the
    subsampled map and K scales exactly: u' = u / factor.
    """
    scale = np.diag([1.0 / factor, 1.0 / factor, 1.0])
    return np.ascontiguousarray(depth[::factor, ::factor]), scale @ K


def fov_overlap(
    query_depth: torch.Tensor,
    query_K: torch.Tensor,
    query_R: torch.Tensor,
    query_t: torch.Tensor,
    db_depth: torch.Tensor,
    db_K: torch.Tensor,
    db_R: torch.Tensor,
    db_t: torch.Tensor,
    *,
    relative_tolerance: float = 0.03,
    absolute_tolerance: float = 0.05,
) -> torch.Tensor:
    """Overlap (B,) in [0, 1] of one query with B database images.

    query_depth: (H, W) z-depth, 0 where there is no surface (sky); query_K (3, 3); query_R (3, 3)
    and query_t (3,) world-to-camera. db_depth: (B, H', W'); db_K (B, 3, 3); db_R (B, 3, 3); db_t (B, 3).
    A query pixel counts as seen when it projects inside a database image, in front of it, onto
    the nearest database pixel whose depth agrees within relative_tolerance * z + absolute_tolerance
    (else something occludes it). The denominator is the query's surface pixels.
    """
    h, w = query_depth.shape
    v, u = torch.meshgrid(torch.arange(h, dtype=torch.float32), torch.arange(w, dtype=torch.float32), indexing="ij")
    z = query_depth.float().reshape(-1)
    surface = z > 0
    if db_depth.shape[0] == 0 or not bool(surface.any()):
        return torch.zeros(db_depth.shape[0], dtype=torch.float32)
    # Float64 only for the 3x3 algebra; float32 keeps town-sized coordinates to 0.1 mm.
    rays = torch.stack([u.reshape(-1), v.reshape(-1), torch.ones_like(z)], dim=1)[surface] @ torch.linalg.inv(query_K.double()).T.float()
    world = (rays * z[surface, None] - query_t.float()) @ query_R.float()  # R^T (x - t) as row vectors
    # Project straight to pixels: P = K [R | t] of each database image, (B, 3, 4).
    projection = torch.cat([db_K.double() @ db_R.double(), (db_K.double() @ db_t.double()[..., None])], dim=2).float()
    homogeneous = torch.cat([world, torch.ones_like(world[:, :1])], dim=1)
    pixels = torch.matmul(homogeneous, projection.transpose(1, 2))  # (B, P, 3): (z u, z v, z)
    depth_in_db = pixels[..., 2]
    col = (pixels[..., 0] / depth_in_db.clamp(min=1e-6)).round().long()
    row = (pixels[..., 1] / depth_in_db.clamp(min=1e-6)).round().long()
    height, width = db_depth.shape[1:]
    inside = (depth_in_db > 1e-6) & (col >= 0) & (col < width) & (row >= 0) & (row < height)
    flat = row.clamp(0, height - 1) * width + col.clamp(0, width - 1)
    seen_depth = torch.gather(db_depth.float().reshape(len(db_depth), -1), 1, flat)
    agrees = (seen_depth - depth_in_db).abs() < relative_tolerance * depth_in_db + absolute_tolerance
    visible = inside & agrees & (seen_depth > 0)
    return visible.sum(dim=1).float() / surface.sum()


@dataclass
class Overlaps:
    """Sparse FoV overlaps: overlap[k] between query query_index[k] and database image db_index[k]."""

    query_names: list[str]
    db_names: list[str]
    query_index: np.ndarray  # (M,) int32
    db_index: np.ndarray  # (M,) int32
    overlap: np.ndarray  # (M,) float32, all > 0

    def matrix(self) -> np.ndarray:
        """Dense (Q, D) float32 overlaps, 0 where not stored."""
        dense = np.zeros((len(self.query_names), len(self.db_names)), np.float32)
        dense[self.query_index, self.db_index] = self.overlap
        return dense


def write_overlaps(path: str | os.PathLike, overlaps: Overlaps) -> Path:
    path = Path(path)
    tmp = path.with_name(path.name + ".tmp.npz")
    np.savez_compressed(
        tmp,
        query_names=np.array(overlaps.query_names),
        db_names=np.array(overlaps.db_names),
        query_index=overlaps.query_index.astype(np.int32),
        db_index=overlaps.db_index.astype(np.int32),
        overlap=overlaps.overlap.astype(np.float32),
    )
    os.replace(tmp, path)
    return path


def read_overlaps(path: str | os.PathLike) -> Overlaps:
    """The labels written by write_overlaps (e.g. DIR/overlaps.npz of `supergf synth`)."""
    path = Path(path)
    if not path.is_file():
        raise LabelError(f"{path}: no such overlap file; render it with `supergf synth --out {path.parent}`")
    with np.load(path, allow_pickle=False) as data:
        missing = {"query_names", "db_names", "query_index", "db_index", "overlap"} - set(data.files)
        if missing:
            raise LabelError(f"{path}: not an overlap file (missing {sorted(missing)}); re-render it with `supergf synth`")
        return Overlaps(
            query_names=[str(n) for n in data["query_names"]],
            db_names=[str(n) for n in data["db_names"]],
            query_index=data["query_index"],
            db_index=data["db_index"],
            overlap=data["overlap"],
        )


def transfer_points(
    points: np.ndarray,
    depth0: np.ndarray,
    K0: np.ndarray,
    pose0: tuple[np.ndarray, np.ndarray],
    depth1: np.ndarray,
    K1: np.ndarray,
    pose1: tuple[np.ndarray, np.ndarray],
    *,
    relative_tolerance: float = 0.03,
    absolute_tolerance: float = 0.05,
) -> tuple[np.ndarray, np.ndarray]:
    """Where pixels of image 0 land in image 1: the ground truth of a correspondence.

    points: (N, 2) pixels of image 0 (centres at integers); depth0, depth1: z-depth maps (0 = sky);
    poses (R, t) world-to-camera. Returns the pixels (N, 2) in image 1 and a (N,) bool mask of the
    points that have a surface, land inside image 1 and are not occluded there (depth agreement as
    in fov_overlap). The depth of each point is read at its nearest pixel.
    """
    points = np.asarray(points, dtype=np.float64).reshape(-1, 2)
    h0, w0 = depth0.shape
    col = np.clip(np.round(points[:, 0]).astype(int), 0, w0 - 1)
    row = np.clip(np.round(points[:, 1]).astype(int), 0, h0 - 1)
    z0 = depth0[row, col].astype(np.float64)
    rays = np.concatenate([points, np.ones((len(points), 1))], axis=1) @ np.linalg.inv(K0).T
    world = (rays * z0[:, None] - pose0[1]) @ pose0[0]
    cam1 = world @ pose1[0].T + pose1[1]
    z1 = cam1[:, 2]
    pixels = (cam1 @ K1.T)[:, :2] / np.maximum(z1, 1e-9)[:, None]
    h1, w1 = depth1.shape
    c1, r1 = np.round(pixels[:, 0]).astype(int), np.round(pixels[:, 1]).astype(int)
    inside = (z0 > 0) & (z1 > 1e-6) & (c1 >= 0) & (c1 < w1) & (r1 >= 0) & (r1 < h1)
    seen = depth1[np.clip(r1, 0, h1 - 1), np.clip(c1, 0, w1 - 1)]
    visible = inside & (seen > 0) & (np.abs(seen - z1) < relative_tolerance * z1 + absolute_tolerance)
    return pixels, visible


def correct_matches(
    points0: np.ndarray,
    points1: np.ndarray,
    depth0: np.ndarray,
    K0: np.ndarray,
    pose0: tuple[np.ndarray, np.ndarray],
    depth1: np.ndarray,
    K1: np.ndarray,
    pose1: tuple[np.ndarray, np.ndarray],
    threshold_px: float = 3.0,
) -> np.ndarray:
    """(N,) bool: which matches points0[i] <-> points1[i] (both (N, 2) pixels) are right, i.e. the
    ground truth (transfer_points) puts points0[i] visible and within threshold_px of points1[i]."""
    landed, visible = transfer_points(points0, depth0, K0, pose0, depth1, K1, pose1)
    return visible & (np.linalg.norm(landed - np.asarray(points1, dtype=np.float64).reshape(-1, 2), axis=1) < threshold_px)
