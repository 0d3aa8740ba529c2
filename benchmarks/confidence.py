"""How well each pose signal of the localize log separates right poses (within 5 m / 10 deg) from
wrong ones, the logistic fit behind `supergf.localization.verify.confidence`, and the precision and
recall the shipped confidence gives at several minimum confidences.

Reads localize logs (`poses.log.jsonl`, next to their poses files; a rejected pose is in its log
record, so a log written at any --min-confidence serves, but only one whose signals hold
`noise_sigma`, recorded since the confidence reads it) and the ground-truth poses. Queries are
grouped by the folder part of their name (query_dusk/..., query_night/...).

Run (the fit in docs/localization.md, on the town rendered for it):
  supergf synth --preset town-val --seed 8 --textures ../shared/textures --out runs/town-fit
  supergf eval-town --town runs/town-fit --work runs/evaltown-fit --rerank-top 10 \
      --method SuperGF-pair-XFeat:xfeat:supergf-pair-xfeat:lighterglue \
      --method SuperGF-sparse-XFeat:xfeat:supergf-sparse-xfeat:lighterglue
  python benchmarks/confidence.py --log runs/evaltown-fit/SuperGF-*/poses.log.jsonl --gt runs/town-fit/query_poses.txt
The same on the demo town: `supergf demo --out demo-output`, then --log
demo-output/work/SuperGF-sparse_xfeat_-*/poses.log.jsonl --gt demo-output/town/query_poses.txt.
"""

from __future__ import annotations

import argparse

import supergf  # noqa: F401, I001  (first: it sets OpenMP's wait policy before torch loads OpenMP)
import numpy as np

from supergf.eval.localization import posed_records, read_log
from supergf.io.text import read_poses
from supergf.localization.verify import WEIGHTS, confidence, confidence_features

SIGNALS = ("num_inliers", "inlier_ratio", "spread", "noise_sigma")
MIN_CONFIDENCES = (0.0, *(round(0.3 + 0.05 * step, 2) for step in range(13)))  # 0 and 0.3 to 0.9 in steps of 0.05


def auc(score: np.ndarray, right: np.ndarray) -> float:
    """Probability that a right pose scores above a wrong one (ties count half)."""
    pos, neg = score[right][:, None], score[~right][None]
    if not pos.size or not neg.size:
        return float("nan")
    return float(((pos > neg).sum() + 0.5 * (pos == neg).sum()) / (pos.size * neg.size))


def features(records: list[dict]) -> np.ndarray:
    """(N, len(WEIGHTS)) inputs of the confidence (`confidence_features`) of each record, in WEIGHTS' order."""
    rows = [confidence_features(r["signals"]) for r in records]
    return np.array([[row[name] for name in WEIGHTS] for row in rows], dtype=np.float64)


def fit_logistic(X: np.ndarray, y: np.ndarray, l2: float = 1e-2) -> np.ndarray:
    """Intercept and weights of a logistic regression (Newton's method, a small ridge)."""
    X1 = np.c_[np.ones(len(X)), X]
    w = np.zeros(X1.shape[1])
    for _ in range(100):
        p = 1.0 / (1.0 + np.exp(-X1 @ w))
        hessian = X1.T @ (X1 * (p * (1 - p))[:, None]) + l2 * np.eye(len(w))
        w -= np.linalg.solve(hessian, X1.T @ (p - y) + l2 * w)
    return w


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--log", nargs="+", required=True, help="localize logs (poses.log.jsonl)")
    parser.add_argument("--gt", required=True, help="ground-truth poses of their queries")
    args = parser.parse_args()
    gt = read_poses(args.gt)
    all_records, all_right = [], []
    for log in args.log:
        records, errors = posed_records(read_log(log), read_poses(log.removesuffix(".log.jsonl") + ".txt"), gt)
        right = (errors[:, 0] <= 5.0) & (errors[:, 1] <= 10.0)
        print(log)
        report(records, right, gt)
        all_records += records
        all_right.append(right)
    w = fit_logistic(features(all_records), np.concatenate(all_right).astype(np.float64))
    print(f"logistic fit on all posed queries of every log: intercept {w[0]:.3f}, "
          + ", ".join(f"{name} {v:.3f}" for name, v in zip(WEIGHTS, w[1:])))


def report(records: list[dict], right: np.ndarray, gt: dict) -> None:
    """AUCs of the signals and of the confidence, and precision / recall at each of MIN_CONFIDENCES,
    for each folder of query names of one log."""
    for group in sorted({r["name"].rpartition("/")[0] for r in records}):
        sel = np.array([r["name"].rpartition("/")[0] == group for r in records])
        total = sum(name.rpartition("/")[0] == group for name in gt)
        print(f"  {group or '(no folder)'}: {total} queries, {sel.sum()} posed, {right[sel].sum()} right")
        for signal in SIGNALS:
            score = np.array([r["signals"][signal] for r, s in zip(records, sel) if s])
            print(f"    AUC {signal:13s} {auc(score, right[sel]):.3f}")
        conf = np.array([confidence(r["signals"]) for r, s in zip(records, sel) if s])
        print(f"    AUC confidence    {auc(conf, right[sel]):.3f}")
        for minimum in MIN_CONFIDENCES:
            kept = conf >= minimum
            hits = int((kept & right[sel]).sum())
            print(f"    min {minimum:.2f}: written {kept.sum():3d}, precision {hits / max(kept.sum(), 1):6.1%}, "
                  f"recall {hits / total:6.1%}")


if __name__ == "__main__":
    main()
