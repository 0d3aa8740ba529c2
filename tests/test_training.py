"""The trainer end to end on a tiny rendered town: outputs, exact resume, DDP, non-finite steps,
feature-cache invalidation. Uses SIFT's dense-SIFT map, so no pretrained weights are needed."""

from __future__ import annotations

import copy
import json
import os
import signal
import subprocess
import sys
import time

import numpy as np
import pytest
import torch
from safetensors import safe_open
from safetensors.torch import load_file

from supergf.data.synthetic import render_town
from supergf.data.synthetic.photo_views import render_photo_views
from supergf.models.base import GlobalHead, ModelFileError
from supergf.training import trainer
from supergf.training.config import ConfigError, load_config
from supergf.training.data import open_training_data

PRESET = "supergf-dense-sift"


@pytest.fixture(scope="module")
def town(tmp_path_factory):
    return render_town("town-tiny", tmp_path_factory.mktemp("town") / "tiny", seed=3)


@pytest.fixture(scope="module")
def cache_dir(tmp_path_factory):
    return tmp_path_factory.mktemp("cache")


def tiny_overrides(town, out_dir, cache_dir, **extra) -> list[str]:
    values = {"preset": PRESET, "dataset": str(town), "out_dir": str(out_dir), "cache_dir": str(cache_dir),
              "threads": 1, **extra}
    return [f"{k}={v}" for k, v in values.items()]


def model_tensors(out_dir) -> dict[str, torch.Tensor]:
    stored = load_file(str(out_dir / "checkpoint.safetensors"))
    return {k: v for k, v in stored.items() if k.startswith("model.")}


@pytest.fixture(scope="module")
def uninterrupted(town, cache_dir, tmp_path_factory):
    out_dir = tmp_path_factory.mktemp("run")
    config = load_config("tiny.yaml", tiny_overrides(town, out_dir, cache_dir, epochs=3))
    return trainer.train(config, progress=False), out_dir


def test_outputs_metrics_curves_and_a_loadable_model(uninterrupted):
    result, out_dir = uninterrupted
    records = [json.loads(line) for line in result.metrics_path.read_text().splitlines()]
    assert [r["step"] for r in records if r["kind"] == "step"] == list(range(1, 13))
    validations = [r for r in records if r["kind"] == "val"]
    # the starting point is validated too, so the log shows whether training helped
    assert [(v["epoch"], v["step"]) for v in validations] == [(0, 0), (1, 4), (2, 8), (3, 12)]
    assert all(0 <= v["R@1"] <= 100 for v in validations)
    assert result.best_recall_at_1 == max(v["R@1"] for v in validations)
    assert all(np.isfinite(r["loss"]) for r in records if r["kind"] == "step")
    assert result.curves_path.stat().st_size > 1000 and result.skipped_steps == 0
    head = GlobalHead.from_pretrained(result.model_path)
    desc = head(torch.rand(2, 128, 15, 20))
    assert desc.shape == (2, 64) and torch.allclose(desc.norm(dim=1), torch.ones(2), atol=1e-3)


def test_training_changes_the_weights(uninterrupted, town, cache_dir):
    _, out_dir = uninterrupted
    config = load_config("tiny.yaml", tiny_overrides(town, out_dir, cache_dir))
    initial = trainer.build_head(config).state_dict()
    trained = model_tensors(out_dir)
    # the whitening is fitted from data before the first step: only the other weights show training
    learned = [k for k in initial if not k.startswith("whitening.")]
    assert sum(not torch.equal(initial[k], trained["model." + k]) for k in learned) > len(learned) // 2


@pytest.mark.parametrize("shrink", [0.1, 3.0])
def test_closed_form_whitening_trains_centred_and_exports_the_fit(town, cache_dir, tmp_path, shrink):
    config = load_config("tiny.yaml", tiny_overrides(town, tmp_path, cache_dir, epochs=1, whitening_shrink=shrink,
                                                      whitening="closed-form", in_batch_lists="true"))
    result = trainer.train(config, progress=False)
    trained = model_tensors(tmp_path)
    dim = trained["model.whitening.linear.weight"].shape[0]
    # the training state keeps the centring only, and it was never trained
    assert torch.equal(trained["model.whitening.linear.weight"], torch.eye(dim))
    exported = GlobalHead.from_pretrained(result.model_path).float()
    data = open_training_data(config)
    features = trainer._cached_features(config, data, 0, 1, False)
    refitted = copy.deepcopy(exported)
    trainer.fit_whitening(refitted, features, config.seed, shrink=shrink)
    # the export carries the closed-form whitening of its own weights (compared as similarities:
    # eigenvector signs are arbitrary)
    images = features.batch(torch.arange(len(features)))
    with torch.no_grad():
        a, b = exported(images), refitted(images)
    torch.testing.assert_close(a @ a.T, b @ b.T, atol=0.05, rtol=0)
    assert not torch.allclose(exported.whitening.linear.weight, torch.eye(dim))


def test_a_run_starts_from_init_weights_on_two_datasets_side_by_side(uninterrupted, town, cache_dir, tmp_path,
                                                                      textures_dir):
    result, _ = uninterrupted
    photos = sorted((textures_dir / "facade").glob("*.jpg"))[:4]
    views = render_photo_views(photos, tmp_path / "views", query_views=3, size=(160, 120), thumbnail_share=0.0)
    overrides = tiny_overrides(town, tmp_path / "run", cache_dir, epochs=1, lr=0, lr_min=0,
                               init_weights=result.model_path) + [f"dataset=[{town}, {views}]"]
    config = load_config("tiny.yaml", overrides)
    data = open_training_data(config)
    town_only = open_training_data(load_config("tiny.yaml", tiny_overrides(town, tmp_path, cache_dir)))
    num_town_db, num_town_q = town_only.num_db, town_only.num_queries
    assert (data.num_db, data.num_queries) == (num_town_db + 4, num_town_q + 12)
    labels = data.labels.toarray()
    assert np.array_equal(labels[:num_town_q, :num_town_db], town_only.labels.toarray())
    assert labels[:num_town_q, num_town_db:].sum() == 0 and labels[num_town_q:, :num_town_db].sum() == 0
    assert np.array_equal(labels[num_town_q:, num_town_db:], np.repeat(np.eye(4), 3, axis=0))
    trainer.train(config, progress=False)
    start = load_file(str(result.model_path))
    assert all(torch.equal(t.half(), start[k.removeprefix("model.")]) for k, t in model_tensors(tmp_path / "run").items())
    other = load_config("tiny.yaml", overrides + ["head_overrides={dim: 32, heads: 2, mlp_dim: 64, out_dim: 32}",
                                                  f"out_dir={tmp_path / 'other'}"])
    with pytest.raises(ModelFileError, match="init_weights"):
        trainer.train(other, progress=False)


def test_resume_under_another_config_is_refused(uninterrupted, town, cache_dir):
    from supergf.training.checkpoint import CheckpointError

    _, out_dir = uninterrupted
    changed = load_config("tiny.yaml", tiny_overrides(town, out_dir, cache_dir, epochs=3, lr=0.5))
    with pytest.raises(CheckpointError, match="lr: 0.0001 -> 0.5"):
        trainer.train(changed, resume=True, progress=False)


def test_resume_on_another_device_setting_is_allowed(uninterrupted, town, cache_dir):
    from supergf.training.checkpoint import check_resumable

    from supergf.training.checkpoint import CheckpointError

    _, out_dir = uninterrupted
    checkpoint = out_dir / trainer.CHECKPOINT
    with safe_open(str(checkpoint), framework="pt") as f:
        assert json.loads(f.metadata()["config"])["device"] == "auto"
    moved = load_config("tiny.yaml", tiny_overrides(town, out_dir, cache_dir, epochs=3, device="cpu"))
    check_resumable(checkpoint, moved)  # another device computes the same: resumed
    other_lr = load_config("tiny.yaml", tiny_overrides(town, out_dir, cache_dir, epochs=3, device="cpu", lr=0.5))
    with pytest.raises(CheckpointError, match=r"lr: 0\.0001 -> 0\.5"):  # the same check refuses what matters
        check_resumable(checkpoint, other_lr)


def test_sigkill_then_resume_equals_the_uninterrupted_run(uninterrupted, town, cache_dir, tmp_path):
    _, reference = uninterrupted
    out_dir = tmp_path / "killed"
    command = [sys.executable, "-m", "supergf", "train", "--config", "tiny.yaml", "--no-progress",
               *tiny_overrides(town, out_dir, cache_dir, epochs=3)]
    metrics = out_dir / "metrics.jsonl"
    proc = subprocess.Popen(command, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    deadline = time.monotonic() + 120
    # kill in the middle of epoch 2, after the epoch-1 checkpoint
    while proc.poll() is None and time.monotonic() < deadline:
        if metrics.exists() and '"step": 6,' in metrics.read_text():
            break
        time.sleep(0.005)
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    assert proc.returncode == -signal.SIGKILL, "the run ended before it could be killed"
    subprocess.run([*command, "--resume"], check=True, capture_output=True)
    expected, resumed = model_tensors(reference), model_tensors(out_dir)
    for key in expected:
        assert torch.equal(expected[key], resumed[key]), key
    steps = [json.loads(line)["step"] for line in metrics.read_text().splitlines()]
    assert steps == [json.loads(line)["step"] for line in (reference / "metrics.jsonl").read_text().splitlines()]


def test_non_finite_loss_is_skipped_and_counted(town, cache_dir, tmp_path, monkeypatch):
    real_ap_loss = trainer.ap_loss
    calls = []

    def poisoned(similarities, labels, bins, adaptive_range):
        calls.append(1)
        loss = real_ap_loss(similarities, labels, bins=bins, adaptive_range=adaptive_range)
        return loss * float("nan") if len(calls) == 3 else loss

    monkeypatch.setattr(trainer, "ap_loss", poisoned)
    config = load_config("tiny.yaml", tiny_overrides(town, tmp_path, cache_dir, epochs=1))
    result = trainer.train(config, progress=False)
    assert result.skipped_steps == 1
    assert all(torch.isfinite(v).all() for v in model_tensors(tmp_path).values())
    skipped = [json.loads(line) for line in result.metrics_path.read_text().splitlines() if '"skipped": true' in line]
    assert [r["step"] for r in skipped] == [3]


def test_bf16_steps_follow_the_fp32_losses(uninterrupted, town, cache_dir, tmp_path):
    _, fp32_dir = uninterrupted
    config = load_config("tiny.yaml", tiny_overrides(town, tmp_path, cache_dir, epochs=3, precision="bf16"))
    result = trainer.train(config, progress=False)

    def step_losses(metrics_path):
        return [json.loads(line)["loss"] for line in metrics_path.read_text().splitlines() if '"kind": "step"' in line]

    fp32, bf16 = step_losses(fp32_dir / "metrics.jsonl"), step_losses(result.metrics_path)
    assert result.skipped_steps == 0 and len(bf16) == len(fp32) == 12
    # the same draws and weights at step 1; after that, bf16 rounding moves the weights a little
    assert abs(bf16[0] - fp32[0]) < 0.02
    np.testing.assert_allclose(bf16, fp32, atol=0.1)
    assert all(torch.isfinite(v).all() for v in model_tensors(tmp_path).values())


def test_feature_cache_is_reused_and_invalidated_by_resolution(town, cache_dir, tmp_path, monkeypatch):
    from supergf.features.sift import SIFT

    calls = []
    original = SIFT.extract
    monkeypatch.setattr(SIFT, "extract", lambda self, images, **kw: calls.append(1) or original(self, images, **kw))
    config = load_config("tiny.yaml", tiny_overrides(town, tmp_path / "a", cache_dir, epochs=1))
    trainer.train(config, progress=False)
    assert calls == []  # the module's earlier runs filled this cache
    other = load_config("tiny.yaml", tiny_overrides(town, tmp_path / "b", cache_dir, epochs=1, resolution="[96, 72]"))
    trainer.train(other, progress=False)
    assert len(calls) == 40  # every image again, at the new resolution


@pytest.mark.skipif(sys.platform != "linux", reason="torchrun with gloo is exercised on Linux")
def test_torchrun_two_processes_match_one(uninterrupted, town, cache_dir, tmp_path):
    _, reference = uninterrupted
    out_dir = tmp_path / "ddp"
    torchrun = os.path.join(os.path.dirname(sys.executable), "torchrun")
    subprocess.run(
        [torchrun, "--nproc_per_node=2", "--master_port=29533", "-m", "supergf", "train", "--config", "tiny.yaml",
         "--no-progress", *tiny_overrides(town, out_dir, cache_dir, epochs=3)],
        check=True, capture_output=True, env={**os.environ, "OMP_NUM_THREADS": "1"},
    )
    expected, distributed = model_tensors(reference), model_tensors(out_dir)
    for key in expected:
        torch.testing.assert_close(distributed[key], expected[key], atol=2e-3, rtol=0)


def test_a_token_centring_head_takes_a_plain_file_and_fits_its_means_without_a_step(town, cache_dir, tmp_path):
    body = "{dim: 64, heads: 2, mlp_dim: 128, out_dim: 64, token_centring: 0}"
    plain = trainer.train(load_config("tiny.yaml", tiny_overrides(town, tmp_path / "plain", cache_dir, epochs=0)
                                      + [f"head_overrides={body}"]), progress=False)
    centred_head = body.replace("token_centring: 0", "token_centring: 0.5")
    config = load_config("tiny.yaml", tiny_overrides(town, tmp_path / "centred", cache_dir, epochs=0,
                                                     whitening="closed-form", init_weights=plain.best_path)
                         + [f"head_overrides={centred_head}"])
    result = trainer.train(config, progress=False)
    head, start = GlobalHead.from_pretrained(result.best_path), GlobalHead.from_pretrained(plain.best_path)
    assert torch.equal(head.tokenizer.weight, start.tokenizer.weight)
    features = trainer._cached_features(config, open_training_data(config), 0, 1, False)
    sample = trainer._whitening_batches(start, features, config.seed, images=config.whitening_images)
    responses = torch.cat([start.tokenizer(batch).mean(dim=(2, 3)) for batch in sample])
    torch.testing.assert_close(head.token_means.float(), responses.mean(dim=0), atol=2e-3, rtol=2e-3)  # fp16 file


def test_a_slots_readout_is_fitted_on_a_trained_clustering_without_a_step(town, cache_dir, tmp_path):
    body = "{dim: 64, heads: 2, mlp_dim: 128, out_dim: 64, slots: 16}"
    gem = load_config("tiny.yaml", tiny_overrides(town, tmp_path / "gem", cache_dir, preset="supergf-sparse-sift",
                                                  epochs=0) + [f"head_overrides={body}"])
    gem_result = trainer.train(gem, progress=False)
    slots_overrides = tiny_overrides(town, tmp_path / "slots", cache_dir, preset="supergf-sparse-sift", epochs=0,
                                     whitening="closed-form", init_weights=gem_result.best_path)
    slots_head = "{dim: 64, heads: 2, mlp_dim: 128, out_dim: 64, slots: 16, readout: slots, slot_dim: 8}"
    result = trainer.train(load_config("tiny.yaml", slots_overrides + [f"head_overrides={slots_head}"]), progress=False)
    head, start = GlobalHead.from_pretrained(result.best_path), GlobalHead.from_pretrained(gem_result.best_path)
    assert head.config["readout"] == "slots" and not hasattr(head, "encoder")
    for name, tensor in start.clustering.state_dict().items():
        assert torch.equal(head.clustering.state_dict()[name], tensor)
    weight = head.whitening.linear.weight
    assert weight.shape == (64, 16 * 8) and not torch.allclose(weight, torch.eye(64, 128))
    with pytest.raises(ConfigError, match="epochs: 0"):
        load_config("tiny.yaml", slots_overrides + [f"head_overrides={slots_head}", "epochs=1"])
    other = "{dim: 32, heads: 2, mlp_dim: 128, out_dim: 64, slots: 16, readout: slots}"
    with pytest.raises(ModelFileError, match="init_weights"):
        trainer.train(load_config("tiny.yaml", slots_overrides + [f"head_overrides={other}",
                                                                  f"out_dir={tmp_path / 'other'}"]), progress=False)
