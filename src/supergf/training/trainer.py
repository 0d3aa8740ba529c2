"""The training loop (paper Sec. 3.4): AP loss on FoV soft labels (+ attention decorrelation for
sparse heads), AdamW, learning rate decaying by a cosine from lr to lr_min."""

from __future__ import annotations

import json
import logging
import math
import time
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F
from torch.nn.parallel import DistributedDataParallel
from tqdm import tqdm

from supergf.eval.vpr import recall_at_k
from supergf.losses import ap_loss, attention_decorrelation_loss
from supergf.models.base import GlobalHead, ModelFileError, head_class, load_tensors_into, read_header
from supergf.models.registry import get_preset
from supergf.training import distributed
from supergf.training.cache import CachedFeatures, build_cache
from supergf.training.checkpoint import TrainState, check_resumable, load_checkpoint, save_checkpoint
from supergf.training.config import TrainConfig
from supergf.training.data import TrainingData, open_training_data
from supergf.training.plots import plot_curves
from supergf.training.sampler import sample_step

log = logging.getLogger(__name__)
CHECKPOINT = "checkpoint.safetensors"


@dataclass
class TrainResult:
    model_path: Path
    best_path: Path
    metrics_path: Path
    curves_path: Path
    best_recall_at_1: float
    skipped_steps: int
    seconds: float


def build_head(config: TrainConfig) -> GlobalHead:
    preset = get_preset(config.preset)
    torch.manual_seed(config.seed)
    return head_class(preset.head)(**config.head_kwargs)


def learning_rate(config: TrainConfig, step: int) -> float:
    total = max(1, config.epochs * config.steps_per_epoch)
    return config.lr_min + 0.5 * (config.lr - config.lr_min) * (1 + math.cos(math.pi * min(step, total) / total))


def train(config: TrainConfig, *, resume: bool = False, progress: bool = True) -> TrainResult:
    """Train `config.preset`'s head on `config.dataset`; writes everything to config.out_dir."""
    started = time.monotonic()
    device = distributed.resolve_device(config.device)
    rank, world = distributed.init_from_env(device)
    if config.threads:
        torch.set_num_threads(config.threads)
    if config.queries_per_step % world:
        raise ValueError(f"queries_per_step={config.queries_per_step} must be a multiple of the {world} processes")
    out_dir = Path(config.out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    data = open_training_data(config)
    head = build_head(config)
    closed_form = _closed_form(config, head)
    fresh = not (resume and (out_dir / CHECKPOINT).exists())
    if fresh and config.init_weights:
        load_start(head, Path(config.init_weights))
    features = _cached_features(config, data, rank, world, progress)
    if fresh and not config.init_weights and hasattr(head, "initialise"):  # the heads with a k-means start (docs/model.md), on the CPU
        initialise_vocabulary(head, features, config.seed)
    head.to(device)
    if fresh and _token_centring(head):
        head.fit_token_means(_whitening_batches(head, features, config.seed, images=config.whitening_images))
    if fresh and _slot_readout(head):
        fit_slot_readout(head, features, config.seed, shrink=config.whitening_shrink, images=config.whitening_images)
    elif fresh and not closed_form and not config.init_weights:  # a learned whitening of init_weights is kept
        fit_whitening(head, features, config.seed, shrink=config.whitening_shrink, images=config.whitening_images)
    if closed_form:
        head.whitening.requires_grad_(False)
    model = TrainingView(head)
    if world > 1:
        model = DistributedDataParallel(model, device_ids=[device.index] if device.type == "cuda" else None)
    trainable = [p for p in head.parameters() if p.requires_grad]
    optimizer = torch.optim.AdamW(trainable, lr=config.lr, weight_decay=config.weight_decay)
    state, descriptors, best = TrainState(), None, -1.0
    metrics_path = out_dir / "metrics.jsonl"
    if resume and (out_dir / CHECKPOINT).exists():
        check_resumable(out_dir / CHECKPOINT, config)
        state, extra = load_checkpoint(out_dir / CHECKPOINT, model=head, optimizer=optimizer)
        descriptors, best = extra.get("descriptors"), float(extra["best"].item())
        if rank == 0:
            _truncate_metrics(metrics_path, state.step)
    elif rank == 0:
        metrics_path.write_text("")
    total = config.epochs * config.steps_per_epoch
    bar = tqdm(total=total, initial=state.step, desc=f"train {config.preset}", unit="step",
               disable=not progress or rank != 0)
    refreshed_at = state.step if descriptors is not None else -1
    if state.step == 0:
        descriptors, best = _refresh_and_validate(config, data, head, features, state, best, metrics_path, rank, world)
        refreshed_at = 0
    while state.step < total:
        if refreshed_at < 0 or (state.step % config.refresh_every == 0 and refreshed_at != state.step):
            descriptors, refreshed_at = describe_all(head, features, rank, world), state.step
        record = _train_step(config, data, features, model, head, optimizer, state, descriptors, rank, world)
        state.step += 1
        bar.update(1)
        if rank == 0:
            _append(metrics_path, record)
        if state.step % config.steps_per_epoch == 0:
            descriptors, best = _end_epoch(config, data, head, features, optimizer, state, best, metrics_path, rank, world)
            refreshed_at = state.step
    bar.close()
    distributed.barrier(world)
    distributed.shutdown()
    return TrainResult(
        model_path=out_dir / "model.safetensors",
        best_path=out_dir / "best.safetensors",
        metrics_path=metrics_path,
        curves_path=out_dir / "curves.png",
        best_recall_at_1=best,
        skipped_steps=state.skipped_steps,
        seconds=time.monotonic() - started,
    )


def _cached_features(config, data, rank, world, progress) -> CachedFeatures:
    """Rank 0 builds the cache; the others wait for it, then every rank loads it."""
    preset = get_preset(config.preset)
    kwargs = dict(frontend=preset.frontend, resolution=config.resolution, max_keypoints=config.max_keypoints,
                  input_kind=preset.input_kind, upscale=preset.passes.upscale)
    if rank == 0:
        features = build_cache(data.paths, config.cache_path, progress=progress, **kwargs)
    distributed.barrier(world)
    if rank != 0:
        features = build_cache(data.paths, config.cache_path, progress=False, **kwargs)
    return features


class TrainingView(torch.nn.Module):
    """The head as DDP needs it: one forward giving descriptors (B, D) and, for sparse heads,
    the attention maps (B, slots, M) of eq. 10 (None for dense heads)."""

    def __init__(self, head: GlobalHead) -> None:
        super().__init__()
        self.head = head

    def forward(self, batch) -> tuple[torch.Tensor, torch.Tensor | None]:
        if self.head.input_kind == "sparse":
            return self.head.forward_with_attention(batch)
        return self.head(batch), None


def _train_step(config, data, features, model, head, optimizer, state, descriptors, rank, world) -> dict:
    started = time.monotonic()
    torch.manual_seed(config.seed * 1_000_003 + state.step)
    head.train()
    tuples = sample_step(data, config, state.step, descriptors).shard(rank, world)
    candidates, labels = _ranked_lists(config, data, tuples)
    images, inverse = np.unique(np.concatenate([tuples.query_images, candidates.ravel()]), return_inverse=True)
    device = device_of(head)
    batch = features.batch(torch.from_numpy(images), device)
    with torch.autocast(device.type, dtype=torch.bfloat16, enabled=config.precision == "bf16"):
        desc, attention = model(batch)
    desc, attention = desc.float(), None if attention is None else attention.float()
    b = len(tuples.query_images)
    inverse = torch.from_numpy(inverse).to(device)
    query_desc = desc[inverse[:b]]
    candidate_desc = desc[inverse[b:]].view(b, -1, desc.shape[1])
    similarities = torch.einsum("bd,bld->bl", query_desc, candidate_desc)
    loss_ap = ap_loss(similarities, torch.from_numpy(labels).to(device), bins=config.ap_bins,
                      adaptive_range=config.ap_adaptive_range)
    loss = loss_ap
    loss_attn = torch.zeros(())
    if attention is not None and config.decorrelation_weight > 0:
        loss_attn = attention_decorrelation_loss(attention, batch.mask)
        loss = loss + config.decorrelation_weight * loss_attn
    optimizer.zero_grad(set_to_none=True)
    skip = distributed.any_true(not torch.isfinite(loss).item(), world, device)
    if not skip:
        loss.backward()
        grads_finite = all(torch.isfinite(p.grad).all() for p in head.parameters() if p.grad is not None)
        skip = distributed.any_true(not grads_finite, world, device)
    if skip:
        state.skipped_steps += 1
        optimizer.zero_grad(set_to_none=True)
    else:
        for group in optimizer.param_groups:
            group["lr"] = learning_rate(config, state.step)
        optimizer.step()
    return {"kind": "step", "step": state.step + 1, "loss": float(loss.detach()), "ap_loss": float(loss_ap.detach()),
            "decorrelation": float(loss_attn.detach()), "lr": learning_rate(config, state.step), "skipped": skip,
            "seconds": round(time.monotonic() - started, 4)}


def _ranked_lists(config, data, tuples) -> tuple[np.ndarray, np.ndarray]:
    """Each query's list (B, L) of database images and their labels: its own tuple, or with
    in_batch_lists every candidate of the step, labelled from the overlap matrix."""
    if not config.in_batch_lists:
        return tuples.candidates, tuples.labels
    step_candidates = np.unique(tuples.candidates)
    labels = data.labels[tuples.query_images - data.num_db][:, step_candidates].toarray().astype(np.float32)
    return np.broadcast_to(step_candidates, labels.shape), labels


def device_of(head: GlobalHead) -> torch.device:
    return next(head.parameters()).device


def _closed_form(config: TrainConfig, head: GlobalHead) -> bool:
    return config.whitening == "closed-form" and getattr(head, "whitening", None) is not None


def whitening_sample(images: int, seed: int, head: GlobalHead, count: int = 0) -> torch.Tensor:
    """The indices of the images a whitening is fitted to: a seeded random sample of `count`, or
    by default of 1024, or, for a whitening that also reduces, of twice its input length (a 4096-d
    PCA needs more than 4096 images)."""
    samples = count or (2 * head.whitening.linear.in_features if head.whitening.reduces else 1024)
    return torch.from_numpy(np.random.default_rng([seed, 7]).permutation(images)[:samples])


@torch.no_grad()
def fit_whitening(head: GlobalHead, features: CachedFeatures, seed: int, chunk: int = 64, shrink: float = 0.1,
                  images: int = 0) -> None:
    """Fit a head's whitening to the pooled descriptors of a random image sample."""
    if getattr(head, "whitening", None) is None:
        return
    pooled = torch.cat([head.pooled(batch) for batch in _whitening_batches(head, features, seed, chunk, images)])
    head.whitening.fit(pooled, shrink=shrink)


def _slot_readout(head: GlobalHead) -> bool:
    return getattr(head, "config", {}).get("readout") == "slots"


def _token_centring(head: GlobalHead) -> bool:
    """A SuperGF-dense head that centres its tokenizer's responses: their means are fitted once, on the
    start weights, before the whitening, and kept through any steps."""
    return bool(head.config.get("token_centring"))


@torch.no_grad()
def fit_slot_readout(head: GlobalHead, features: CachedFeatures, seed: int, chunk: int = 64, shrink: float = 0.1,
                     images: int = 0) -> None:
    """Fit a SuperGF-sparse "slots" readout and its whitening to the whitening's image sample."""
    head.fit_slot_readout(_whitening_batches(head, features, seed, chunk, images), shrink=shrink)


def _whitening_batches(head: GlobalHead, features: CachedFeatures, seed: int, chunk: int = 64, images: int = 0):
    """The head (put in eval mode) inputs of the whitening's image sample, `chunk` images at a time."""
    head.eval()
    picked = whitening_sample(len(features), seed, head, images)
    device = device_of(head)
    return (features.batch(picked[i : i + chunk], device) for i in range(0, len(picked), chunk))


def load_start(head: GlobalHead, path: Path) -> None:
    """Start from a trained file of the same architecture (strict: class, config, names and shapes),
    or, for a SuperGF-sparse head, of another readout: then only its body is taken (load_body_from)."""
    class_name, file_config = read_header(path)
    mismatch = ModelFileError(f"init_weights={path} holds {class_name}({file_config}), but the run trains "
                              f"{type(head).__name__}({head.config}); give a file of this preset's architecture")
    if class_name != type(head).__name__:
        raise mismatch
    # a file written before a constructor argument existed lacks it: compare the built configs
    start = head_class(class_name)(**file_config)
    if start.config == head.config:
        load_tensors_into(head, path)
        return
    if not hasattr(head, "load_body_from"):
        raise mismatch
    load_tensors_into(start, path)
    try:
        head.load_body_from(start)
    except ValueError as error:
        raise mismatch from error


@torch.no_grad()
def initialise_vocabulary(head: GlobalHead, features: CachedFeatures, seed: int, images: int = 256,
                          per_image: int = 64) -> None:
    """The k-means start of NetVLAD (as its paper does), of SuperGF-dense's tokenizer and of
    SuperGF-sparse's cluster templates, from local descriptors of a random image sample. From a
    random start NetVLAD's assignment is near uniform; SuperGF's starts are measured in docs/model.md."""
    rng = np.random.default_rng([seed, 11])
    picked = torch.from_numpy(rng.permutation(len(features))[:images])
    batch = features.batch(picked)
    if features.input_kind == "dense":
        local = batch.flatten(2).transpose(1, 2).reshape(-1, batch.shape[1])
    else:
        local = batch.descriptors[batch.mask]
    chosen = torch.from_numpy(rng.permutation(len(local))[: images * per_image])
    head.initialise(local[chosen])


@contextmanager
def _closed_form_whitening(head: GlobalHead, pooled_sample: torch.Tensor, shrink: float):
    """The head with its whitening refitted in closed form to `pooled_sample` (N, D); the training
    centring comes back after."""
    saved = {k: v.clone() for k, v in head.whitening.state_dict().items()}
    head.whitening.fit(pooled_sample, shrink=shrink)
    try:
        yield head
    finally:
        head.whitening.load_state_dict(saved)


@torch.no_grad()
def describe_all(head: GlobalHead, features: CachedFeatures, rank: int, world: int) -> torch.Tensor:
    """Descriptors (N images, D) under the current weights, on the CPU; each rank computes its share."""
    return _each_image(head, features, rank, world, head).cpu()


@torch.no_grad()
def pool_all(head: GlobalHead, features: CachedFeatures, rank: int, world: int) -> torch.Tensor:
    """The pooled vectors (N images, D) before whitening and normalisation, under the current weights,
    on the head's device."""
    return _each_image(head, features, rank, world, head.pooled)


def _each_image(head, features, rank, world, function, chunk: int = 64) -> torch.Tensor:
    """function(batch) (B, out_dim) for every image in `features`; each rank computes its share."""
    head.eval()
    device = device_of(head)
    mine = torch.arange(rank, len(features), world)
    parts = [function(features.batch(mine[i : i + chunk], device)) for i in range(0, len(mine), chunk)]
    local = torch.cat(parts) if parts else torch.zeros(0, head.out_dim, device=device)
    return distributed.gather_rows(local.float(), mine, len(features), world)


def recall_at(data: TrainingData, descriptors: torch.Tensor, queries: np.ndarray, ks=(1, 5, 10)) -> dict[str, float]:
    """Recall@k (%) of `queries` against the whole database: a hit when a positive is in the top k."""
    db = descriptors[: data.num_db]
    top = min(max(ks), data.num_db)
    ranked = (descriptors[data.query_image(queries)] @ db.T).topk(top, dim=1).indices.numpy()
    recall = recall_at_k(ranked, [data.positives(q) for q in queries], ks)
    return {f"R@{k}": value for k, value in recall.items()}


def _end_epoch(config, data, head, features, optimizer, state, best, metrics_path, rank, world):
    """Refresh the mining descriptors, validate, export, checkpoint (rank 0 writes); returns the
    descriptors and the best R@1 so far."""
    descriptors, best = _refresh_and_validate(config, data, head, features, state, best, metrics_path, rank, world)
    if rank == 0:
        # after the validation record: a kill in between redoes the epoch and its record
        save_checkpoint(Path(config.out_dir) / CHECKPOINT, config=config, state=state, model=head,
                        optimizer=optimizer, extra={"descriptors": descriptors, "best": torch.tensor([best])})
    return descriptors, best


@torch.no_grad()
def _refresh_and_validate(config, data, head, features, state, best, metrics_path, rank, world):
    """The mining descriptors of every image under the current weights, and the record of R@1/5/10
    of the held-out queries with model.safetensors exported (and best.safetensors when R@1 is the
    best so far). Step 0 is validated too, so best.safetensors is never worse than the starting
    point (the fitted whitening alone), and the log shows whether training helped.
    A closed-form whitening is refitted for validation (what is validated is what is exported),
    from the same pooled vectors as the mining descriptors: each image goes through the head once.
    At step 0 the same vectors give the centring it trains with (a slots readout's whitening was
    fitted whole with the readout, so it keeps that fit)."""
    if not _closed_form(config, head):
        descriptors = describe_all(head, features, rank, world)
        return descriptors, _record(config, data, head, state, descriptors, best, metrics_path, rank)
    pooled = pool_all(head, features, rank, world)
    sample = pooled[whitening_sample(len(features), config.seed, head, config.whitening_images)]
    if state.step == 0 and not _slot_readout(head):
        head.whitening.centre(sample)
    descriptors = F.normalize(head.whitened(pooled), dim=-1).cpu()
    with _closed_form_whitening(head, sample, config.whitening_shrink):
        validated = F.normalize(head.whitened(pooled), dim=-1).cpu()
        best = _record(config, data, head, state, validated, best, metrics_path, rank)
    return descriptors, best


def _record(config, data, head, state, descriptors, best, metrics_path, rank) -> float:
    epoch = state.step // config.steps_per_epoch
    recall = recall_at(data, descriptors, data.val_queries)
    previous_best, best = best, max(best, recall["R@1"])  # a tie keeps the earlier (shorter-trained) file
    if rank == 0:
        out_dir = Path(config.out_dir)
        head.save_pretrained(out_dir / "model.safetensors")
        if recall["R@1"] > previous_best:
            head.save_pretrained(out_dir / "best.safetensors")
        _append(metrics_path, {"kind": "val", "epoch": epoch, "step": state.step, **recall,
                               "skipped_steps": state.skipped_steps})
        plot_curves(metrics_path, out_dir / "curves.png")
        log.info("epoch %d (step %d): %s", epoch, state.step, recall)
    return best


def _append(path: Path, record: dict) -> None:
    with open(path, "a") as f:
        f.write(json.dumps(record) + "\n")


def _truncate_metrics(path: Path, step: int) -> None:
    """Drop the records a killed run wrote after its last checkpoint, and a line torn by the kill."""
    if not path.exists():
        return
    kept = []
    for line in path.read_text().splitlines():
        try:
            record = json.loads(line)
        except json.JSONDecodeError:
            continue
        if record["step"] <= step:
            kept.append(line)
    path.write_text("".join(line + "\n" for line in kept))
