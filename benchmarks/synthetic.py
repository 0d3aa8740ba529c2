"""Synthetic town: rendering speed and the appearance ladder; prints two tables.

Speed, per image size, on the town-small scene: `render` is the GL draw plus read-back of colour
and depth; `image` adds the sensor model (noise, blur), the JPEG and the compressed depth file,
i.e. what `supergf synth` does per image (it overlaps the writes on 2 threads; this is sequential).
Targets: at least 10 images/s at 320x240 and 3 images/s at 640x480.

Ladder: correct matches (mutual NN, 3 px under the depth ground truth) between neighbouring
database views 2.5 m apart, the first by day and the second under each condition, at 640x480.

Run: .venv/bin/python benchmarks/synthetic.py [--textures ../shared/textures] [--frames 60] [--frontends sift xfeat]
"""

from __future__ import annotations

import argparse
import io
import time
from pathlib import Path

import cv2
import numpy as np

from supergf.data.synthetic import PRESETS, correct_matches
from supergf.data.synthetic.conditions import CONDITIONS
from supergf.data.synthetic.renderer import TownRenderer
from supergf.data.synthetic.scene import TownLayout, build_town, parked_cars
from supergf.data.synthetic.textures import load_textures
from supergf.data.synthetic.town import plan_shots
from supergf.data.synthetic.trajectories import intrinsics
from supergf.features import get_frontend
from supergf.matching.nn import nn_match

SIZES = ((320, 240), (640, 480))
LADDER = ("day", "overcast", "autumn", "winter", "dusk", "night")


def build_scene(preset: str, textures: Path | None, seed: int):
    spec = PRESETS[preset]
    library = load_textures(textures, np.random.default_rng([seed, 1]))
    counts = {c: len(v) for c, v in library.items()}
    layout = TownLayout(*spec.blocks)
    town = build_town(layout, counts, np.random.default_rng([seed, 2]))
    database, _ = plan_shots(spec, layout, np.random.default_rng([seed, 3]))
    return town, library, counts, database


def encode(image: np.ndarray, depth: np.ndarray) -> None:
    """What render_town writes per image, into memory (no disk timing)."""
    ok, _ = cv2.imencode(".jpg", image[..., ::-1], [cv2.IMWRITE_JPEG_QUALITY, 92])
    assert ok
    np.savez_compressed(io.BytesIO(), depth=depth)


def speed(scene, size: tuple[int, int], frames: int, condition: str) -> tuple[float, float]:
    """(render-only, whole-image) images per second."""
    town, library, counts, database = scene
    rng = np.random.default_rng(0)
    renderer = TownRenderer(town, library, *size)
    K = intrinsics(*size)
    try:
        renderer.set_dynamic(parked_cars(town, rng, occupancy=0.5, texture_counts=counts))
        shots = [database[i % len(database)] for i in range(frames)]
        renderer.radiance(shots[0].R, shots[0].t, K, CONDITIONS[condition])  # warm-up: shader compile, texture upload
        start = time.perf_counter()
        for shot in shots:
            renderer.radiance(shot.R, shot.t, K, CONDITIONS[condition])
        render_rate = frames / (time.perf_counter() - start)
        start = time.perf_counter()
        for shot in shots:
            encode(*renderer.render(shot.R, shot.t, K, CONDITIONS[condition], rng))
        image_rate = frames / (time.perf_counter() - start)
    finally:
        renderer.release()
    return render_rate, image_rate


def ladder(scene, frontend_name: str, pairs: int) -> dict[str, list[int]]:
    town, library, counts, database = scene
    frontend = get_frontend(frontend_name)
    size = (640, 480)
    K = intrinsics(*size)
    rng = np.random.default_rng(5)
    renderer = TownRenderer(town, library, *size)
    results: dict[str, list[int]] = {c: [] for c in LADDER}
    try:
        renderer.set_dynamic(parked_cars(town, rng, occupancy=0.5, texture_counts=counts))
        for i in np.linspace(0, len(database) - 2, pairs).astype(int):
            a, b = database[i], database[i + 1]
            image0, depth0 = renderer.render(a.R, a.t, K, CONDITIONS["day"], rng)
            f0 = frontend.extract([image0], max_keypoints=2048)[0]
            for condition in LADDER:
                image1, depth1 = renderer.render(b.R, b.t, K, CONDITIONS[condition], rng)
                f1 = frontend.extract([image1], max_keypoints=2048)[0]
                matches, _ = nn_match(f0.descriptors, f1.descriptors, mutual=True)
                valid = (matches >= 0).numpy()
                p0, p1 = f0.keypoints.numpy()[valid], f1.keypoints.numpy()[matches.numpy()[valid]]
                ok = correct_matches(p0, p1, depth0, K, (a.R, a.t), depth1, K, (b.R, b.t))
                results[condition].append(int(ok.sum()))
    finally:
        renderer.release()
    return results


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--textures", type=Path, help="photo texture folder (index.csv); default procedural")
    parser.add_argument("--frames", type=int, default=60)
    parser.add_argument("--pairs", type=int, default=8, help="view pairs of the ladder")
    parser.add_argument("--frontends", nargs="*", default=["sift"], help="frontends of the ladder (none: skip it)")
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()
    scene = build_scene("town-small", args.textures, args.seed)
    print(f"textures: {args.textures or 'procedural'}; town-small scene, {args.frames} frames per row")
    print(f"{'size':>9} {'condition':>9} {'render img/s':>13} {'image img/s':>12} {'target':>7}")
    for size in SIZES:
        target = 10 if size[0] <= 320 else 3
        for condition in ("day", "night"):
            render_rate, image_rate = speed(scene, size, args.frames, condition)
            print(f"{size[0]:>4}x{size[1]:<4} {condition:>9} {render_rate:>13.1f} {image_rate:>12.1f} {target:>7}")
    for name in args.frontends:
        results = ladder(scene, name, args.pairs)
        print(f"\nladder ({name}, 640x480, {args.pairs} pairs 2.5 m apart, day -> condition): correct matches")
        print(f"{'condition':>9} {'median':>7} {'min':>5} {'max':>5}")
        for condition, counts in results.items():
            print(f"{condition:>9} {np.median(counts):>7.0f} {min(counts):>5} {max(counts):>5}")


if __name__ == "__main__":
    main()
