"""The paper's three tables on a rendered town (Tables 1-3 in form): single-pass retrieval,
two-stage retrieval (homography re-ranking), and hierarchical localization, by query condition.

Every method runs the real stages on the town's images: extraction (local features and the global
descriptor; the head reads the images at its preset's resolution), retrieval, matching,
re-ranking, the reference map triangulated from the database's known poses, and localization.
Artifacts land under `work_dir/<method>/`; the map is built once per frontend and matcher and
shared by the methods that use them. Each method runs with the run's settings (`RunConfig`,
default `TOWN_CONFIG`), its frontend, preset, weights and matcher its own (`method_config`).
"""

from __future__ import annotations

import hashlib
import json
import logging
import os
import re
import shutil
from dataclasses import asdict, dataclass, field
from pathlib import Path


from supergf.data.readers import open_dataset
from supergf.eval.localization import evaluate_poses, read_log, rejection_table
from supergf.eval.vpr import conditions, ranked_indices, recall_by_condition
from supergf.features.extract import ExtractSettings, extract_features, frontend_precision, load_global
from supergf.io.h5 import ProducerMismatchError
from supergf.io.images import write_image_list
from supergf.io.text import read_pairs, read_poses, write_cameras
from supergf.localization.localize import log_path_for
from supergf.pipeline.steps import localize_retrieved, map_from_poses, retrieve_pairs, two_stage
from supergf.matching import NETWORK_MATCHERS
from supergf.matching.match import MatchSettings, match_features
from supergf.pipeline.config import RunConfig
from supergf.pipeline.run import Run
from supergf.precision import resolve_precision
from supergf.models.registry import get_preset
from supergf.retrieval.pairs import covisible_pairs

log = logging.getLogger(__name__)
POSE_THRESHOLDS = ((0.25, 2.0), (0.5, 5.0), (5.0, 10.0))  # RobotCar Seasons' (m, deg), as in Table 3
# the town's settings: the run's, with the local features (matching, re-ranking, the map) of the
# paper's 640 px images and 1024 keypoints
TOWN_CONFIG = RunConfig.of(max_keypoints=1024, resize_max=640)


@dataclass(frozen=True)
class Method:
    """One row of the tables: a frontend, a global preset (with optional weights), a matcher."""

    name: str
    frontend: str
    global_preset: str
    matcher: str = "nn-mutual"
    global_weights: str | None = None


@dataclass
class MethodResult:
    name: str
    single_pass: dict[str, dict[int, float]] = field(default_factory=dict)  # condition -> {k: recall %}
    two_stage: dict[str, dict[int, float]] = field(default_factory=dict)
    localization: dict[str, dict[str, float]] = field(default_factory=dict)  # condition -> {"0.25m,2deg": %}
    rejection: dict[str, dict] = field(default_factory=dict)  # condition -> `rejection_table`
    work_dir: str = ""
    config: dict[str, dict] = field(default_factory=dict)  # the settings it ran with, {section: {key: value}}


def evaluate_town(
    town_dir: str | os.PathLike,
    work_dir: str | os.PathLike,
    methods: list[Method],
    config: RunConfig = TOWN_CONFIG,
    *,
    rerank_top: int = 25,
    positive_dist: float | None = None,
    progress: bool = True,
) -> list[MethodResult]:
    """Run every method on the town at `town_dir` (from `supergf synth`) and score it.

    config: the settings of every method (`method_config`): `retrieval.top_k` database images
    matched per query for localization (the paper's top-n); `extract.max_keypoints` and
    `extract.resize_max` the local features' (matching, re-ranking and the map; 640 px is the
    paper's image size; the global head reads its own pass at its preset's resolution);
    `mapping.neighbours` the database images each one is matched with to triangulate the map (its
    nearest camera centres among those looking the same way, `covisible_pairs`); `extract.precision`
    and `match.precision` the networks' (XFeat, the SuperGF heads, the LightGlue matchers;
    `supergf.precision`; bf16 work goes into folders named `-bf16`); `localize` the poses'.
    rerank_top: candidates re-ranked by homography inliers (the paper uses 100 on large databases).
    positive_dist: metres for a retrieval to count as correct (default: the reader's, 25 m).
    """
    town = Path(town_dir)
    dataset = open_dataset(town, format="synthetic")
    work = Path(work_dir)
    work.mkdir(parents=True, exist_ok=True)
    image_list = write_image_list(work / "images-all.txt", [d.name for d in dataset.database + dataset.queries])
    results = []
    for method in methods:
        log.info("evaluating %s", method.name)
        results.append(_evaluate_method(method, method_config(config, method), dataset, town, work, image_list,
                                        rerank_top=rerank_top, positive_dist=positive_dist, progress=progress))
    (work / "results.json").write_text(json.dumps([asdict(r) for r in results], indent=2))
    return results


def method_config(config: RunConfig, method: Method) -> RunConfig:
    """`config` with the method's frontend, global preset, weights and matcher."""
    return config.replaced(
        config.extract.with_overrides(frontend=method.frontend, global_preset=method.global_preset,
                                      global_weights=method.global_weights),
        config.match.with_overrides(matcher=method.matcher),
    )


def local_dir(work: Path, method: Method, resize_max: int, max_keypoints: int, precision: str = "auto") -> Path:
    """Local features, matches and map of one frontend at one size, keypoint budget, upscaling
    (the side small images are upscaled to follows the method's preset) and precision."""
    upscale = get_preset(method.global_preset).upscale_side
    return work / (f"local-{method.frontend}-{resize_max}px-{max_keypoints}kp" + (f"-up{upscale}" if upscale else "")
                   + _precision_tag(precision))


def method_dir(work: Path, method: Method, precision: str = "auto") -> Path:
    """A method's own artifacts, named by its preset, weights file and precision. Descriptors made
    another way (the package's weights changed since) are caught by the file's producer and rebuilt."""
    weights = Path(method.global_weights) if method.global_weights else None
    stamp = [method.global_preset, str(weights.resolve()), weights.stat().st_mtime_ns] if weights else [method.global_preset]
    key = hashlib.sha1(json.dumps(stamp).encode()).hexdigest()[:8]
    return work / f"{re.sub(r'[^A-Za-z0-9._-]+', '_', method.name)}-{key}{_precision_tag(precision)}"


def local_precision(extract: ExtractSettings) -> str:
    """The precision the local features of `extract` are computed in (`frontend_precision`: fp32
    for a head that reads fp32 features, such as GeM), which names their folder: methods whose
    features differ in it never share, and so never replace, each other's features and matches."""
    return frontend_precision(extract, load_global(extract))


def _precision_tag(precision: str) -> str:
    """"-bf16" in the names of the folders made in bf16, "" in fp32 (the folders made before the setting)."""
    return "" if resolve_precision(precision) == "fp32" else f"-{resolve_precision(precision)}"


def _evaluate_method(method, config: RunConfig, dataset, town, work, image_list, *, rerank_top, positive_dist,
                     progress) -> MethodResult:
    extract, match_settings = config.extract, config.match
    local = local_dir(work, method, extract.resize_max, extract.max_keypoints, local_precision(extract))
    own = method_dir(work, method, extract.precision)
    own.mkdir(parents=True, exist_ok=True)
    features = local / "features.h5"
    extraction = replacing_stale_artifacts(lambda: extract_features(
        town / "images", features, extract, image_list=image_list, global_out=own / "global.h5", progress=progress,
    ), {features: local, own / "global.h5": own})
    if extraction.failed:
        raise RuntimeError(f"{town / 'images'}: could not read {sorted(extraction.failed)[:3]}")
    top_k = config.retrieval.top_k
    depth = max(top_k, rerank_top)
    pairs = retrieve_pairs(own / "global.h5", own / "global.h5", own / "pairs-retrieved.txt",
                           query_names=[q.name for q in dataset.queries], db_names=[d.name for d in dataset.database],
                           top_k=depth, index=config.retrieval.index)
    matches = local / f"matches-{match_tag(match_settings)}.h5"
    reranked = two_stage(pairs, features, matches, own / "pairs-reranked.txt", top=rerank_top,
                         match_settings=match_settings, match=match_replacing_stale,
                         progress=progress)
    result = MethodResult(method.name, work_dir=str(own), config=config.to_dict())
    result.single_pass = _recall_by_condition(dataset, pairs, depth, positive_dist)
    result.two_stage = _recall_by_condition(dataset, reranked, depth, positive_dist)
    model = _reference_map(dataset, town, local, features, config, progress)
    poses = localize_retrieved(model, _query_cameras(dataset, own), features, pairs, matches, own / "poses.txt",
                               top_k=top_k, match_settings=match_settings, localize_settings=config.localize,
                               match=match_replacing_stale, progress=progress)
    result.localization = _pose_recall_by_condition(dataset, poses)
    result.rejection = _rejection_by_condition(dataset, poses)
    return result


def replacing_stale_artifacts(make, derived: dict[Path, Path]):
    """make(), after removing any artifact it refuses as made another way (other weights, other
    features, an older supergf) together with what derives from it (derived: artifact -> the file
    itself or the folder of everything derived from it, e.g. matches and the map). The work folder
    is the evaluator's own cache, so it is rebuilt instead of stopping the run the way a user's
    `extract` or `match` stops."""
    for _ in range(len(derived)):
        try:
            return make()
        except ProducerMismatchError as err:
            stale = derived[err.path]
            log.warning("%s was made another way; recomputing %s", err.path, stale)
            if stale.is_dir():
                shutil.rmtree(stale)
                stale.mkdir(parents=True)
            else:
                stale.unlink()
    return make()


def match_replacing_stale(pairs: Path, features: Path, matches: Path, settings: MatchSettings | None = None,
                          **options) -> Path:
    """`match_features`, recomputing a matches file made from other features (the pipeline layer's `match`)."""
    return replacing_stale_artifacts(lambda: match_features(pairs, features, matches, settings, **options),
                                     {matches: matches})


def match_tag(settings: MatchSettings) -> str:
    """The matcher's name in the file names of its matches and map, with its precision where not fp32."""
    precision = resolve_precision(settings.precision) if settings.matcher in NETWORK_MATCHERS else "fp32"
    return settings.matcher + ("" if precision == "fp32" else f"-{precision}")


def _reference_map(dataset, town, local_dir, features, config: RunConfig, progress) -> Path:
    """The map of the database's known poses, reused when complete, of the same pairs and made with
    the same `match` and `mapping` settings (recorded in its run.json); else (re)built."""
    tag = match_tag(config.match)
    model_dir = local_dir / f"model-{tag}"
    neighbours = config.mapping.neighbours
    pairs = covisible_pairs({d.name: d.pose for d in dataset.database}, num_neighbours=neighbours)
    db_pairs = local_dir / "pairs-db.txt"
    made_with = [config.match, config.mapping]
    if (model_dir / "points3D.bin").exists() and db_pairs.exists() and read_pairs(db_pairs) == pairs:
        changed = stale_keys(model_dir, made_with)  # points3D.bin is written last: a complete model
        if not changed:
            return model_dir
        log.warning("%s was made with other settings (%s); rebuilding it", model_dir, ", ".join(changed))
    model = map_from_poses(features, town / "db_poses.txt", town / "db_with_intrinsics.txt", pairs_path=db_pairs,
                           matches_path=local_dir / f"matches-db-{tag}.h5", model_dir=model_dir,
                           match_settings=config.match, neighbours=neighbours, match=match_replacing_stale,
                           progress=progress)
    Run.open(model).recorded(made_with, {}, refuse_changes=False)
    return model


def stale_keys(folder: Path, sections: list) -> list[str]:
    """The keys of `sections` (`Settings`) whose values differ from those the folder's run.json
    records; a section it does not record (a folder of an older supergf) is named whole."""
    run = Run.open(folder)
    return [key for settings in sections
            for key in (settings.differing_keys(getattr(run.config, settings.section))
                        if settings.section in run.sections else [settings.section])]


def _query_cameras(dataset, method_dir: Path) -> Path:
    return write_cameras(method_dir / "queries.txt", {q.name: q.camera for q in dataset.queries})


def _recall_by_condition(dataset, pairs_path: Path, depth: int, positive_dist) -> dict[str, dict[int, float]]:
    query_names = [q.name for q in dataset.queries]
    ranked = ranked_indices(read_pairs(pairs_path), query_names, [d.name for d in dataset.database], depth)
    return recall_by_condition(dataset, ranked, dataset.all_positives(dist=positive_dist))


def _pose_recall_by_condition(dataset, poses_path: Path) -> dict[str, dict[str, float]]:
    estimated = _written_poses(poses_path)
    out = {}
    for condition, truth in _truth_by_condition(dataset).items():
        scores = evaluate_poses(estimated, truth, POSE_THRESHOLDS)
        out[condition] = {k: 100.0 * v for k, v in scores["recall"].items()}
    return out


def _rejection_by_condition(dataset, poses_path: Path) -> dict[str, dict]:
    """`rejection_table` of each condition, from the localize log beside the poses."""
    records, estimated = read_log(log_path_for(poses_path)), _written_poses(poses_path)
    return {condition: rejection_table(records, estimated, truth)
            for condition, truth in _truth_by_condition(dataset).items()}


def _written_poses(poses_path: Path):
    return read_poses(poses_path) if Path(poses_path).stat().st_size else {}


def _truth_by_condition(dataset) -> dict[str, dict]:
    """{condition: {query name: ground-truth pose}}."""
    return {c: {dataset.queries[i].name: dataset.queries[i].pose for i in idx} for c, idx in conditions(dataset).items()}


def results_json(results: list[MethodResult]) -> str:
    """The results as JSON (`results_from_json` reads them back)."""
    return json.dumps([{k: v for k, v in asdict(r).items() if k != "work_dir"} for r in results], indent=2) + "\n"


def results_from_json(values: list[dict]) -> list[MethodResult]:
    def by_k(table: dict) -> dict:
        return {condition: {int(k): v for k, v in recall.items()} for condition, recall in table.items()}

    return [MethodResult(r["name"], by_k(r["single_pass"]), by_k(r["two_stage"]), r["localization"], r.get("rejection", {}))
            for r in values]


def markdown_tables(results: list[MethodResult]) -> str:
    """The three tables as Markdown, conditions as column groups (the paper's layout)."""
    conds = list(results[0].single_pass) if results else []
    parts = []
    for title, attribute, keys, label in [
        ("Single-pass retrieval (recall %, paper Table 1)", "single_pass", (1, 5, 10), "R@{}"),
        ("Two-stage retrieval: homography re-ranking (recall %, paper Table 2)", "two_stage", (1, 5, 10), "R@{}"),
        ("Localization (recall % at 0.25 m/2°, 0.5 m/5°, 5 m/10°, paper Table 3)", "localization", None, "{}"),
    ]:
        header = ["method"] + [c for c in conds]
        lines = [f"### {title}", "", "| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
        for r in results:
            table = getattr(r, attribute)
            cells = []
            for c in conds:
                values = table[c]
                chosen = keys if keys is not None else list(values)
                cells.append(" / ".join(f"{values[k]:.1f}" for k in chosen))
            lines.append("| " + " | ".join([r.name, *cells]) + " |")
        if keys is not None:
            lines.append(f"\nEach cell: {' / '.join(label.format(k) for k in keys)}.")
        parts.append("\n".join(lines))
    return "\n\n".join(parts) + "\n"
