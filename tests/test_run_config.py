"""RunConfig (every setting of a run, in one place), run.json (the run's settings and artifacts on
disk) and the CLI flags that build them."""

from __future__ import annotations

import json
from dataclasses import fields

import numpy as np
import pytest
from PIL import Image

from supergf.cli.main import main
from supergf.cli.settings import FLAGS
from supergf.pipeline.config import RunConfig, RunConfigError
from supergf.pipeline.run import Run, RunError


def test_overrides_are_section_keys_read_as_yaml():
    config = RunConfig().with_overrides(["extract.max_keypoints=4096", "extract.global_preset=supergf-pair-xfeat",
                                         "extract.global_scales=[1, 1.5]", "retrieval.top_k=3", "extract.fp16=true"])
    assert config.extract.max_keypoints == 4096 and config.extract.global_scales == (1.0, 1.5)
    assert config.retrieval.top_k == 3 and config.extract.fp16 is True
    assert RunConfig().differing_keys(config) == ["extract.max_keypoints", "extract.fp16", "extract.global_preset",
                                                  "extract.global_scales", "retrieval.top_k"]


@pytest.mark.parametrize(("override", "message"), [
    ("extract.max_keypoint=5", r"extract.max_keypoint is not a run setting; extract has \['frontend'"),
    ("features.max_keypoints=5", "'features.max_keypoints' is not a run setting"),
    ("extract.max_keypoints=many", "extract.max_keypoints must be int, got 'many'"),
    ("extract.max_keypoints=true", "extract.max_keypoints must be int, got True"),
    ("extract.max_keypoints=0", "max_keypoints must be at least 1"),
    ("localize.min_confidence=2", "is not a probability"),
    ("localize.max_error_px=-1", "max_error_px must be a positive number"),
    ("localize.min_inliers=0", "min_inliers must be at least 4"),
    ("retrieval.mode=global", "needs extract.global_preset"),
    ("mapping.pairs=nearest", "mapping.pairs must be one of auto, sequential"),
    ("max_keypoints", "is not key=value"),
])
def test_a_bad_override_is_refused_naming_it(override, message):
    with pytest.raises(RunConfigError, match=message):
        RunConfig().with_overrides([override])


def test_of_names_a_key_alone_and_a_shared_key_sets_every_section_of_it():
    keys = [key for section in fields(RunConfig) for key in section.default_factory().keys()]
    assert sorted({key for key in keys if keys.count(key) > 1}) == ["precision"]
    assert RunConfig.of(precision="fp32") == RunConfig().with_overrides({"extract.precision": "fp32",
                                                                          "match.precision": "fp32"})
    assert RunConfig.of(frontend="sift", top_k=5) == RunConfig().with_overrides({"extract.frontend": "sift",
                                                                                  "retrieval.top_k": 5})
    with pytest.raises(RunConfigError, match=r"unknown run setting\(s\) \['topk'\]"):
        RunConfig.of(topk=5)


def test_every_flag_sets_a_run_setting_that_exists():
    defaults = RunConfig()
    for flag in FLAGS:
        section, key = flag.key.split(".")
        assert key in getattr(defaults, section).keys(), flag


def test_run_json_round_trips_and_refuses_other_settings_of_a_resumed_section(tmp_path):
    config = RunConfig.of(frontend="sift", max_keypoints=512, top_k=4)
    run = Run.open(tmp_path).recorded([config.extract, config.retrieval], {"features": tmp_path / "f.h5"})
    loaded = Run.load(tmp_path)
    assert loaded.config.extract == config.extract and loaded.config.retrieval.top_k == 4
    assert loaded.sections == ("extract", "retrieval") and loaded.artifacts == {"features": "f.h5"}
    assert Run.load(tmp_path).config == run.config
    other = RunConfig.of(frontend="sift", max_keypoints=1024, top_k=8)
    with pytest.raises(RunConfigError, match=r"other settings \(extract.max_keypoints=512\); this one has "
                                             r"extract.max_keypoints=1024; write into another folder"):
        loaded.recorded([other.extract], {})
    assert loaded.recorded([other.retrieval], {}).config.retrieval.top_k == 8  # rerun whole: replaced


def test_a_missing_or_damaged_run_json_is_named(tmp_path):
    with pytest.raises(RunError, match="no run.json"):
        Run.load(tmp_path)
    (tmp_path / "run.json").write_text("{not json")
    with pytest.raises(RunError, match="run.json: not a run file"):
        Run.load(tmp_path)
    (tmp_path / "run.json").write_text(json.dumps({"format": "supergf-run", "config": {"extract": {"max_kp": 1}}}))
    with pytest.raises(RunConfigError, match="extract.max_kp is not a run setting"):
        Run.load(tmp_path)
    Run.open(tmp_path / "new").recorded([], {"model": tmp_path / "new" / "model"})
    with pytest.raises(RunError, match="its model .* is gone"):
        Run.load(tmp_path / "new").path("model")
    with pytest.raises(RunError, match="records no map_global"):
        Run.load(tmp_path / "new").path("map_global")


def test_help_names_the_run_setting_of_each_flag(capsys):
    with pytest.raises(SystemExit):
        main(["extract", "--help"])
    text = " ".join(capsys.readouterr().out.split())
    assert "[extract.max_keypoints, default 2048]" in text and "[extract.resize_max, default 1024]" in text
    assert "run settings: extract.frontend, extract.max_keypoints" in text


def test_extract_records_its_settings_and_a_resume_with_others_names_them(tmp_path, capsys):
    images = tmp_path / "images"
    images.mkdir()
    rng = np.random.default_rng(0)
    for i in range(2):
        Image.fromarray(rng.integers(0, 255, (96, 128, 3), dtype=np.uint8)).save(images / f"{i}.png")
    out = tmp_path / "run"
    args = ["extract", "--images", str(images), "--frontend", "sift", "--out", str(out / "f.h5")]
    assert main([*args, "extract.max_keypoints=64"]) == 0
    recorded = Run.load(out)
    assert recorded.config.extract.max_keypoints == 64 and recorded.artifacts["features"] == "f.h5"
    assert main([*args, "--max-keypoints", "128"]) == 2
    assert "(settings that differ: max_keypoints)" in capsys.readouterr().err
    assert Run.load(out).config.extract.max_keypoints == 64  # the refused run recorded nothing


def test_a_pipeline_rerun_with_other_features_is_refused_before_any_work(tmp_path):
    from supergf.pipeline.steps import run_pipeline

    (tmp_path / "q").mkdir()
    Image.fromarray(np.zeros((64, 64, 3), np.uint8)).save(tmp_path / "q" / "a.png")
    (tmp_path / "poses.txt").write_text("a.png 1 0 0 0 0 0 0\n")
    Run.open(tmp_path / "out").recorded([RunConfig.of(max_keypoints=512).extract], {})
    with pytest.raises(RunConfigError, match="extract.max_keypoints=512"):
        run_pipeline(db_dir=tmp_path / "q", db_poses_path=tmp_path / "poses.txt", cameras_path=tmp_path / "c.txt",
                     queries_dir=tmp_path / "q", out_dir=tmp_path / "out", config=RunConfig())
    assert sorted(p.name for p in (tmp_path / "out").iterdir()) == ["run.json"]


@pytest.mark.parametrize(("command", "shown"), [
    ("eval-vpr", ["[extract.global_preset, default None]", "[extract.max_keypoints, default 2048]",
                  "[extract.resize_max, default None]", "[retrieval.index, default flat]",
                  "[match.matcher, default nn-mutual]"]),
    ("eval-real", ["[extract.max_keypoints, default 2048]", "[retrieval.index, default flat]"]),
    ("eval-town", ["[extract.max_keypoints, default 1024]", "[extract.resize_max, default 640]",
                   "[retrieval.top_k, default 10]", "[extract.precision, match.precision, default auto]"]),
    ("demo", ["[extract.frontend, default xfeat]"]),
    ("fit-vlad", ["[extract.global_preset, default vlad-xfeat]", "[extract.max_keypoints, default 2048]"]),
])
def test_each_evaluation_names_its_keys_with_its_own_defaults(command, shown, capsys, monkeypatch):
    monkeypatch.setenv("COLUMNS", "200")  # no word broken at a hyphen
    with pytest.raises(SystemExit):
        main([command, "--help"])
    text = " ".join(capsys.readouterr().out.split())
    for key in shown:
        assert key in text, (command, key)
    assert "section.key=value" in text


class Captured(Exception):
    pass


def capture(monkeypatch, module, name: str) -> dict:
    """Replace `module.name` with a function that keeps its arguments and stops the command."""
    seen = {}

    def keep(*args, **kwargs):
        seen.update(args=args, kwargs=kwargs)
        raise Captured

    monkeypatch.setattr(module, name, keep)
    return seen


def test_flags_and_words_reach_eval_town_and_a_methods_key_is_refused(tmp_path, monkeypatch, capsys):
    from supergf.eval import town

    seen = capture(monkeypatch, town, "evaluate_town")
    args = ["eval-town", "--town", str(tmp_path), "--work", str(tmp_path / "work"),
            "--method", "GeM:sift:gem-sift:nn-ratio"]
    with pytest.raises(Captured):
        main([*args, "--max-keypoints", "256", "mapping.neighbours=4", "localize.min_inliers=20"])
    config = seen["args"][3]
    assert (config.extract.max_keypoints, config.extract.resize_max) == (256, 640)
    assert config.mapping.neighbours == 4 and config.localize.min_inliers == 20
    assert town.method_config(config, seen["args"][2][0]).match.matcher == "nn-ratio"
    assert main([*args, "match.matcher=lightglue"]) == 2
    assert "match.matcher is set by each --method row" in capsys.readouterr().err


def test_words_reach_eval_real_and_the_demo(tmp_path, monkeypatch):
    from supergf.eval import demo, real

    seen = capture(monkeypatch, real, "evaluate_real")
    with pytest.raises(Captured):
        main(["eval-real", "--out", str(tmp_path), "--shared", str(tmp_path), "--max-keypoints", "300",
              "extract.upscale_to=0"])
    config = seen["args"][1]
    assert (config.extract.max_keypoints, config.extract.upscale_to, config.retrieval.index) == (300, 0, "flat")
    seen = capture(monkeypatch, demo, "run_demo")
    with pytest.raises(Captured):
        main(["demo", "--out", str(tmp_path), "--frontend", "sift", "retrieval.top_k=5"])
    config = seen["args"][1]
    assert (config.extract.frontend, config.retrieval.top_k, config.mapping.neighbours) == ("sift", 5, 5)
    with pytest.raises(Captured):
        main(["demo", "--out", str(tmp_path)])
    assert seen["args"][1] is None  # no setting given: the demo's own, XFeat when its weights are found


def test_the_precision_flag_sets_every_networks_precision_and_a_rerun_in_another_is_refused(tmp_path):
    import argparse

    from supergf.cli.settings import add_setting_flags, run_config
    from supergf.pipeline.steps import run_pipeline

    parser = argparse.ArgumentParser()
    add_setting_flags(parser, "--precision")
    config = run_config(parser.parse_args(["--precision", "fp32"]))
    assert (config.extract.precision, config.match.precision) == ("fp32", "fp32")
    assert run_config(parser.parse_args(["--precision", "bf16", "match.precision=fp32"])).match.precision == "fp32"
    (tmp_path / "q").mkdir()
    Image.fromarray(np.zeros((64, 64, 3), np.uint8)).save(tmp_path / "q" / "a.png")
    (tmp_path / "poses.txt").write_text("a.png 1 0 0 0 0 0 0\n")
    Run.open(tmp_path / "out").recorded([RunConfig.of(precision="bf16").extract], {})
    with pytest.raises(RunConfigError, match="other settings \\(extract.precision='bf16'\\)"):
        run_pipeline(db_dir=tmp_path / "q", db_poses_path=tmp_path / "poses.txt", cameras_path=tmp_path / "c.txt",
                     queries_dir=tmp_path / "q", out_dir=tmp_path / "out", config=config)
