"""Load on `supergf serve`, and photo sequences with a session against per-photo retrieval.

Load: the service (`supergf serve --workers W --queue Q`, a subprocess on 127.0.0.1) over a run
of the tiny rendered town (SIFT, nn-ratio, supergf-sparse-sift; no weights from ../shared), and
1, 2, 4 and 16 concurrent clients, each posting `--per-client` day query photos in turn. For each
level: requests, answers 200 and 503, queries per second (200s over the wall time) and the 50th,
95th and 99th percentile latency of the 200s.

Sessions: the town's database images held out in order (every third along the route) are the
frames of one camera; the map is built from the others. Each frame is localized by
`Localizer.localize` with the frame's intrinsics, once by per-photo retrieval and once with the
previous accepted pose of the sequence (`near`, retrieval as fallback). Reported: ms per frame and
pose recall within (0.25 m, 2 deg) and (1 m, 5 deg) of the held-out ground truth.

Run: python benchmarks/serve.py [--work DIR] [--workers 2] [--queue 8] [--per-client 4]
"""

from __future__ import annotations

import argparse
import shutil
import statistics
import sys
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import httpx
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))
from _serving import CONFIG, free_port, start_cli, town_run, wait_healthy  # noqa: E402

from supergf.data.synthetic import render_town  # noqa: E402
from supergf.geometry import pose_error  # noqa: E402
from supergf.io.images import read_image  # noqa: E402
from supergf.io.text import read_cameras, read_poses, write_poses  # noqa: E402
from supergf.pipeline import Localizer  # noqa: E402
from supergf.pipeline.steps import run_pipeline  # noqa: E402

LEVELS = (1, 2, 4, 16)
THRESHOLDS = ((0.25, 2.0), (1.0, 5.0))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--work", type=Path, default=Path("/tmp/supergf-bench-serve"))
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--queue", type=int, default=8)
    parser.add_argument("--per-client", type=int, default=4)
    args = parser.parse_args()
    town, run = _town(args.work)
    photos = [path.read_bytes() for path in sorted((town / "images" / "query_day").glob("*.jpg"))]
    print(f"town-tiny seed 0, 320x240 photos; --workers {args.workers} --queue {args.queue}; {args.per_client} photos per client")
    print(load_table(run, photos, args.workers, args.queue, args.per_client))
    print()
    print(session_table(args.work / "held-out"))


def _town(work: Path) -> tuple[Path, Path]:
    if (work / "run" / "run.json").is_file():
        return work / "town", work / "run"
    return town_run(work)


def load_table(run: Path, photos: list[bytes], workers: int, queue: int, per_client: int) -> str:
    port = free_port()
    process = start_cli(run, port, "--workers", str(workers), "--queue", str(queue))
    base = f"http://127.0.0.1:{port}"
    try:
        wait_healthy(base, alive=lambda: process.poll() is None)
        for photo in photos:  # warm-up: each photo once
            httpx.post(f"{base}/localize", content=photo, timeout=60)
        rows = [_level(base, photos, clients, per_client) for clients in LEVELS]
    finally:
        process.terminate()
        process.wait(timeout=60)
    header = f"{'clients':>7} {'requests':>8} {'200':>5} {'503':>5} {'q/s':>6} {'p50 ms':>7} {'p95 ms':>7} {'p99 ms':>7}"
    return "\n".join([header, "-" * len(header), *rows])


def _level(base: str, photos: list[bytes], clients: int, per_client: int) -> str:
    def client(index: int) -> list[tuple[int, float]]:
        out = []
        with httpx.Client(base_url=base, timeout=60) as http:
            for k in range(per_client):
                start = time.perf_counter()
                code = http.post("/localize", content=photos[(index + k) % len(photos)]).status_code
                out.append((code, time.perf_counter() - start))
        return out

    start = time.perf_counter()
    with ThreadPoolExecutor(clients) as pool:
        answers = [a for chunk in pool.map(client, range(clients)) for a in chunk]
    wall = time.perf_counter() - start
    ok = sorted(s for code, s in answers if code == 200)
    busy = sum(code == 503 for code, _ in answers)
    p50, p95, p99 = (1000 * float(np.percentile(ok, q)) for q in (50, 95, 99)) if ok else (float("nan"),) * 3
    return f"{clients:>7} {len(answers):>8} {len(ok):>5} {busy:>5} {len(ok) / wall:>6.2f} {p50:>7.0f} {p95:>7.0f} {p99:>7.0f}"


def session_table(work: Path) -> str:
    frames, run = _held_out_run(work)
    localizer = Localizer.from_run(run)
    truth = read_poses(work / "town" / "db_poses.txt")
    cameras = read_cameras(work / "town" / "db_with_intrinsics.txt")
    images = {name: read_image(work / "town" / "images" / name) for name in frames}
    lines = [f"{len(frames)} held-out frames of one route (every third database image), map of the other {len(truth) - len(frames)}",
             f"{'mode':<22} {'ms/frame':>8} {'prior used':>10} " + " ".join(f"{f'{m:g}m,{d:g}deg':>10}" for m, d in THRESHOLDS),
             "-" * 64]
    for mode in ("per-photo retrieval", "session"):
        lines.append(_sequence(localizer, frames, images, cameras, truth, mode == "session", mode))
    return "\n".join(lines)


def _sequence(localizer, frames, images, cameras, truth, with_session: bool, label: str) -> str:
    near, errors, used, seconds = None, [], 0, []
    for name in frames:
        start = time.perf_counter()
        result = localizer.localize(images[name], cameras[name], name=name, estimate_focal=False, near=near)
        seconds.append(time.perf_counter() - start)
        used += result.chosen_by == "previous pose"
        if result.status == "ok":
            errors.append(pose_error(result.R, result.t, *truth[name]))
            near = (result.R, result.t) if with_session else None
    recall = [sum(m <= tm and d <= td for m, d in errors) / len(frames) for tm, td in THRESHOLDS]
    return f"{label:<22} {1000 * statistics.median(seconds):>8.0f} {used:>10} " + " ".join(f"{100 * r:>9.1f}%" for r in recall)


def _held_out_run(work: Path) -> tuple[list[str], Path]:
    """Every third database image of the route held out (in order) as query frames; the map and
    the run from the rest."""
    town = work / "town"
    if not (town / "db_poses.txt").is_file():
        render_town("town-tiny", town, seed=0)
    poses = read_poses(town / "db_poses.txt")
    names = sorted(poses)
    frames = names[1::3]
    run = work / "run"
    if not (run / "run.json").is_file():
        queries = work / "frames"
        queries.mkdir(parents=True, exist_ok=True)
        for name in frames:
            shutil.copy(town / "images" / name, queries / Path(name).name)
        mapped = work / "map_poses.txt"
        write_poses(mapped, {n: poses[n] for n in names if n not in frames})
        run_pipeline(db_dir=town / "images", db_poses_path=mapped, cameras_path=town / "db_with_intrinsics.txt",
                     queries_dir=queries, out_dir=run, config=CONFIG)
    return frames, run


if __name__ == "__main__":
    main()
