"""A generated scene with exact ground truth for the mapping and localization tests: 3D points seen
by cameras on an arc, written as the hloc features, pairs and matches files the stages read."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from supergf.geometry import project
from supergf.io.h5 import H5Writer
from supergf.io.text import Camera, write_cameras, write_pairs, write_poses
from supergf.matching.match import names_to_pair

CAMERA = Camera("PINHOLE", 640, 480, np.array([500.0, 500.0, 320.0, 240.0]))


def look_at(centre: np.ndarray, target: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """World-to-camera (R, t) of a camera at `centre` looking at `target`, y roughly down."""
    z = (target - centre) / np.linalg.norm(target - centre)
    x = np.cross([0.0, 1.0, 0.0], z)
    x /= np.linalg.norm(x)
    R = np.stack([x, np.cross(z, x), z])
    return R, -R @ centre


@dataclass
class Scene:
    points: np.ndarray  # (P, 3)
    poses: dict[str, tuple[np.ndarray, np.ndarray]]
    keypoints: dict[str, np.ndarray]  # keypoint i of every image observes points[i]

    def write(
        self,
        root: Path,
        *,
        db: list[str],
        queries: list[str],
        outlier_fraction: float = 0.0,
        rng: np.random.Generator,
    ) -> dict[str, Path]:
        """The files of a mapping + localization run: cameras, poses, features, pairs, matches."""
        root.mkdir(parents=True, exist_ok=True)
        paths = {key: root / name for key, name in FILES.items()}
        write_cameras(paths["cameras"], {n: CAMERA for n in db})
        write_cameras(paths["queries"], {n: CAMERA for n in queries})
        write_poses(paths["db_poses"], {n: self.poses[n] for n in db})
        write_poses(paths["gt"], {n: self.poses[n] for n in queries})
        db_pairs = [(a, b) for i, a in enumerate(db) for b in db[i + 1 :]]
        query_pairs = [(q, d) for q in queries for d in db]
        write_pairs(paths["db_pairs"], db_pairs)
        write_pairs(paths["query_pairs"], query_pairs)
        with H5Writer(paths["features"]) as writer:
            for name, keypoints in self.keypoints.items():
                writer.add(name, features_entry(keypoints))
        with H5Writer(paths["matches"]) as writer:
            for a, b in db_pairs + query_pairs:
                writer.add(names_to_pair(a, b), self.matches_entry(outlier_fraction, rng))
        return paths

    def matches_entry(self, outlier_fraction: float, rng: np.random.Generator) -> dict[str, np.ndarray]:
        """Identity matches (keypoint i <-> i) with a fraction of them sent to random keypoints."""
        n = len(self.points)
        matches0 = np.arange(n)
        wrong = rng.random(n) < outlier_fraction
        matches0[wrong] = rng.integers(0, n, wrong.sum())
        return {"matches0": matches0, "matching_scores0": np.ones(n, dtype=np.float32)}


FILES = {
    "cameras": "cameras.txt",
    "queries": "queries.txt",
    "db_poses": "db_poses.txt",
    "gt": "gt.txt",
    "db_pairs": "pairs-db.txt",
    "query_pairs": "pairs-query.txt",
    "features": "features.h5",
    "matches": "matches.h5",
}


def features_entry(keypoints: np.ndarray, noise_sigma: float | None = 2.0) -> dict[str, np.ndarray]:
    """A features group as `supergf extract` writes it, of an image with `noise_sigma` grey levels
    of noise (a day photograph's); None: without it, as hloc writes it."""
    n = len(keypoints)
    entry = {
        "keypoints": keypoints.astype(np.float32),
        "descriptors": np.zeros((8, n), dtype=np.float32),
        "scores": np.ones(n, dtype=np.float32),
        "image_size": np.array([CAMERA.width, CAMERA.height]),
    }
    if noise_sigma is not None:
        entry["noise_sigma"] = np.float32(noise_sigma)
    return entry


def make_scene(rng: np.random.Generator, *, num_images: int = 6, num_points: int = 400, noise_px: float = 0.3) -> Scene:
    """Points in a 4 m box 10 m in front of cameras spread over 6 m; every point is seen by every image."""
    points = rng.uniform([-2.0, -1.5, 8.0], [2.0, 1.5, 12.0], (num_points, 3))
    target = np.array([0.0, 0.0, 10.0])
    poses, keypoints = {}, {}
    for i, x in enumerate(np.linspace(-3.0, 3.0, num_images)):
        name = f"img{i:02d}.jpg"
        poses[name] = look_at(np.array([x, 0.2 * (i % 2), 0.0]), target)
        uv, _ = project(CAMERA.K(), *poses[name], points)
        keypoints[name] = uv - 0.5 + rng.normal(0.0, noise_px, uv.shape)  # COLMAP K -> hloc pixels
    return Scene(points=points, poses=poses, keypoints=keypoints)
