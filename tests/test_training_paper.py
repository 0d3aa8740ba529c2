"""The trainer takes resolution and keypoint budget from the preset; scripts/train-paper.sh end to end."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from supergf.data.synthetic import render_town
from supergf.data.synthetic.photo_views import render_photo_views
from supergf.eval.real import training_photos
from supergf.models.global_model import load_global_model
from supergf.models.registry import get_preset
from supergf.training.config import STAGE_OVERRIDES, ConfigError, load_config, shipped_configs

SCRIPT = Path(__file__).resolve().parents[1] / "scripts" / "train-paper.sh"


def test_resolution_and_keypoints_come_from_the_preset():
    config = load_config("supergf-sparse-xfeat-paper-sized.yaml")
    assert config.resolution == (640, 480) == get_preset("supergf-sparse-xfeat-paper-sized").resolution
    assert config.max_keypoints == 2048
    cpu = load_config("supergf-sparse-xfeat.yaml", ["resolution=null", "max_keypoints=null"])
    assert cpu.resolution == (320, 240) and cpu.max_keypoints == 512


def test_every_shipped_config_trains_at_its_preset_resolution():
    for name in shipped_configs():
        config = load_config(name)
        if not set(config.head_overrides) - STAGE_OVERRIDES:
            assert config.resolution == get_preset(config.preset).resolution, name


def test_a_stage_of_the_preset_head_is_held_to_its_resolution():
    with pytest.raises(ConfigError, match="reads images at 320x240"):
        load_config("supergf-sparse-xfeat.yaml", ["resolution=[640, 480]"])
    with pytest.raises(ConfigError, match="reads images at 640x480"):
        load_config("supergf-sparse-xfeat-paper-sized-photos.yaml", ["resolution=[320, 240]"])


def test_a_fractional_keypoint_budget_is_refused():
    with pytest.raises(ConfigError, match="max_keypoints"):
        load_config("supergf-sparse-xfeat-paper-sized.yaml", ["max_keypoints=2.5"])


def test_another_resolution_is_refused_for_the_preset_architecture():
    with pytest.raises(ConfigError, match="reads images at 640x480"):
        load_config("supergf-dense-xfeat-paper-sized.yaml", ["resolution=[320, 240]"])


def test_another_resolution_is_accepted_for_another_architecture():
    config = load_config("supergf-dense-xfeat-paper-sized.yaml", ["resolution=[160, 120]", "head_overrides={dim: 64}"])
    assert config.resolution == (160, 120)


def test_an_unknown_preset_is_a_config_error():
    with pytest.raises(ConfigError, match="unknown preset"):
        load_config("tiny.yaml", ["preset=supergf-nothing"])


@pytest.mark.slow
@pytest.mark.shared
def test_train_paper_script_runs_its_three_stages_on_a_tiny_town(tmp_path, weights_dir, corridor_dir, textures_dir):
    """The script as shipped, on a tiny town (its 160x120 images stay that size at the paper's
    640x480: never upscaled), views of three photographs and one real check, a few steps."""
    town = render_town("town-tiny", tmp_path / "town", seed=3)
    views = render_photo_views(training_photos(textures_dir)[:3], tmp_path / "views", query_views=2, size=(160, 120))
    shared = tmp_path / "shared"
    (shared / "data").mkdir(parents=True)
    os.symlink(corridor_dir, shared / "data" / "corridor")
    os.symlink(textures_dir, shared / "textures")
    env = {**os.environ, "TOWN": str(town), "VAL_TOWN": str(town), "VIEWS": str(views), "SHARED": str(shared),
           "REAL_CHECKS": "corridor-tiny", "PATH": f"{Path(sys.executable).parent}:{os.environ['PATH']}"}
    steps = ["epochs=1", "steps_per_epoch=2", "queries_per_step=2", "negatives=1", "soft_negatives=1",
             "max_keypoints=128", "threads=1", "query_weights={}"]
    result = subprocess.run(["bash", str(SCRIPT), str(tmp_path / "out"), *steps], env=env,
                            capture_output=True, text=True, timeout=1800)
    assert result.returncode == 0, result.stderr[-3000:]
    for preset, last in (("supergf-sparse-xfeat-paper-sized", "slots"), ("supergf-dense-xfeat-paper-sized", "whiten")):
        first, photos, final = (tmp_path / "out" / f"train-{preset}{stage}" for stage in ("", "-photos", f"-{last}"))
        for run, steps_taken in ((first, 2), (photos, 2), (final, 0)):
            metrics = [json.loads(line) for line in (run / "metrics.jsonl").read_text().splitlines()]
            assert sum(m["kind"] == "step" for m in metrics) == steps_taken, run
        head = load_global_model(preset, weights=final / "best.safetensors").head
        if last == "slots":
            assert head.config["readout"] == "slots"
        else:
            assert head.token_means.abs().max() > 0  # fitted by the last stage
        real = (tmp_path / "out" / f"real-{preset}" / "real.txt").read_text()
        assert preset in real and "corridor-tiny" in real
        assert (tmp_path / "out" / f"val-{preset}" / "recall.json").is_file()
    caches = sorted(path.name.split("-")[1] for path in (tmp_path / "out" / "cache").glob("*.h5"))
    assert caches == ["dense", "dense", "sparse", "sparse"]  # the town, and the town beside the views
    assert not list((tmp_path / "out").glob("train-*/cache"))
    shutil.rmtree(tmp_path / "out")


def test_the_paper_sized_stages_with_gradient_steps_train_in_bf16():
    for name in shipped_configs():
        config = load_config(name)
        if "paper-sized" in name:
            assert config.precision == ("bf16" if config.epochs else "fp32"), name
