"""The unit costs of the cost model in docs/scaling.md, in CPU seconds (every thread of the
process: core-seconds, so a loaded machine inflates them far less than wall time) and bytes.

On the 11 Strecha fountain-P11 photographs (3072x2048): the extract stage with the run's
settings (`RunConfig()`: XFeat, 2048 keypoints, local features at 1024 px) and the shipped
supergf-sparse-xfeat head (its two passes), then the match stage over every pair of them with
LighterGlue in fp32 and in bf16. Prints CPU seconds per image and per pair, and the bytes per
image of features.h5 and global.h5 and per pair of matches.h5.

Run: .venv/bin/python benchmarks/unit_costs.py [--rounds 2]
"""

from __future__ import annotations

import argparse
import os
import tempfile
import time
from dataclasses import replace
from pathlib import Path

import supergf  # noqa: F401, I001  (first: it sets OpenMP's wait policy before torch loads OpenMP)
import torch

from supergf.features.extract import extract_features
from supergf.io.images import list_images, write_image_list
from supergf.io.text import read_pairs
from supergf.matching.match import match_features
from supergf.pipeline.config import RunConfig
from supergf.retrieval.pairs import pairs_from_exhaustive

SHARED = Path(os.environ.get("SUPERGF_SHARED_DIR", Path(__file__).resolve().parents[2] / "shared"))
STRECHA = SHARED / "data" / "strecha_fountain-P11" / "images"
PRESET = "supergf-sparse-xfeat"


def cpu_seconds(stage, **arguments) -> float:
    start = time.process_time()
    stage(**arguments)
    return time.process_time() - start


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--rounds", type=int, default=2, help="each stage is run this many times, the least kept")
    args = parser.parse_args()
    config = RunConfig()
    extract = replace(config.extract, global_preset=PRESET)
    images = list_images(STRECHA)
    print(f"torch {torch.__version__}, {torch.get_num_threads()} threads, {os.cpu_count()} CPUs, load average "
          f"{os.getloadavg()[0]:.1f} at start; {time.strftime('%Y-%m-%d %H:%M')}")
    print(f"extract: {extract.frontend}, {extract.max_keypoints} keypoints at {extract.resize_max} px + {PRESET}; "
          f"{len(images)} images of {STRECHA}")
    print("| stage | items | CPU s per item (least of rounds) | items per CPU s | bytes per item |")
    print("|---|---|---|---|---|")
    with tempfile.TemporaryDirectory() as work:
        work = Path(work)
        features, global_path = work / "features.h5", work / "global.h5"
        extract_cpu = []
        for _ in range(args.rounds):
            features.unlink(missing_ok=True)
            global_path.unlink(missing_ok=True)
            extract_cpu.append(cpu_seconds(extract_features, images_dir=STRECHA, out_path=features, settings=extract,
                                           global_out=global_path, progress=False))
        per_image = min(extract_cpu) / len(images)
        print(f"| extract (images) | {len(images)} | {per_image:.3f} | {1 / per_image:.2f} | "
              f"{features.stat().st_size / len(images):,.0f} (features.h5), "
              f"{global_path.stat().st_size / len(images):,.0f} (global.h5) |")
        pairs = pairs_from_exhaustive(work / "pairs.txt", write_image_list(work / "names.txt", images))
        count = len(read_pairs(pairs))
        for precision in ("fp32", "bf16"):
            settings = replace(config.match, precision=precision)
            matches = work / f"matches-{precision}.h5"
            match_cpu = []
            for _ in range(args.rounds):
                matches.unlink(missing_ok=True)
                match_cpu.append(cpu_seconds(match_features, pairs_path=pairs, features_path=features,
                                             out_path=matches, settings=settings, progress=False))
            per_pair = min(match_cpu) / count
            print(f"| match {settings.matcher} {precision} (pairs) | {count} | {per_pair:.3f} | {1 / per_pair:.2f} | "
                  f"{matches.stat().st_size / count:,.0f} (matches.h5) |")


if __name__ == "__main__":
    main()
