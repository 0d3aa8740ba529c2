"""The town evaluator's work folder is its own cache: artifacts made another way are rebuilt."""

from __future__ import annotations

import numpy as np

from supergf.eval.town import replacing_stale_artifacts
from supergf.io.h5 import H5Writer, list_entries, read_entry


def write(path, producer: str, value: float) -> None:
    with H5Writer(path, producer=producer) as writer:
        writer.add("a.jpg", {"global_descriptor": np.full(4, value, dtype=np.float32)})


def test_stale_features_and_descriptors_are_rebuilt_with_what_derives_from_them(tmp_path):
    local, own, other = tmp_path / "local", tmp_path / "own", tmp_path / "other-method"
    for folder in (local, own, other):
        folder.mkdir()
    write(local / "features.h5", "", 0.0)  # an older supergf: no recorded producer
    write(own / "global.h5", "head weights=sha256:old", 0.0)  # the head's weights changed since
    (local / "matches.h5").write_bytes(b"derived from the old features")
    (other / "global.h5").write_bytes(b"another method's artifact")
    calls = []

    def extract():
        calls.append(1)
        write(local / "features.h5", "xfeat", 1.0)
        write(own / "global.h5", "head weights=sha256:new", 1.0)
        return "extracted"

    folders = {local / "features.h5": local, own / "global.h5": own}
    assert replacing_stale_artifacts(extract, folders) == "extracted"
    assert len(calls) == 3  # refused at the features, then at the descriptors, then done
    assert not (local / "matches.h5").exists()
    assert (other / "global.h5").exists()
    assert read_entry(own / "global.h5", "a.jpg")["global_descriptor"][0] == 1.0
    assert list_entries(local / "features.h5") == ["a.jpg"]
    # a second run finds everything current and redoes nothing
    assert replacing_stale_artifacts(extract, folders) == "extracted" and len(calls) == 4


def test_stale_matches_file_alone_is_rebuilt(tmp_path):
    matches, features = tmp_path / "matches.h5", tmp_path / "features.h5"
    write(matches, "nn-mutual on [sift max_keypoints=1024]", 0.0)
    write(features, "sift max_keypoints=512", 0.0)

    def match():
        write(matches, "nn-mutual on [sift max_keypoints=512]", 1.0)
        return "matched"

    assert replacing_stale_artifacts(match, {matches: matches}) == "matched"
    assert read_entry(matches, "a.jpg")["global_descriptor"][0] == 1.0
    assert features.exists()


def test_a_cached_map_names_the_settings_it_was_made_with(tmp_path):
    """The town's map is reused only when its run.json records the same match and mapping settings."""
    from supergf.eval.town import stale_keys
    from supergf.matching.match import MatchSettings
    from supergf.pipeline.config import MappingSettings
    from supergf.pipeline.run import Run

    made_with = [MatchSettings(matcher="nn-ratio"), MappingSettings(neighbours=5)]
    assert stale_keys(tmp_path, made_with) == ["match", "mapping"]  # an older supergf's map: unknown settings
    Run.open(tmp_path).recorded(made_with, {}, refuse_changes=False)
    assert stale_keys(tmp_path, made_with) == []
    assert stale_keys(tmp_path, [MatchSettings(matcher="nn-ratio", ratio=0.9), MappingSettings(neighbours=10)]) == [
        "match.ratio", "mapping.neighbours"]


def test_methods_whose_heads_read_features_of_other_precisions_keep_them_apart(tmp_path):
    """A SuperGF head reads bf16 XFeat features, GeM fp32 ones: their local folders differ, so one
    method's extraction never replaces the features (and matches) another method localized with."""
    from supergf.eval.town import TOWN_CONFIG, Method, local_dir, local_precision, method_config

    config = TOWN_CONFIG.with_overrides({"extract.precision": "bf16", "match.precision": "bf16"})
    sparse = Method("sparse", "xfeat", "supergf-sparse-xfeat", "lighterglue")
    gem = Method("gem", "xfeat", "gem-xfeat", "lighterglue")
    folders = {m.name: local_dir(tmp_path, m, 640, 1024, local_precision(method_config(config, m).extract))
               for m in (sparse, gem)}
    assert folders["sparse"].name.endswith("-bf16") and not folders["gem"].name.endswith("-bf16")
