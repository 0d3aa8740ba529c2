"""Training tuples as in the paper (Sec. 3.4.2): per query 1 positive (S >= 0.5), alpha soft
negatives (0 < S < 0.5) and beta negatives (S = 0), the negatives mined as the most similar ones
under the latest cache of descriptors.

Every step's draw comes from a generator seeded by (seed, step), so a resumed run draws exactly
what an uninterrupted one would, and every DDP rank agrees on the step's tuples.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from supergf.training.config import TrainConfig
from supergf.training.data import TrainingData


@dataclass
class StepTuples:
    """query_images (B,) image numbers; candidates (B, L) database image numbers; labels (B, L)."""

    query_images: np.ndarray
    candidates: np.ndarray
    labels: np.ndarray

    def shard(self, rank: int, world: int) -> StepTuples:
        """This rank's queries of the step."""
        part = slice(rank, None, world)
        return StepTuples(self.query_images[part], self.candidates[part], self.labels[part])


def sample_step(data: TrainingData, config: TrainConfig, step: int, descriptors: torch.Tensor | None) -> StepTuples:
    """The tuples of training step `step`. descriptors: (N images, D) from the last refresh, or None."""
    rng = np.random.default_rng([config.seed, step])
    p = data.train_probabilities
    drawable = len(data.train_queries) if p is None else np.count_nonzero(p)
    queries = rng.choice(data.train_queries, size=config.queries_per_step,
                         replace=drawable < config.queries_per_step, p=p)
    rows = [_one_query(data, config, int(q), rng, descriptors) for q in queries]
    return StepTuples(
        query_images=data.query_image(queries),
        candidates=np.stack([r[0] for r in rows]),
        labels=np.stack([r[1] for r in rows]).astype(np.float32),
    )


def _one_query(data, config, query, rng, descriptors) -> tuple[np.ndarray, np.ndarray]:
    row = data.labels.getrow(query)
    overlap = dict(zip(row.indices.tolist(), row.data.tolist()))
    positives = row.indices[row.data >= config.positive_threshold]
    soft = row.indices[(row.data > 0) & (row.data < config.positive_threshold)]
    positive = rng.choice(positives, size=1)
    soft_picked = rng.choice(soft, size=min(config.soft_negatives, len(soft)), replace=False)
    wanted = config.negatives + config.soft_negatives - len(soft_picked)
    negatives = _mine_negatives(data, config, query, row.indices, wanted, rng, descriptors)
    candidates = np.concatenate([positive, soft_picked, negatives]).astype(np.int64)
    labels = np.array([overlap.get(int(c), 0.0) for c in candidates[: 1 + len(soft_picked)]] + [0.0] * len(negatives))
    return candidates, labels


def _mine_negatives(data, config, query, overlapping, count, rng, descriptors) -> np.ndarray:
    """`count` database images with S = 0: the most similar of a random pool under the cache."""
    pool = rng.choice(data.num_db, size=min(config.mining_pool, data.num_db), replace=False)
    pool = pool[~np.isin(pool, overlapping)]
    if len(pool) == 0:
        # the random pool held only overlapping images (a small town): draw from the S = 0 ones
        # (only here, so the draws of every other step stay as they were)
        pool = np.setdiff1d(np.arange(data.num_db), overlapping)
        if len(pool) == 0:
            raise ValueError(f"query {query} overlaps every database image: no negative exists")
        pool = rng.choice(pool, size=min(config.mining_pool, len(pool)), replace=False)
    if descriptors is not None:
        query_desc = descriptors[data.query_image(query)]
        similarity = (descriptors[pool] @ query_desc).numpy()
        pool = pool[np.argsort(-similarity, kind="stable")]
    if len(pool) < count:
        pool = np.concatenate([pool, rng.choice(pool, size=count - len(pool))])
    return pool[:count]
