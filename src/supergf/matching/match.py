"""The match stage: image pairs + hloc local features -> hloc matches HDF5.

Each pair (n0, n1) becomes the group `names_to_pair(n0, n1)` with `matches0` (N0,) int32, the index
of each keypoint's match in n1 or -1, and `matching_scores0` (N0,) float32. The output is written
with H5Writer, so an interrupted run resumes where it stopped; a pair listed both ways, or already
in the output either way, is matched once. The output records its producer (the matcher, its
settings, the precision of a network matcher when it is not fp32, and the features' own
producers): matches index keypoints, so resuming them after the
features were extracted another way is refused instead of mixing indices of two extractions.
"""

from __future__ import annotations

import os
from collections.abc import Iterable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from functools import lru_cache, partial
from pathlib import Path
from typing import Any, Callable, TypeVar

import numpy as np
import torch
from tqdm import tqdm

from supergf.errors import SupergfError
from supergf.io.h5 import H5Reader, H5Writer
from supergf.io.hloc import descriptors_of, names_to_pair
from supergf.io.shards import Shard, write_empty
from supergf.io.text import read_pairs
from supergf.matching import MATCHERS, NETWORK_MATCHERS
from supergf.matching.nn import nn_match
from supergf.matching.workers import pair_workers
from supergf.plugins import load_entry
from supergf.precision import check_precision, resolve_precision
from supergf.settings import Settings
from supergf.weights import sha256_of

# A kill loses at most this many seconds of matching (or 64 pairs, whichever is less).
CHECKPOINT_SECONDS = 2.0

# Pairs a matcher with a `batch` matches at once: LighterGlue in bf16 on 2 workers, 1024 keypoints,
# took 0.71x the time of one pair at a time (docs/benchmarks.md); in one thread's CPU time, 8 a batch
# gained nothing over 4.
PAIRS_PER_BATCH = 4

P = TypeVar("P")


@dataclass(frozen=True)
class PairMatcher:
    """A matcher in two steps: `prepare` turns one image's hloc features (a group as read from
    HDF5) into the matcher's input, once per image however many pairs it is in; `pair` matches two
    prepared images into matches0 (N0,) and scores0 (N0,). Calling it does both. `batch`, where the
    matcher has one, matches a list of prepared pairs at once (each pair's `pair` result, in order)."""

    prepare: Callable[[dict], Any]
    pair: Callable[[Any, Any], tuple[np.ndarray, np.ndarray]]
    batch: Callable[[list[tuple[Any, Any]]], list[tuple[np.ndarray, np.ndarray]]] | None = None

    def __call__(self, feats0: dict, feats1: dict) -> tuple[np.ndarray, np.ndarray]:
        return self.pair(self.prepare(feats0), self.prepare(feats1))


class MatchError(SupergfError, ValueError):
    pass


@dataclass(frozen=True)
class MatchSettings(Settings):
    """The settings that decide a pair's matches, declared once: the `match` section of a run's
    configuration. matcher: a key of `supergf.matching.MATCHERS`; ratio: Lowe's ratio for
    "nn-ratio"; weights: an explicit LightGlue checkpoint (default: looked up by name); precision:
    the LightGlue networks' arithmetic, "auto" (bf16 where the hardware has bf16 units), "fp32" or
    "bf16" (`supergf.precision`)."""

    section = "match"
    matcher: str = "nn-mutual"
    ratio: float = 0.8
    weights: str | None = None
    precision: str = "auto"

    def __post_init__(self) -> None:
        check_precision(self.precision)
        if not 0 < self.ratio <= 1:
            raise MatchError(f"ratio must be in (0, 1], got {self.ratio}; fix --ratio (Lowe's ratio, e.g. 0.8)")
        if self.weights is not None:
            object.__setattr__(self, "weights", str(Path(self.weights).resolve()))


def match_features(
    pairs_path: str | os.PathLike,
    features_path: str | os.PathLike,
    out_path: str | os.PathLike,
    settings: MatchSettings | None = None,
    *,
    features_db_path: str | os.PathLike | None = None,
    device: str = "cpu",
    shard: Shard | None = None,
    progress: bool = True,
    **overrides,
) -> Path:
    """Match every pair of `pairs_path` into `out_path` as `settings` say (`MatchSettings`;
    `overrides` replace its fields by name, e.g. `matcher="lighterglue"`).

    features_path: hloc features of the first image of each pair (and of the second, unless
    features_db_path holds those). shard K/N: only the pairs of shard K (a pair and its reverse
    fall in the same shard), into `out_path` renamed by `Shard.path` (see supergf.io.shards).
    Returns the output path.
    """
    settings = (settings or MatchSettings()).with_overrides(**overrides)
    matcher, ratio, weights = settings.matcher, settings.ratio, settings.weights
    precision = resolve_precision(settings.precision, device) if matcher in NETWORK_MATCHERS else "fp32"
    pair_matcher = make_matcher(matcher, ratio=ratio, weights=weights, device=device, precision=precision)
    pairs = read_pairs(pairs_path)
    if not pairs:
        raise MatchError(f"{pairs_path}: no pairs; write one `name0 name1` per line (e.g. with `supergf retrieve`)")
    if shard is not None:
        pairs = shard.select(pairs, key=lambda pair: " ".join(sorted(pair)))
        out_path = shard.path(out_path)
    with H5Reader(features_path) as features0, _db_reader(features_path, features_db_path) as features1:
        load0, load1 = _cached_loader(features0), _cached_loader(features1)
        producer = matches_producer(matcher, ratio, weights, features0, features1, precision=precision)
        prepared0, prepared1 = (lru_cache(maxsize=64)(lambda name, load=load: pair_matcher.prepare(load(name)))
                                for load in (load0, load1))

        def describe(pair: tuple[str, str]) -> str:
            return f"{features0.path}, pair ({pair[0]}, {pair[1]})"

        def pair_inputs(pair: tuple[str, str]) -> tuple[Any, Any]:
            name0, name1 = pair
            _check_dims(load0(name0), load1(name1), name0, name1, features0.path, features1.path)
            try:
                return prepared0(name0), prepared1(name1)
            except SupergfError as err:
                raise MatchError(f"{describe(pair)}: {err}") from err

        with H5Writer(out_path, producer=producer, flush_seconds=CHECKPOINT_SECONDS) as writer:
            todo = _todo(pairs, writer.done)
            with match_pairs(pair_matcher, todo, pair_inputs, describe) as results:
                for (name0, name1), (matches0, scores0) in tqdm(
                    zip(todo, results), total=len(todo), desc=f"match {matcher}", disable=not progress
                ):
                    writer.add(
                        names_to_pair(name0, name1),
                        {"matches0": matches0.astype(np.int32), "matching_scores0": scores0.astype(np.float32)},
                    )
    if shard is not None:  # a shard with no pair still leaves its file, so that the merge finds every shard
        write_empty(out_path, producer)
    return Path(out_path)


@contextmanager
def match_pairs(
    pair_matcher: PairMatcher, pairs: Iterable[P], inputs: Callable[[P], tuple[Any, Any]],
    describe: Callable[[P], str],
) -> Iterator[Iterator[tuple[np.ndarray, np.ndarray]]]:
    """The (matches0, scores0) of each pair, in order, matched on `pair_workers` while open; with
    a matcher's `batch`, PAIRS_PER_BATCH pairs or fewer at a time, spread evenly over the workers.
    inputs: a pair's two prepared images (`pair_matcher.prepare`'s outputs); it runs on the
    workers too, so preparing an image not yet cached is parallel like the matching.
    describe: names a pair in the MatchError raised when its matching fails."""

    def match_one(pair: P, prepared: tuple[Any, Any]) -> tuple[np.ndarray, np.ndarray]:
        try:
            return pair_matcher.pair(*prepared)
        except SupergfError as err:
            raise MatchError(f"{describe(pair)}: {err}") from err

    def match(batch: list[P]) -> list[tuple[np.ndarray, np.ndarray]]:
        prepared = [inputs(pair) for pair in batch]
        if pair_matcher.batch is not None:
            try:
                return pair_matcher.batch(prepared)
            except SupergfError:
                pass  # the pairs one by one, for an error that names its pair
        return [match_one(pair, both) for pair, both in zip(batch, prepared)]

    workers = torch.get_num_threads()
    size = PAIRS_PER_BATCH if pair_matcher.batch is not None else 1
    with pair_workers(workers) as map_:
        yield (result for batch in map_(match, _batches(list(pairs), size, workers)) for result in batch)


def _batches(items: list[P], size: int, workers: int) -> list[list[P]]:
    """items in consecutive batches of at most `size`, as many as a multiple of `workers` makes
    them, their sizes differing by one at most."""
    if not items:
        return []
    count = -(-len(items) // size)
    count = min(len(items), count + -count % workers)
    cuts = [round(i * len(items) / count) for i in range(count + 1)]
    return [items[a:b] for a, b in zip(cuts, cuts[1:])]


def matches_producer(matcher: str, ratio: float, weights, *features: H5Reader, precision: str = "fp32") -> str:
    """What determines a matches file: the matcher, its settings and the features it indexes.
    precision: the resolved one ("fp32" or "bf16"); fp32, that of the files made before the
    setting, is not named, so those files resume."""
    settings = [matcher]
    if matcher == "nn-ratio":
        settings.append(f"ratio={ratio}")
    if weights is not None:
        settings.append(f"weights=sha256:{sha256_of(Path(weights))}")
    if precision != "fp32":
        settings.append(f"precision={precision}")
    sources = dict.fromkeys(f.producer or f"unrecorded features {f.path.name}" for f in features)
    return f"{' '.join(settings)} on [{' | '.join(sources)}]"


def make_matcher(name: str, *, ratio: float = 0.8, weights=None, device: str = "cpu",
                 precision: str = "fp32") -> PairMatcher:
    """The pair matcher `name`, a key of supergf.matching.MATCHERS; precision: a network matcher's
    (`supergf.precision`; the nn matchers compute in fp32)."""
    if name not in MATCHERS:
        raise MatchError(f"unknown matcher {name!r}; choose one of {sorted(MATCHERS)}")
    return load_entry(MATCHERS[name])(name, ratio=ratio, weights=weights, device=device,
                                      precision=check_precision(precision))


def nn_matcher(name: str, *, ratio: float, weights, device: str, precision: str) -> PairMatcher:
    """Mutual nearest neighbours of unit descriptors; "nn-ratio" adds Lowe's ratio test."""
    return PairMatcher(_unit_descriptors, partial(_nn, ratio=ratio if name == "nn-ratio" else None))


def glue_matcher(name: str, *, ratio: float, weights, device: str, precision: str) -> PairMatcher:
    """The LightGlue preset `name` (supergf.matching.lightglue), `weights` an explicit checkpoint."""
    from supergf.matching.lightglue import LightGlueMatcher

    glue = LightGlueMatcher.from_pretrained(name, weights=weights, device=device, precision=precision)
    return PairMatcher(lambda f: glue.prepare(f["keypoints"], descriptors_of(f), tuple(f["image_size"])),
                       glue.match_prepared, glue.match_prepared_batch)


def _unit_descriptors(feats: dict) -> torch.Tensor:
    return torch.nn.functional.normalize(_descriptors(feats), dim=1)


def _nn(desc0: torch.Tensor, desc1: torch.Tensor, *, ratio: float | None) -> tuple[np.ndarray, np.ndarray]:
    matches0, scores0 = nn_match(desc0, desc1, mutual=True, ratio=ratio)
    return matches0.numpy(), scores0.numpy()


def _descriptors(feats: dict) -> torch.Tensor:
    """hloc's (D, N) descriptors as (N, D) float32."""
    return torch.from_numpy(descriptors_of(feats))


def _todo(pairs: list[tuple[str, str]], done: set[str]) -> list[tuple[str, str]]:
    """The pairs not yet matched in either order, each once, in file order."""
    seen = set(done)
    todo = []
    for name0, name1 in pairs:
        if names_to_pair(name0, name1) in seen or names_to_pair(name1, name0) in seen:
            continue
        seen.add(names_to_pair(name0, name1))
        todo.append((name0, name1))
    return todo


def _db_reader(features_path, features_db_path) -> H5Reader:
    return H5Reader(features_db_path if features_db_path is not None else features_path)


def _cached_loader(reader: H5Reader) -> Callable[[str], dict]:
    # pairs come grouped by query, so a small cache serves the query side of every pair and the
    # database images shared between neighbouring queries
    @lru_cache(maxsize=64)
    def load(name: str) -> dict:
        if "keypoints" not in reader.keys(name):
            raise MatchError(f"{reader.path}: no local features for {name!r}; extract that image first")
        return reader.get(name)

    return load


def _check_dims(feats0: dict, feats1: dict, name0: str, name1: str, path0: Path, path1: Path) -> None:
    d0, d1 = feats0["descriptors"].shape[0], feats1["descriptors"].shape[0]
    if d0 != d1:
        raise MatchError(
            f"descriptor sizes differ: {name0} in {path0} is {d0}-d, {name1} in {path1} is {d1}-d; "
            "extract both with the same --frontend"
        )
