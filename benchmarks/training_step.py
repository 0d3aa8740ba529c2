"""Time of a training step's gradient computation in fp32 and under bf16 autocast (`precision: bf16`).

    .venv/bin/python benchmarks/training_step.py [--configs NAME ...] [--images 8] [--rounds 3]

For each training config (default: the first stages of the two `-paper-sized` presets, the
configs `scripts/train-paper.sh` runs), the head it builds (`training.trainer.build_head`) takes a
step on `--images` images of its preset's input at 640x480 (random XFeat-sized features: 2048
keypoints for a sparse head, the 64 x 60 x 80 dense map for a dense one): the forward, the AP loss
of the first half of the images as queries against all of them (and the attention decorrelation
of a sparse head, as the config weights it), the backward and the AdamW step. The fp32 and the
bf16 steps alternate round by round, so their ratio holds on a busy machine; the first step of
each is a warm-up. A real step holds the queries and candidates of `queries_per_step` tuples (about
50-110 images); its time scales with that count.
"""

from __future__ import annotations

import argparse
import os
import statistics
import sys
import time

import torch
import torch.nn.functional as F

CONFIGS = ["supergf-sparse-xfeat-paper-sized.yaml", "supergf-dense-xfeat-paper-sized.yaml"]
WIDTH, HEIGHT, KEYPOINTS, CELL = 640, 480, 2048, 8


def head_input(head, images: int, generator: torch.Generator):
    from supergf.models.inputs import SparseBatch

    if head.input_kind == "dense":
        return F.normalize(torch.randn(images, head.in_dim, HEIGHT // CELL, WIDTH // CELL, generator=generator), dim=1)
    return SparseBatch.from_tensors(
        keypoints=torch.rand(images, KEYPOINTS, 2, generator=generator) * torch.tensor([WIDTH, HEIGHT]),
        scores=torch.rand(images, KEYPOINTS, generator=generator),
        descriptors=F.normalize(torch.randn(images, KEYPOINTS, head.in_dim, generator=generator), dim=-1),
        image_size=(WIDTH, HEIGHT),
    )


def step(model, optimizer, batch, labels, decorrelation_weight: float, precision: str) -> None:
    from supergf.losses.ap import ap_loss
    from supergf.losses.decorrelation import attention_decorrelation_loss

    with torch.autocast("cpu", dtype=torch.bfloat16, enabled=precision == "bf16"):
        desc, attention = model(batch)
    desc = desc.float()
    similarities = desc[: len(labels)] @ desc.T
    loss = ap_loss(similarities, labels)
    if attention is not None and decorrelation_weight > 0:
        loss = loss + decorrelation_weight * attention_decorrelation_loss(attention.float(), batch.mask)
    optimizer.zero_grad(set_to_none=True)
    loss.backward()
    optimizer.step()


def measure(config_name: str, images: int, rounds: int) -> list[dict]:
    from supergf.training.config import load_config
    from supergf.training.trainer import TrainingView, build_head

    config = load_config(config_name)
    generator = torch.Generator().manual_seed(0)
    models = {}
    for precision in ("fp32", "bf16"):
        head = build_head(config).train()
        models[precision] = (TrainingView(head), torch.optim.AdamW(head.parameters(), lr=config.lr))
    batch = head_input(models["fp32"][0].head, images, generator)
    labels = (torch.rand(images // 2, images, generator=generator) < 0.3).float()
    seconds: dict[str, list[float]] = {precision: [] for precision in models}
    for _ in range(rounds + 1):
        for precision, (model, optimizer) in models.items():
            start = time.perf_counter()
            step(model, optimizer, batch, labels, config.decorrelation_weight, precision)
            seconds[precision].append(time.perf_counter() - start)
    fp32 = statistics.median(seconds["fp32"][1:])
    return [{"config": config_name, "precision": precision, "median_s": statistics.median(times[1:]),
             "min_s": min(times[1:]), "max_s": max(times[1:]), "speed": fp32 / statistics.median(times[1:])}
            for precision, times in seconds.items()]


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--configs", nargs="+", default=CONFIGS)
    parser.add_argument("--images", type=int, default=8, help="images per step (even: half are queries)")
    parser.add_argument("--rounds", type=int, default=3, help="timed steps per precision, after one warm-up each")
    parser.add_argument("--threads", type=int, help="torch threads (default: torch's choice)")
    args = parser.parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)
    load = os.getloadavg()[0]
    print(f"torch {torch.__version__}, {torch.get_num_threads()} threads, {os.cpu_count()} CPUs, load average "
          f"{load:.1f} at start; {args.images} images a step at {WIDTH}x{HEIGHT}, {args.rounds} steps each after a warm-up")
    print("| config | precision | s / step (min-max) | vs fp32 |")
    print("|---|---|---|---|")
    for name in args.configs:
        for r in measure(name, args.images, args.rounds):
            print(f"| {r['config']} | {r['precision']} | {r['median_s']:.2f} ({r['min_s']:.2f}-{r['max_s']:.2f}) | "
                  f"{r['speed']:.2f}x |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
