"""What the trainer reads from a dataset: image paths, soft labels, and a query split."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
from scipy import sparse

from supergf.errors import SupergfError
from supergf.training.config import TrainConfig


@dataclass
class TrainingData:
    """Images are numbered database first, then queries.

    labels: (Nq, Nd) sparse soft similarity in [0, 1] (FoV overlap, eq. 9's S).
    train_queries / val_queries: query indices (0-based among queries), each with a positive and a negative.
    """

    paths: list[Path]
    num_db: int
    labels: sparse.csr_matrix
    train_queries: np.ndarray
    val_queries: np.ndarray
    positive_threshold: float

    @property
    def num_queries(self) -> int:
        return len(self.paths) - self.num_db

    def query_image(self, query: np.ndarray) -> np.ndarray:
        """Image numbers of query indices."""
        return self.num_db + np.asarray(query)

    def positives(self, query: int) -> np.ndarray:
        row = self.labels.getrow(int(query))
        return row.indices[row.data >= self.positive_threshold]


def open_training_data(config: TrainConfig) -> TrainingData:
    from supergf.data.readers import open_dataset

    if not config.dataset:
        raise SupergfError("the config names no dataset: set dataset=<folder>")
    dataset = open_dataset(config.dataset, format=None if config.dataset_format == "auto" else config.dataset_format)
    labels = sparse.csr_matrix(dataset.soft_labels(), dtype=np.float32)
    if labels.shape != (len(dataset.queries), len(dataset.database)):
        raise SupergfError(
            f"{config.dataset}: soft labels are {labels.shape}, expected (queries, database) = "
            f"({len(dataset.queries)}, {len(dataset.database)})"
        )
    return split_queries(
        paths=[item.path for item in dataset.database + dataset.queries],
        num_db=len(dataset.database),
        labels=labels,
        val_fraction=config.val_fraction,
        positive_threshold=config.positive_threshold,
        seed=config.seed,
    )


def split_queries(
    *, paths: list[Path], num_db: int, labels: sparse.csr_matrix, val_fraction: float, positive_threshold: float, seed: int
) -> TrainingData:
    """Hold out a seeded random `val_fraction` of the usable queries: those with a positive
    (S >= positive_threshold) and at least one negative (S = 0)."""
    has_positive = (labels >= positive_threshold).sum(axis=1).A1 > 0
    has_negative = np.diff(labels.indptr) < labels.shape[1]
    usable = np.flatnonzero(has_positive & has_negative)
    if len(usable) < 2:
        raise SupergfError(
            f"only {len(usable)} queries have both a positive (S >= {positive_threshold}) and a negative (S = 0); need >= 2"
        )
    order = np.random.default_rng(seed).permutation(usable)
    num_val = max(1, int(round(val_fraction * len(order))))
    return TrainingData(
        paths=paths,
        num_db=num_db,
        labels=labels,
        train_queries=np.sort(order[num_val:]),
        val_queries=np.sort(order[:num_val]),
        positive_threshold=positive_threshold,
    )
