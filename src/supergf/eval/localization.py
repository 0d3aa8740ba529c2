"""Pose evaluation: recall and precision at (position, rotation) thresholds and median errors.

Recall: of the ground-truth queries, the share localized within a threshold (failed, rejected or
missing queries count as misses). Precision: of the poses written, the share within it. Medians are
over the written poses (their number is reported next to them). With the localize log next to the
poses file, the rejected queries are counted and a precision-recall curve over the confidence can
be drawn.
"""

from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np

from supergf.data.readers.strecha import read_strecha_camera
from supergf.errors import SupergfError
from supergf.eval.alignment import DEFAULT_MAX_ERROR, AlignmentError, Similarity, align_poses
from supergf.geometry import pose_error, qvec_to_rotmat, rotmat_to_qvec
from supergf.io.text import Camera, read_poses
from supergf.localization.localize import log_path_for
from supergf.localization.verify import DEFAULT_MIN_CONFIDENCE

DEFAULT_THRESHOLDS = ((0.25, 2.0), (0.5, 5.0), (5.0, 10.0))

Poses = dict[str, tuple[np.ndarray, np.ndarray]]


class EvaluationError(SupergfError, ValueError):
    pass


def evaluate_poses(
    poses: Poses, ground_truth: Poses, thresholds: tuple[tuple[float, float], ...] = DEFAULT_THRESHOLDS
) -> dict:
    """Recall of the ground-truth queries and precision of the poses at each (metres, degrees)
    threshold, and median errors.

    poses, ground_truth: {name: (R, t)} world-to-camera. Returns a JSON-ready dict with
    `recall` {"0.25m,2deg": fraction}, `precision` (same keys; NaN when nothing was localized),
    `median_position_error`, `median_rotation_error_deg` (NaN when nothing was localized),
    `num_queries`, `num_localized` and per-query `errors`.
    """
    if not ground_truth:
        raise ValueError("evaluate_poses: the ground truth has no queries")
    errors = {name: pose_error(*poses[name], *gt) for name, gt in ground_truth.items() if name in poses}
    table = np.array(list(errors.values()), dtype=np.float64).reshape(-1, 2)
    within = {threshold_key(dist, angle): int(np.sum(_within(table, dist, angle))) for dist, angle in thresholds}
    return {
        "recall": {key: count / len(ground_truth) for key, count in within.items()},
        "precision": {key: count / len(table) if len(table) else float("nan") for key, count in within.items()},
        "median_position_error": float(np.median(table[:, 0])) if len(table) else float("nan"),
        "median_rotation_error_deg": float(np.median(table[:, 1])) if len(table) else float("nan"),
        "num_queries": len(ground_truth),
        "num_localized": len(errors),
        "errors": {name: {"position": e[0], "rotation_deg": e[1]} for name, e in errors.items()},
    }


def threshold_key(metres: float, degrees: float) -> str:
    return f"{metres:g}m,{degrees:g}deg"


def _within(errors: np.ndarray, metres: float, degrees: float) -> np.ndarray:
    """(N,) bool: the rows of (N, 2) (position, rotation) errors within the threshold."""
    return (errors[:, 0] <= metres) & (errors[:, 1] <= degrees)


def evaluate_pose_files(
    poses_path: str | os.PathLike,
    gt_path: str | os.PathLike,
    *,
    thresholds: tuple[tuple[float, float], ...] = DEFAULT_THRESHOLDS,
    out_path: str | os.PathLike | None = None,
    curve_path: str | os.PathLike | None = None,
    align_path: str | os.PathLike | None = None,
    align_gt_path: str | os.PathLike | None = None,
    align_max_error: float = DEFAULT_MAX_ERROR,
) -> dict:
    """`evaluate_poses` on two poses files. With the localize log next to the poses file
    (`poses.log.jsonl`), `num_rejected` counts the ground-truth queries rejected below the minimum
    confidence and `curve_path` (a PNG) gets the precision-recall curve over the confidence. The
    result is also written as JSON to out_path if given.

    align_path, align_gt_path: poses of the database images in the frame of the map the queries
    were localized in (an SfM model's `db-poses.txt`) and in the ground truth's: the poses are
    first taken to the ground truth's frame by the similarity `align_poses` fits from the first to
    the second; `result["alignment"]` describes it."""
    ground_truth, poses = read_poses(gt_path), read_poses(poses_path)
    alignment = None
    if align_path is not None:
        if align_gt_path is None:
            raise AlignmentError(f"{align_path}: aligning needs the database images' ground truth; give --align-gt")
        alignment = align_poses(read_poses(align_path), read_poses(align_gt_path), max_error=align_max_error,
                                source=str(align_path))
        poses = alignment.apply(poses)
    log_path = log_path_for(poses_path)
    logged = read_log(log_path) if log_path.is_file() else []
    _check_common_names(poses_path, gt_path, [*poses, *(record["name"] for record in logged)], ground_truth)
    result = evaluate_poses(poses, ground_truth, thresholds)
    if alignment is not None:
        result["alignment"] = alignment.summary()
    if log_path.is_file():
        records = [_aligned(record, alignment) for record in logged if record["name"] in ground_truth]
        result["num_rejected"] = sum(record["status"] == "rejected" for record in records)
        if curve_path is not None:
            curves = confidence_curves(records, poses, ground_truth, thresholds)
            plot_confidence_curves(curves, curve_path)
    elif curve_path is not None:
        raise FileNotFoundError(f"{log_path}: no localize log next to {poses_path}; the curve needs its confidences")
    if out_path is not None:
        Path(out_path).write_text(json.dumps(result, indent=2) + "\n")
    return result


def _check_common_names(poses_path, gt_path, names: list[str], ground_truth: Poses) -> None:
    """The poses file (with its log) must name some ground-truth query, or every recall is a 0 that
    says nothing about the poses."""
    if not ground_truth:
        raise EvaluationError(f"{gt_path}: holds no pose; give the ground-truth poses of the queries")
    if not names:
        raise EvaluationError(f"{poses_path}: holds no pose and no localize log names a query; give the poses file "
                              "that `supergf localize` wrote")
    if not set(names) & set(ground_truth):
        raise EvaluationError(
            f"{poses_path}: names no query of {gt_path} (it names e.g. {names[0]!r}, the ground truth "
            f"{next(iter(ground_truth))!r}); name both alike (hloc's localize writes basenames unless "
            "prepend_camera_name=True)"
        )


def _aligned(record: dict, alignment: Similarity | None) -> dict:
    """A log record with its pose (a rejected query's) taken to the ground truth's frame."""
    if alignment is None or "pose" not in record:
        return record
    pose = np.asarray(record["pose"], dtype=np.float64)
    ((R, t),) = alignment.apply({record["name"]: (qvec_to_rotmat(pose[:4]), pose[4:])}).values()
    return {**record, "pose": [*rotmat_to_qvec(R), *t]}


def read_log(log_path: str | os.PathLike) -> list[dict]:
    """The records of a localize log (one JSON object per line)."""
    with open(log_path) as lines:
        return [json.loads(line) for line in lines if line.strip()]


def confidence_curves(records: list[dict], poses: Poses, ground_truth: Poses,
                      thresholds: tuple[tuple[float, float], ...] = DEFAULT_THRESHOLDS) -> dict[str, dict[str, np.ndarray]]:
    """Precision and recall against the ground truth if only the poses of at least each confidence
    were written, for every query with a pose (written or rejected; a rejected one's pose is in its
    log record). Returns {threshold key: {"confidence", "precision", "recall"}}, each (K,) with
    the confidences in decreasing order."""
    posed, errors = posed_records(records, poses, ground_truth)
    order = np.argsort([-r["confidence"] for r in posed], kind="stable")
    confidence = np.array([posed[i]["confidence"] for i in order], dtype=np.float64)
    errors = errors[order]
    written = np.arange(1, len(posed) + 1)
    curves = {}
    for dist, angle in thresholds:
        right = np.cumsum(_within(errors, dist, angle))
        curves[threshold_key(dist, angle)] = {"confidence": confidence, "precision": right / written,
                                              "recall": right / len(ground_truth)}
    return curves


def posed_records(records: list[dict], poses: Poses, ground_truth: Poses) -> tuple[list[dict], np.ndarray]:
    """The log records of the ground-truth queries that have a pose (written, or rejected with the
    pose in the record) and their (N, 2) position and rotation errors."""
    posed = [(r, pose) for r in records if r["name"] in ground_truth and (pose := _pose_of(r, poses)) is not None]
    errors = [pose_error(*pose, *ground_truth[r["name"]]) for r, pose in posed]
    return [r for r, _ in posed], np.array(errors, dtype=np.float64).reshape(-1, 2)


REJECTION_MINIMA = (0.0, DEFAULT_MIN_CONFIDENCE, 0.9)


def rejection_table(records: list[dict], poses: Poses, ground_truth: Poses, *,
                    minima: tuple[float, ...] = REJECTION_MINIMA, threshold: tuple[float, float] = (5.0, 10.0)) -> dict:
    """Precision and recall within `threshold` had only the poses of at least each minimum
    confidence been written (minimum 0: every PnP pose the map verifies), from a localize log's
    records, written and rejected, against the ground truth.

    Returns a JSON-ready dict: `threshold` (its key), `num_queries`, `num_posed` (queries with a PnP
    pose) and `minima`, one row per minimum: `min_confidence`, `written`, `wrong` (written, not
    within the threshold), `rejected_right` (within it, not written), `precision` and `recall` (in
    %, precision NaN when nothing is written) and `wrong_poses` (name, errors, inliers, confidence
    of each wrong written pose)."""
    posed, errors = posed_records(records, poses, ground_truth)
    confidence = np.array([r["confidence"] for r in posed], dtype=np.float64)
    verified = np.array([not _unverified(r) for r in posed], dtype=bool)
    right = _within(errors, *threshold)
    rows = []
    for minimum in minima:
        written = verified & (confidence >= minimum)
        wrong = np.flatnonzero(written & ~right)
        num_right = int(np.sum(written & right))
        rows.append({
            "min_confidence": minimum, "written": int(written.sum()), "wrong": len(wrong),
            "rejected_right": int(np.sum(~written & right)),
            "precision": float(100.0 * num_right / written.sum()) if written.any() else float("nan"),
            "recall": 100.0 * num_right / len(ground_truth),
            "wrong_poses": [{"name": posed[i]["name"], "position": float(errors[i, 0]),
                             "rotation_deg": float(errors[i, 1]), "num_inliers": posed[i].get("num_inliers"),
                             "confidence": posed[i]["confidence"]} for i in wrong],
        })
    return {"threshold": threshold_key(*threshold), "num_queries": len(ground_truth), "num_posed": len(posed),
            "minima": rows}


def _unverified(record: dict) -> bool:
    """Whether the localize stage rejected the pose for its map (too few database images see its
    inliers, `localize._rejection`) rather than for its confidence: no minimum writes it."""
    return record["status"] == "rejected" and not record.get("reason", "confidence").startswith("confidence")


def _pose_of(record: dict, poses: Poses) -> tuple[np.ndarray, np.ndarray] | None:
    """The pose of a log record: from the poses file when written, from the record when rejected."""
    if record["status"] != "rejected":
        return poses.get(record["name"])
    q, t = np.asarray(record["pose"][:4], dtype=np.float64), np.asarray(record["pose"][4:], dtype=np.float64)
    return qvec_to_rotmat(q), t


def plot_confidence_curves(curves: dict[str, dict[str, np.ndarray]], path: str | os.PathLike) -> Path:
    """Precision against recall over the confidence, one line per threshold, the default minimum
    confidence marked; written as a PNG."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    figure, ax = plt.subplots(figsize=(5, 4))
    for key, curve in curves.items():
        (line,) = ax.plot(curve["recall"], curve["precision"], label=key)
        at_default = np.flatnonzero(curve["confidence"] >= DEFAULT_MIN_CONFIDENCE)
        if len(at_default):
            ax.plot(curve["recall"][at_default[-1]], curve["precision"][at_default[-1]], "o", color=line.get_color())
    ax.set_xlabel("recall (share of queries within the threshold)")
    ax.set_ylabel("precision (share of written poses within it)")
    ax.set_title(f"over the confidence; dots: default minimum {DEFAULT_MIN_CONFIDENCE:g}", fontsize=9)
    ax.set_xlim(0, 1)
    ax.set_ylim(0, 1.02)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    figure.tight_layout()
    figure.savefig(path, dpi=120)
    plt.close(figure)
    return Path(path)


def format_table(result: dict) -> str:
    """The recall, the precision and the medians as a plain-text table."""
    lines = [format_alignment(result["alignment"])] if "alignment" in result else []
    lines += [f"{'threshold':>16}  recall  precision"]
    lines += [f"{key:>16}  {value:6.1%}  {result['precision'][key]:9.1%}" for key, value in result["recall"].items()]
    rejected = f" ({result['num_rejected']} rejected below the minimum confidence)" if "num_rejected" in result else ""
    lines.append(
        f"localized {result['num_localized']}/{result['num_queries']}{rejected}; median error "
        f"{result['median_position_error']:.3f} (map units), {result['median_rotation_error_deg']:.2f} deg"
    )
    return "\n".join(lines)


def format_alignment(alignment: dict) -> str:
    return (f"aligned the map to the ground truth with {alignment['num_used']} of {alignment['num_common']} database "
            f"images: scale {alignment['scale']:.4g}, residual RMS {alignment['residual_rms']:.3f}")


def read_strecha_cameras(camera_dir: str | os.PathLike, names: list[str], max_side: int | None = None) -> tuple[dict[str, Camera], Poses]:
    """Cameras (COLMAP's pixel convention) and world-to-camera poses of the Strecha `.camera` files
    `<name>.camera` (`data.readers.strecha.read_strecha_camera`); max_side: the cameras of images
    downscaled to that longer side."""
    cameras, poses = {}, {}
    for name in names:
        cameras[name], R, t = read_strecha_camera(Path(camera_dir) / f"{name}.camera", max_side)
        poses[name] = (R, t)
    return cameras, poses
