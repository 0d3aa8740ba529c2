"""Frontend speed and memory at 640x480 on this machine: ms per image and peak RSS growth.

    .venv/bin/python benchmarks/frontends.py [--runs 10] [--warmup 2] [--threads N] [--dense]

Each frontend runs in its own subprocess. Time: median (and min) wall time of `extract([image])`
over --runs calls after --warmup calls, and the median CPU time of the process per call (all
threads; less distorted than wall time on a shared machine). A frontend with a bf16 path (XFeat,
`extract.precision`) runs in fp32 and in bf16 in the same subprocess, the calls interleaved, so
their ratio holds on a busy machine. Memory: the growth of the process's peak resident set
(getrusage ru_maxrss) from after the imports to after the runs: the model, its weights and its
largest pass (torch's allocations included, which tracemalloc cannot see); for a frontend run in
both precisions, the two models together.
SuperPoint runs with random weights (same network and cost; its weight files are not shipped).
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

FRONTENDS = ["sift", "dsift", "xfeat", "aliked", "superpoint"]
WIDTH, HEIGHT = 640, 480
SHARED = Path(os.environ.get("SUPERGF_SHARED_DIR", Path(__file__).resolve().parents[2] / "shared"))
PHOTO = SHARED / "data" / "strecha_fountain-P11" / "images" / "0005.jpg"


def benchmark_image() -> tuple[np.ndarray, str]:
    """A 640x480 RGB photo (Strecha fountain 0005, resized), else blurred noise when ../shared is missing."""
    import cv2

    if PHOTO.is_file():
        from supergf.io.images import read_image

        return cv2.resize(read_image(PHOTO), (WIDTH, HEIGHT), interpolation=cv2.INTER_AREA), "Strecha fountain 0005"
    noise = (np.random.default_rng(0).random((HEIGHT, WIDTH, 3)) * 255).astype(np.uint8)
    return cv2.GaussianBlur(noise, (0, 0), 2.0), "blurred noise (../shared missing)"


def build(name: str, precision: str):
    """The frontend `name` in `precision`, and a note on its weights."""
    from supergf.features import get_frontend

    if name != "superpoint":
        options = {"precision": precision} if precision != "fp32" else {}
        return get_frontend(name, **options), "pretrained" if name in ("xfeat", "aliked") else "-"
    import torch

    from supergf.features.superpoint import SuperPointNet

    path = Path(tempfile.mkdtemp()) / "superpoint_random.pth"
    torch.manual_seed(0)
    torch.save(SuperPointNet(batch_norm=True).state_dict(), path)
    return get_frontend(name, weights=path), "RANDOM weights"


def measure(name: str, image_file: Path, runs: int, warmup: int, threads: int | None, dense: bool) -> list[dict]:
    """Runs in the worker subprocess: time and memory of one frontend, in each of its precisions, on
    the image saved in `image_file`."""
    import torch

    from supergf.features import frontend_class

    if threads:
        torch.set_num_threads(threads)
    # the parent decoded the photo: its full-size decode would otherwise set the peak to beat
    image = np.load(image_file)
    baseline_kib = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    built = {precision: build(name, precision) for precision in frontend_class(name).precisions}
    dense = dense and next(iter(built.values()))[0].dense_dim > 0
    for frontend, _ in built.values():
        for _ in range(warmup):
            frontend.extract([image], dense=dense)
    times_ms = {precision: [] for precision in built}
    cpu_ms = {precision: [] for precision in built}
    features = {}
    for _ in range(runs):
        for precision, (frontend, _) in built.items():
            start, cpu_start = time.perf_counter(), time.process_time()
            features[precision] = frontend.extract([image], dense=dense)[0]
            times_ms[precision].append((time.perf_counter() - start) * 1e3)
            cpu_ms[precision].append((time.process_time() - cpu_start) * 1e3)
    peak_kib = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    return [{
        "frontend": name if len(built) == 1 else f"{name} {precision}",
        "weights": weights,
        "median_ms": statistics.median(times_ms[precision]),
        "min_ms": min(times_ms[precision]),
        "cpu_ms": statistics.median(cpu_ms[precision]),
        "keypoints": features[precision].num_keypoints,
        "dense": "x".join(map(str, features[precision].dense.shape)) if features[precision].dense is not None else "-",
        "peak_rss_mib": (peak_kib - baseline_kib) / 1024,
        "torch_threads": torch.get_num_threads(),
    } for precision, (_, weights) in built.items()]


def run_worker(name: str, image_file: Path, args: argparse.Namespace) -> list[dict]:
    command = [sys.executable, __file__, "--worker", name, "--image-file", str(image_file)]
    command += ["--runs", str(args.runs), "--warmup", str(args.warmup)]
    command += ["--threads", str(args.threads)] if args.threads else []
    command += ["--dense"] if args.dense else []
    env = dict(os.environ)
    if (SHARED / "weights").is_dir():
        env.setdefault("SUPERGF_WEIGHTS_DIR", str(SHARED / "weights"))
    done = subprocess.run(command, capture_output=True, text=True, env=env)
    if done.returncode != 0:
        reason = (done.stderr.strip().splitlines() or ["no output"])[-1]
        return [{"frontend": name, "error": reason}]
    return json.loads(done.stdout.strip().splitlines()[-1])


def print_table(rows: list[dict], source: str, args: argparse.Namespace) -> None:
    ok = [r for r in rows if "error" not in r]
    print(f"image: {source}, {WIDTH}x{HEIGHT}; ", end="")
    if ok:
        print(f"torch threads: {ok[0]['torch_threads']}; ", end="")
    print(f"CPUs: {os.cpu_count()}; {args.runs} runs after {args.warmup} warm-up; dense={args.dense}")
    header = (
        f"{'frontend':<12} {'weights':<15} {'median ms':>10} {'min ms':>8} {'CPU ms':>8} {'keypoints':>9} "
        f"{'dense':>11} {'peak RSS +MiB':>14}"
    )
    print(header)
    print("-" * len(header))
    for r in rows:
        if "error" in r:
            print(f"{r['frontend']:<12} FAILED: {r['error']}")
            continue
        print(
            f"{r['frontend']:<12} {r['weights']:<15} {r['median_ms']:>10.1f} {r['min_ms']:>8.1f} {r['cpu_ms']:>8.1f} "
            f"{r['keypoints']:>9} {r['dense']:>11} {r['peak_rss_mib']:>14.0f}"
        )


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--runs", type=int, default=10)
    parser.add_argument("--warmup", type=int, default=2)
    parser.add_argument("--threads", type=int, default=None, help="torch threads (default: torch's choice)")
    parser.add_argument("--dense", action="store_true", help="also compute the dense map")
    parser.add_argument("--only", nargs="+", choices=FRONTENDS, default=FRONTENDS)
    parser.add_argument("--worker", choices=FRONTENDS, help=argparse.SUPPRESS)
    parser.add_argument("--image-file", type=Path, help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.worker:
        print(json.dumps(measure(args.worker, args.image_file, args.runs, args.warmup, args.threads, args.dense)))
        return 0
    image, source = benchmark_image()
    with tempfile.TemporaryDirectory() as folder:
        image_file = Path(folder) / "image.npy"
        np.save(image_file, image)
        rows = [row for name in args.only for row in run_worker(name, image_file, args)]
    print_table(rows, source, args)
    return 1 if any("error" in r for r in rows) else 0


if __name__ == "__main__":
    sys.exit(main())
