"""Cost of the global-descriptor aggregators at 640x480 on this machine's CPU.

Prints one table: ms per image (median of a few runs, batch 1), parameters, peak memory (growth of
the process's resident set during the forward passes, over the model already loaded), GFLOP per
image and the achieved GFLOP/s, for
  - SuperGF-dense and -sparse, paper configuration (-paper) and the shipped CPU configuration, the aggregator alone (xfeat dims,
    2048 keypoints for the sparse head), GeM and NetVLAD heads for reference;
  - each frontend (supergf.features.get_frontend) alone and followed by each SuperGF head,
    skipped with a note when the frontend or its weights are missing;
  - NetVLAD-VGG16 and ResNet50-GeM full networks, defined below with RANDOM weights (timing only);
  - a plain fp32 matmul, the CPU's practical GFLOP/s limit.
Each case runs in its own process, so peak memory is its own. A head or frontend with a bf16 path
(`extract.precision`: XFeat, the SuperGF heads) also gets a bf16 row, measured in the same
process with the calls of the two precisions interleaved (its memory: both models together).
Run: python benchmarks/aggregators.py
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import socket
import statistics
import subprocess
import sys
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np
import torch
from torch import nn
from torch.utils.flop_counter import FlopCounterMode

WIDTH, HEIGHT = 640, 480
KEYPOINTS = 2048
REPEATS = 3
AGGREGATORS = [
    "supergf-dense-xfeat-paper-sized", "supergf-dense-xfeat", "supergf-sparse-xfeat-paper-sized", "supergf-sparse-xfeat",
    "gem-xfeat", "netvlad-xfeat",
]
FRONTENDS = ["xfeat", "superpoint", "aliked", "sift", "dsift"]
SHARED = Path(os.environ.get("SUPERGF_SHARED_DIR", Path(__file__).resolve().parents[2] / "shared"))


# ---- full baseline networks, written here for timing only (random weights) ----

def vgg16_conv5() -> nn.Sequential:
    """VGG16 convolutions up to conv5_3 + ReLU (the NetVLAD backbone, last pool dropped)."""
    layers: list[nn.Module] = []
    c_in = 3
    for stage, (width, convs) in enumerate([(64, 2), (128, 2), (256, 3), (512, 3), (512, 3)]):
        for _ in range(convs):
            layers += [nn.Conv2d(c_in, width, 3, padding=1), nn.ReLU(inplace=True)]
            c_in = width
        if stage < 4:
            layers.append(nn.MaxPool2d(2))
    return nn.Sequential(*layers)


class Bottleneck(nn.Module):
    def __init__(self, c_in: int, width: int, stride: int) -> None:
        super().__init__()
        c_out = 4 * width
        self.body = nn.Sequential(
            nn.Conv2d(c_in, width, 1, bias=False), nn.BatchNorm2d(width), nn.ReLU(inplace=True),
            nn.Conv2d(width, width, 3, stride=stride, padding=1, bias=False), nn.BatchNorm2d(width), nn.ReLU(inplace=True),
            nn.Conv2d(width, c_out, 1, bias=False), nn.BatchNorm2d(c_out),
        )
        self.shortcut = (
            nn.Identity() if stride == 1 and c_in == c_out
            else nn.Sequential(nn.Conv2d(c_in, c_out, 1, stride=stride, bias=False), nn.BatchNorm2d(c_out))
        )

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return torch.relu(self.body(x) + self.shortcut(x))


def resnet50_trunk() -> nn.Sequential:
    """ResNet50 up to the last stage (2048 channels at 1/32)."""
    layers: list[nn.Module] = [
        nn.Conv2d(3, 64, 7, stride=2, padding=3, bias=False), nn.BatchNorm2d(64), nn.ReLU(inplace=True),
        nn.MaxPool2d(3, stride=2, padding=1),
    ]
    c_in = 64
    for stage, (width, blocks) in enumerate([(64, 3), (128, 4), (256, 6), (512, 3)]):
        for block in range(blocks):
            layers.append(Bottleneck(c_in, width, 2 if block == 0 and stage > 0 else 1))
            c_in = 4 * width
    return nn.Sequential(*layers)


class FullNetwork(nn.Module):
    def __init__(self, trunk: nn.Module, head: nn.Module) -> None:
        super().__init__()
        self.trunk, self.head = trunk, head

    def forward(self, image: torch.Tensor) -> torch.Tensor:
        return self.head(self.trunk(image))


def full_network(name: str) -> nn.Module:
    from supergf.models.gem_head import GeMHead
    from supergf.models.netvlad import NetVLAD

    if name == "NetVLAD-VGG16":
        return FullNetwork(vgg16_conv5(), NetVLAD(in_dim=512, clusters=64))
    return FullNetwork(resnet50_trunk(), GeMHead(in_dim=2048))


# ---- measuring one case ----

def peak_rss_mb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def timed(fn, repeats: int = REPEATS) -> tuple[float, float]:
    """(median ms of `repeats` calls after one warm-up, GFLOP of one call)."""
    return timed_together({"": fn}, repeats)[""]


def timed_together(fns: dict[str, Callable], repeats: int = REPEATS) -> dict[str, tuple[float, float]]:
    """`timed` of each function, their calls interleaved round by round: their ratios hold on a busy machine."""
    gflop = {}
    for name, fn in fns.items():
        # Counted with autograd on: the counter's module hooks trip over parameter views made under no_grad.
        with FlopCounterMode(display=False) as counter:
            fn()
        gflop[name] = counter.get_total_flops() / 1e9
    times: dict[str, list[float]] = {name: [] for name in fns}
    with torch.no_grad():
        for _ in range(repeats):
            for name, fn in fns.items():
                start = time.perf_counter()
                fn()
                times[name].append(1000 * (time.perf_counter() - start))
    return {name: (statistics.median(times[name]), gflop[name]) for name in fns}


def row(name: str, ms: float, gflop: float | None, params: int | None, peak_mb: float, note: str = "") -> dict:
    return {"name": name, "ms": ms, "gflop": gflop, "params": params, "peak_mb": peak_mb, "note": note}


def head_input(model, *, generator: torch.Generator):
    from supergf.models.inputs import SparseBatch

    if model.uses_dense:
        return torch.randn(1, model.head.in_dim, HEIGHT // 8, WIDTH // 8, generator=generator)
    return SparseBatch.from_tensors(
        keypoints=torch.rand(1, KEYPOINTS, 2, generator=generator) * torch.tensor([WIDTH, HEIGHT]),
        scores=torch.rand(1, KEYPOINTS, generator=generator),
        descriptors=torch.nn.functional.normalize(torch.randn(1, KEYPOINTS, model.head.in_dim, generator=generator), dim=-1),
        image_size=(WIDTH, HEIGHT),
    )


def load_untrained(preset: str, precision: str = "fp32"):
    import warnings

    from supergf.models.global_model import load_global_model

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        return load_global_model(preset, allow_untrained=True, precision=precision)


def head_precisions(preset: str) -> list[str]:
    """fp32, and bf16 for a head with a bf16 path."""
    return ["fp32", "bf16"] if load_untrained(preset, "bf16").precision == "bf16" else ["fp32"]


def precision_label(label: str, precision: str, precisions: list[str]) -> str:
    return label if len(precisions) == 1 else f"{label}, {precision}"


def measure_aggregator(preset: str) -> list[dict]:
    precisions = head_precisions(preset)
    models = {precision: load_untrained(preset, precision) for precision in precisions}
    if preset.startswith("netvlad"):
        models["fp32"].head.initialise(torch.randn(4096, models["fp32"].head.in_dim))
    inputs = head_input(models["fp32"], generator=torch.Generator().manual_seed(0))
    before = peak_rss_mb()
    timings = timed_together({p: (lambda model=model: model.head(inputs)) for p, model in models.items()})
    label = f"{preset} (aggregator alone)" + ("" if models["fp32"].uses_dense else f", {KEYPOINTS} kp")
    fp32_ms = timings["fp32"][0]
    return [row(precision_label(label, p, precisions), ms, gflop, models[p].head.num_parameters(), peak_rss_mb() - before,
                "" if p == "fp32" else f"{fp32_ms / ms:.2f}x fp32's speed")
            for p, (ms, gflop) in timings.items()]


def benchmark_image() -> tuple[np.ndarray, str]:
    """A real 640x480 photo (Strecha fountain) when ../shared is here, else noise."""
    images = sorted((SHARED / "data" / "strecha_fountain-P11" / "images").glob("*.jpg"))
    if not images:
        return np.random.default_rng(0).integers(0, 256, (HEIGHT, WIDTH, 3), dtype=np.uint8), "noise image"
    from supergf.io.images import read_image

    import cv2

    return cv2.resize(read_image(images[0]), (WIDTH, HEIGHT), interpolation=cv2.INTER_AREA), images[0].name


def measure_frontend(name: str) -> list[dict]:
    from supergf.features import frontend_class, get_frontend

    precisions = list(frontend_class(name).precisions)
    try:
        frontends = {p: get_frontend(name, **({"precision": p} if p != "fp32" else {})) for p in precisions}
        image, source = benchmark_image()
        dense = frontends["fp32"].dense_dim > 0
        features = {p: frontend.extract([image], max_keypoints=KEYPOINTS, dense=dense)[0] for p, frontend in frontends.items()}
    except Exception as err:  # a missing module or weight file: report and go on
        return [row(f"{name} frontend", float("nan"), None, None, float("nan"), f"skipped: {type(err).__name__}: {err}"[:160])]
    before = peak_rss_mb()
    timings = timed_together({p: (lambda f=f: f.extract([image], max_keypoints=KEYPOINTS, dense=dense))
                              for p, f in frontends.items()})
    frontend = frontends["fp32"]
    params = sum(p.numel() for m in vars(frontend).values() if isinstance(m, nn.Module) for p in m.parameters()) or None
    rows = [row(precision_label(f"{name} frontend alone", p, precisions), ms, gflop, params, peak_rss_mb() - before,
                f"{features[p].num_keypoints} kp on {source}") for p, (ms, gflop) in timings.items()]
    for preset in heads_for(name):
        models = {p: load_untrained(preset, p) for p in precisions}
        heads = timed_together({p: (lambda m=m, p=p: m.describe([features[p]])) for p, m in models.items()}, repeats=2)
        for p, (head_ms, head_gflop) in heads.items():
            ms, gflop = timings[p]
            label = f"  {name} + {preset.removeprefix('supergf-').replace(f'-{name}', '')}"
            rows.append(row(precision_label(label, p, precisions), ms + head_ms, (gflop or 0) + head_gflop,
                            models[p].head.num_parameters(), peak_rss_mb() - before, f"aggregator {head_ms:.0f} ms"))
    return rows


def heads_for(frontend: str) -> list[str]:
    from supergf.models.registry import PRESETS

    return [p.name for p in PRESETS.values() if p.frontend == frontend and p.name.startswith("supergf")]


def measure_full(name: str) -> list[dict]:
    model = full_network(name).eval()
    image = torch.rand(1, 3, HEIGHT, WIDTH)
    before = peak_rss_mb()
    ms, gflop = timed(lambda: model(image), repeats=2)
    return [row(f"{name} full network (random weights)", ms, gflop, sum(p.numel() for p in model.parameters()),
                peak_rss_mb() - before)]


def measure_matmul(size: int = 2048) -> list[dict]:
    a, b = torch.randn(size, size), torch.randn(size, size)
    ms, gflop = timed(lambda: a @ b, repeats=10)
    return [row(f"fp32 matmul {size}x{size} (CPU limit)", ms, gflop, None, float("nan"))]


def measure(case: str) -> list[dict]:
    kind, _, name = case.partition(":")
    return {"agg": measure_aggregator, "frontend": measure_frontend, "full": measure_full,
            "matmul": lambda _: measure_matmul()}[kind](name)


# ---- driver ----

def run_case(case: str, timeout: float) -> list[dict]:
    try:
        done = subprocess.run([sys.executable, __file__, "--case", case], capture_output=True, text=True, timeout=timeout)
    except subprocess.TimeoutExpired:
        return [row(case, float("nan"), None, None, float("nan"), f"timed out after {timeout:.0f} s (--timeout)")]
    if done.returncode != 0:
        return [row(case, float("nan"), None, None, float("nan"), f"failed: {done.stderr.strip().splitlines()[-1:]}")]
    return json.loads(done.stdout.strip().splitlines()[-1])


def format_rows(rows: list[dict]) -> str:
    header = f"{'case':64s} {'ms/img':>9s} {'params':>8s} {'peak MB':>8s} {'GFLOP':>7s} {'GFLOP/s':>8s}  note"
    lines = [header, "-" * len(header)]
    for r in rows:
        rate = r["gflop"] / (r["ms"] / 1000) if r["gflop"] and r["ms"] == r["ms"] else float("nan")
        params = f"{r['params'] / 1e6:.2f}M" if r["params"] else "-"
        gflop = f"{r['gflop']:.2f}" if r["gflop"] is not None else "-"
        lines.append(f"{r['name']:64s} {r['ms']:9.1f} {params:>8s} {r['peak_mb']:8.0f} {gflop:>7s} {rate:8.1f}  {r['note']}")
    return "\n".join(lines)


def ratios(rows: list[dict]) -> str:
    ms = {r["name"].split(" ")[0]: r["ms"] for r in rows if not r["name"].endswith(", bf16")}
    netvlad = ms.get("NetVLAD-VGG16")
    lines = ["", "Latency relative to NetVLAD-VGG16 (paper Table 4, GPU: SuperGF-dense 4.4/15.5 = 0.28x, sparse 0.15x):"]
    for name in ("supergf-dense-xfeat-paper-sized", "supergf-dense-xfeat", "supergf-sparse-xfeat-paper-sized", "supergf-sparse-xfeat",
                 "ResNet50-GeM"):
        if netvlad and name in ms:
            lines.append(f"  {name:28s} {ms[name] / netvlad:5.2f}x")
    return "\n".join(lines)


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--case", help=argparse.SUPPRESS)
    parser.add_argument("--cases", nargs="+", metavar="CASE",
                        help="only these cases, e.g. matmul: agg:supergf-sparse-xfeat frontend:xfeat (default: all)")
    parser.add_argument("--timeout", type=float, default=300, help="seconds a case may take")
    args = parser.parse_args()
    if args.case:
        socket.setdefaulttimeout(10)  # a weight download that cannot reach the network fails fast
        print(json.dumps(measure(args.case)))
        return 0
    if not os.environ.get("SUPERGF_WEIGHTS_DIR") and (SHARED / "weights").is_dir():
        os.environ["SUPERGF_WEIGHTS_DIR"] = str(SHARED / "weights")
    cases = args.cases or (["matmul:"] + [f"agg:{p}" for p in AGGREGATORS] + [f"frontend:{f}" for f in FRONTENDS]
                           + ["full:NetVLAD-VGG16", "full:ResNet50-GeM"])
    start = time.perf_counter()
    rows = [r for case in cases for r in run_case(case, args.timeout)]
    print(f"Aggregators at {WIDTH}x{HEIGHT}, batch 1, torch {torch.__version__}, {torch.get_num_threads()} threads, "
          f"median of {REPEATS} runs after a warm-up")
    print(format_rows(rows))
    print(ratios(rows))
    print(f"\n(total {time.perf_counter() - start:.0f} s; on a shared machine timings are inflated by other load)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
