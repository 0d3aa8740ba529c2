"""The demo's HTML report: recall tables and PNG figures (retrieval examples, a day/night match,
the map with ground-truth and estimated query cameras)."""

from __future__ import annotations

import html
from pathlib import Path

import numpy as np

from supergf.eval.town import MethodResult
from supergf.geometry import camera_center
from supergf.io.h5 import H5Reader
from supergf.io.images import read_image
from supergf.io.text import read_pairs, read_poses
from supergf.io.hloc import read_keypoints, read_pair_matches


def _pyplot():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def retrieval_examples(dataset, pairs_path: Path, out_png: Path, *, per_condition: int = 2, top: int = 5,
                       positive_dist: float | None = None) -> Path:
    """Queries (left) and their top retrieved database images, framed green when correct, red when not."""
    plt = _pyplot()
    ranked: dict[str, list[str]] = {}
    for query, db in read_pairs(pairs_path):
        ranked.setdefault(query, []).append(db)
    db_index = {d.name: i for i, d in enumerate(dataset.database)}
    positives = dataset.all_positives(dist=positive_dist)
    by_condition: dict[str, list[int]] = {}
    for i, q in enumerate(dataset.queries):
        by_condition.setdefault(q.flags["condition"], []).append(i)
    rows = [i for indices in by_condition.values() for i in indices[:: max(1, len(indices) // per_condition)][:per_condition]]
    fig, axes = plt.subplots(len(rows), top + 1, figsize=(2.2 * (top + 1), 1.8 * len(rows)), squeeze=False)
    for row, qi in zip(axes, rows):
        query = dataset.queries[qi]
        _show(row[0], read_image(query.path), f"query ({query.flags['condition']})", "black")
        for k, (ax, name) in enumerate(zip(row[1:], ranked.get(query.name, [])[:top])):
            correct = db_index[name] in set(positives[qi].tolist())
            _show(ax, read_image(dataset.image_dir / name), f"top-{k + 1}", "limegreen" if correct else "red")
        for ax in row[1 + len(ranked.get(query.name, [])[:top]):]:
            ax.axis("off")
    fig.tight_layout()
    fig.savefig(out_png, dpi=72)
    plt.close(fig)
    return out_png


def _show(ax, image: np.ndarray, title: str, frame: str) -> None:
    ax.imshow(image)
    ax.set_title(title, fontsize=8)
    ax.set_xticks([])
    ax.set_yticks([])
    for spine in ax.spines.values():
        spine.set_edgecolor(frame)
        spine.set_linewidth(4)


def match_figure(dataset, query_name: str, db_name: str, features_path: Path, matches_path: Path, out_png: Path) -> Path:
    """The matches of one query/database pair drawn side by side (at most 150 lines)."""
    plt = _pyplot()
    items = {i.name: i for i in dataset.database + dataset.queries}
    left, right = read_image(items[query_name].path), read_image(items[db_name].path)
    with H5Reader(features_path) as features, H5Reader(matches_path) as matches:
        kp0, kp1 = read_keypoints(features, query_name), read_keypoints(features, db_name)
        indices = read_pair_matches(matches, query_name, db_name)
    shown = indices[np.linspace(0, len(indices) - 1, min(150, len(indices))).astype(int)] if len(indices) else indices
    canvas = np.concatenate([left, right], axis=1)
    fig, ax = plt.subplots(figsize=(10, 4))
    ax.imshow(canvas)
    offset = left.shape[1]
    for i, j in shown:
        (x0, y0), (x1, y1) = kp0[i], kp1[j]
        ax.plot([x0, x1 + offset], [y0, y1], lw=0.6, color="yellow")
    ax.set_title(f"{query_name} <-> {db_name}: {len(indices)} matches ({len(shown)} drawn)", fontsize=9)
    ax.axis("off")
    fig.tight_layout()
    fig.savefig(out_png, dpi=80)
    plt.close(fig)
    return out_png


def map_figure(model_points: np.ndarray, dataset, poses_path: Path, out_png: Path) -> Path:
    """Top view: the map's 3D points, database cameras, and ground-truth vs estimated query cameras."""
    plt = _pyplot()
    estimated = read_poses(poses_path) if poses_path.stat().st_size else {}
    fig, ax = plt.subplots(figsize=(7, 7))
    if len(model_points):
        ax.scatter(model_points[:, 0], model_points[:, 1], s=0.3, c="gray", alpha=0.4, label="map points")
    db = np.array([camera_center(*d.pose) for d in dataset.database])
    ax.scatter(db[:, 0], db[:, 1], s=4, c="royalblue", label="database cameras")
    truth = np.array([camera_center(*q.pose) for q in dataset.queries])
    ax.scatter(truth[:, 0], truth[:, 1], s=16, facecolors="none", edgecolors="green", label="queries, ground truth")
    found = [(camera_center(*estimated[q.name]), camera_center(*q.pose)) for q in dataset.queries if q.name in estimated]
    if found:
        est = np.array([e for e, _ in found])
        ax.scatter(est[:, 0], est[:, 1], s=10, marker="x", c="red", label="queries, estimated")
        for e, g in found:
            ax.plot([e[0], g[0]], [e[1], g[1]], c="red", lw=0.5)
    # frame the cameras with a margin: far-off triangulated points would otherwise shrink the view
    corners = np.concatenate([db[:, :2], truth[:, :2]])
    low, high = corners.min(axis=0) - 25.0, corners.max(axis=0) + 25.0
    ax.set_xlim(low[0], high[0])
    ax.set_ylim(low[1], high[1])
    ax.set_aspect("equal")
    ax.legend(loc="upper right", fontsize=8)
    ax.set_title(f"map (top view): {len(found)}/{len(dataset.queries)} queries localized", fontsize=10)
    fig.tight_layout()
    fig.savefig(out_png, dpi=80)
    plt.close(fig)
    return out_png


def write_html(out_path: Path, *, title: str, notes: list[str], tables_markdown: str, results: list[MethodResult],
               figures: list[tuple[str, Path]]) -> Path:
    """A self-contained page (figures referenced by relative paths next to it)."""
    parts = [f"<!doctype html><html><head><meta charset='utf-8'><title>{html.escape(title)}</title>",
             "<style>body{font-family:sans-serif;max-width:1100px;margin:auto}table{border-collapse:collapse}"
             "td,th{border:1px solid #999;padding:3px 8px;text-align:right}img{max-width:100%}</style></head><body>",
             f"<h1>{html.escape(title)}</h1>", *(f"<p>{html.escape(n)}</p>" for n in notes)]
    parts.append(_html_tables(results))
    for caption, path in figures:
        parts.append(f"<h2>{html.escape(caption)}</h2><img src='{path.relative_to(out_path.parent)}' alt='{html.escape(caption)}'>")
    parts.append("<h2>Tables as Markdown</h2><pre>" + html.escape(tables_markdown) + "</pre></body></html>")
    out_path.write_text("\n".join(parts))
    return out_path


def _html_tables(results: list[MethodResult]) -> str:
    if not results:
        return ""
    conditions = list(results[0].single_pass)
    blocks = []
    for title, attribute, keys in [("Single-pass retrieval, R@1/5/10 (%)", "single_pass", (1, 5, 10)),
                                   ("Two-stage retrieval, R@1/5/10 (%)", "two_stage", (1, 5, 10)),
                                   ("Localization recall at 0.25 m/2°, 0.5 m/5°, 5 m/10° (%)", "localization", None)]:
        rows = ["<tr><th>method</th>" + "".join(f"<th>{html.escape(c)}</th>" for c in conditions) + "</tr>"]
        for r in results:
            cells = []
            for c in conditions:
                values = getattr(r, attribute)[c]
                chosen = keys if keys is not None else list(values)
                cells.append(" / ".join(f"{values[k]:.1f}" for k in chosen))
            rows.append(f"<tr><td>{html.escape(r.name)}</td>" + "".join(f"<td>{c}</td>" for c in cells) + "</tr>")
        blocks.append(f"<h2>{title}</h2><table>{''.join(rows)}</table>")
    return "\n".join(blocks)
