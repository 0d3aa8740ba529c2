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
    train_probabilities: np.ndarray | None = None  # of drawing each train query; None: uniform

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
    """The config's dataset, or its datasets side by side: databases first, then queries, each
    query's labels over its own database (0 against the others', which show other places)."""
    from supergf.data.readers import open_dataset

    folders = [config.dataset] if isinstance(config.dataset, str) else list(config.dataset)
    if not all(folders):
        raise SupergfError("the config names no dataset: set dataset=<folder> or dataset=[<folder>, ...]")
    reader = None if config.dataset_format == "auto" else config.dataset_format
    datasets = [open_dataset(folder, format=reader) for folder in folders]
    blocks = [_soft_labels(folder, dataset) for folder, dataset in zip(folders, datasets)]
    data = split_queries(
        paths=[item.path for d in datasets for item in d.database] + [item.path for d in datasets for item in d.queries],
        num_db=sum(len(d.database) for d in datasets),
        labels=sparse.block_diag(blocks, format="csr", dtype=np.float32),
        val_fraction=config.val_fraction,
        positive_threshold=config.positive_threshold,
        seed=config.seed,
    )
    data.train_probabilities = query_probabilities(data, config.query_weights, source=", ".join(folders))
    return data


def _soft_labels(folder: str, dataset) -> sparse.csr_matrix:
    labels = sparse.csr_matrix(dataset.soft_labels(), dtype=np.float32)
    if labels.shape != (len(dataset.queries), len(dataset.database)):
        raise SupergfError(
            f"{folder}: soft labels are {labels.shape}, expected (queries, database) = "
            f"({len(dataset.queries)}, {len(dataset.database)})"
        )
    return labels


def query_probabilities(data: TrainingData, weights: dict[str, float], *, source: str) -> np.ndarray | None:
    """Probability of drawing each train query: its folder's weight (1 if not named), normalised."""
    if not weights:
        return None
    folders = [data.paths[image].parent.name for image in data.query_image(data.train_queries)]
    unknown = sorted(set(weights) - set(folders))
    if unknown:
        raise SupergfError(
            f"{source}: query_weights names {unknown}, which hold no training query; "
            f"the query folders are {sorted(set(folders))}"
        )
    if not all(isinstance(w, (int, float)) and w >= 0 for w in weights.values()):
        raise SupergfError(f"query_weights={weights}: weights must be numbers >= 0")
    probabilities = np.array([float(weights.get(folder, 1)) for folder in folders])
    if probabilities.sum() <= 0:
        raise SupergfError(f"query_weights={weights}: every training query has weight 0")
    return probabilities / probabilities.sum()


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
