"""`supergf demo`: the whole pipeline on a built-in synthetic town, with tables and a report.

Render (or reuse) a town -> one-pass extraction of local features and SuperGF global descriptors
-> retrieval -> homography re-ranking -> reference map from the database's known poses ->
localization -> the paper's three tables -> demo-output/report.html, and the results as JSON in
demo-output/demo.json (`eval-town --json`'s form; docs/results.md's demo tables are generated from it).
"""

from __future__ import annotations

import logging
import os
import time
from pathlib import Path

import numpy as np

from supergf.data.readers import open_dataset
from supergf.data.synthetic import render_town
from supergf.eval.report import map_figure, match_figure, retrieval_examples, write_html
from supergf.eval.town import (TOWN_CONFIG, Method, evaluate_town, local_dir, local_precision, markdown_tables, match_tag,
                               method_config, results_json)
from supergf.errors import SupergfError
from supergf.models.registry import get_preset
from supergf.pipeline.config import RunConfig
from supergf.weights import WeightsError, find_weights

log = logging.getLogger(__name__)
# short settings, as docs/results.md uses on the validation town: the map matches each database
# image with its 5 nearest covisible ones (eval-town: 10)
DEMO_CONFIG = TOWN_CONFIG.with_overrides({"mapping.neighbours": 5})
DEMO_FRONTENDS = {"xfeat": "lighterglue", "sift": "nn-ratio"}  # the frontends the demo runs, with their matcher


def choose_methods(frontend: str) -> tuple[list[Method], list[str]]:
    """The demo's rows for `frontend` (one of DEMO_FRONTENDS): each SuperGF head that is trained
    (the others are said so), and the GeM baseline."""
    if frontend not in DEMO_FRONTENDS:
        raise SupergfError(f"the demo runs {' or '.join(DEMO_FRONTENDS)} features, not {frontend}; fix --frontend")
    matcher = DEMO_FRONTENDS[frontend]
    notes = []
    methods = []
    for kind in ("sparse", "dense"):
        preset = get_preset(f"supergf-{kind}-{frontend}")
        if preset.trained:
            methods.append(Method(f"SuperGF-{kind} ({frontend})", frontend, preset.name, matcher))
        else:
            notes.append(f"{preset.name} has no trained weights in this installation, so its row is left out; "
                         "see docs/models.md for the training status.")
    methods.append(Method(f"GeM ({frontend} dense map)", frontend, f"gem-{frontend}", matcher))
    return methods, notes


def pick_frontend() -> tuple[str, str]:
    """XFeat when its weights can be found or downloaded, else SIFT; with the reason."""
    try:
        find_weights("xfeat.pt")
        return "xfeat", "frontend: XFeat (pretrained weights found)"
    except WeightsError as err:
        return "sift", f"frontend: SIFT, because the XFeat weights could not be found or downloaded ({err})"


def textures_dir() -> Path | None:
    """Real photo textures in $SUPERGF_SHARED_DIR/textures (`make demo` sets it to ../shared when
    that exists), else None: procedural textures."""
    shared = os.environ.get("SUPERGF_SHARED_DIR")
    candidate = Path(shared) / "textures" if shared else None
    return candidate if candidate is not None and (candidate / "index.csv").is_file() else None


def run_demo(out_dir: str | os.PathLike, config: RunConfig | None = None, *, town_preset: str = "town-small",
             seed: int = 0, rerank_top: int = 10, progress: bool = True) -> Path:
    """Run the demo into `out_dir` with the settings of `config` (default: `DEMO_CONFIG` with the
    frontend `pick_frontend` picks; the methods' frontend is `extract.frontend`); returns the
    report's path. The first `rerank_top` candidates are re-ranked (eval-town: 25), the ones
    matched to localize, so each query's pairs are matched once."""
    started = time.perf_counter()
    out = Path(out_dir)
    textures = textures_dir()
    notes = [f"town: {town_preset}, seed {seed}, textures: {textures or 'procedural (no photo textures found)'}"]
    if config is None:
        frontend, reason = pick_frontend()
        config = DEMO_CONFIG.with_overrides({"extract.frontend": frontend})
        notes.append(reason)
    methods, method_notes = choose_methods(config.extract.frontend)
    notes += method_notes
    town = render_town(town_preset, out / "town", seed=seed, textures=textures)
    print("\n".join(notes))
    results = evaluate_town(town, out / "work", methods, config, rerank_top=rerank_top, progress=progress)
    tables = markdown_tables(results)
    print(tables)
    (out / "demo.json").write_text(results_json(results))
    first = method_config(config, methods[0])
    figures = _figures(town, out, methods[0], results[0], first,
                       local_dir(out / "work", methods[0], first.extract.resize_max, first.extract.max_keypoints,
                                 local_precision(first.extract)))
    notes.append(f"total time {time.perf_counter() - started:.0f} s")
    report = write_html(out / "report.html", title="supergf demo", notes=notes, tables_markdown=tables,
                        results=results, figures=figures)
    print(f"report: {report}")
    return report


def _figures(town: Path, out: Path, method: Method, result, config: RunConfig, local: Path) -> list[tuple[str, Path]]:
    from supergf.localization.colmap import load_model

    dataset = open_dataset(town, format="synthetic")
    work = Path(result.work_dir)
    tag = match_tag(config.match)
    matches = local / f"matches-{tag}.h5"
    figures_dir = out / "figures"
    figures_dir.mkdir(parents=True, exist_ok=True)
    figures = [("Retrieval examples (green: correct place, red: wrong)",
                retrieval_examples(dataset, work / "pairs-reranked.txt", figures_dir / "retrieval.png"))]
    pair = _best_night_pair(dataset, work / "pairs-localize.txt", matches)
    if pair is not None:
        figures.append((f"A night query matched to a retrieved database image ({method.matcher}; the pair with the most matches)",
                        match_figure(dataset, *pair, local / "features.h5", matches, figures_dir / "matches.png")))
    figures.append(("Map points with ground-truth and estimated query cameras",
                    map_figure(load_model(local / f"model-{tag}").points3D, dataset, work / "poses.txt",
                               figures_dir / "map.png")))
    return figures


def _best_night_pair(dataset, pairs_path: Path, matches_path: Path) -> tuple[str, str] | None:
    """The night query/database pair (any query when there is no night) with the most matches."""
    from supergf.io.h5 import H5Reader
    from supergf.io.hloc import read_pair_matches
    from supergf.io.text import read_pairs

    night = {q.name for q in dataset.queries if q.flags["condition"] == "night"} or {q.name for q in dataset.queries}
    pairs = [p for p in read_pairs(pairs_path) if p[0] in night]
    if not pairs:
        return None
    with H5Reader(matches_path) as matches:
        counts = [len(read_pair_matches(matches, q, d)) for q, d in pairs]
    return pairs[int(np.argmax(counts))]
