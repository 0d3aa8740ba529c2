"""The training curves as one PNG: loss per step and validation recall per epoch."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np


def plot_curves(metrics_file: Path, out_png: Path) -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    records = [json.loads(line) for line in metrics_file.read_text().splitlines() if line.strip()]
    steps = [r for r in records if r["kind"] == "step"]
    epochs = [r for r in records if r["kind"] == "val"]
    fig, (ax_loss, ax_recall) = plt.subplots(1, 2, figsize=(10, 3.8))
    if steps:
        x = np.array([r["step"] for r in steps])
        y = np.array([r["loss"] for r in steps])
        window = max(1, len(y) // 50)
        smooth = np.convolve(y, np.ones(window) / window, mode="valid")
        ax_loss.plot(x, y, alpha=0.25, lw=0.8, label="loss")
        ax_loss.plot(x[window - 1 :], smooth, lw=1.5, label=f"mean of {window}")
        ax_loss.set_xlabel("step")
        ax_loss.set_title("training loss")
        ax_loss.legend()
    for k in (1, 5, 10):
        ax_recall.plot([r["epoch"] for r in epochs], [r[f"R@{k}"] for r in epochs], marker="o", label=f"R@{k}")
    ax_recall.set_xlabel("epoch")
    ax_recall.set_ylim(0, 100)
    ax_recall.set_title("validation recall (%)")
    ax_recall.legend()
    fig.tight_layout()
    fig.savefig(out_png, dpi=100)
    plt.close(fig)
    return out_png
