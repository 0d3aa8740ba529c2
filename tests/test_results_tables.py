"""The docs' result tables are the ones their kept eval JSON generates, and the shipped files still
give the kept figures."""

from __future__ import annotations

import json

import pytest

from supergf.eval.tables import RESULTS_DIR, TableError, documents, render, stale_tables, write_tables
from supergf.models.registry import PRESETS

MARKED = "intro\n<!-- table:eval-real -->\n{body}<!-- /table -->\nafter\n"


def kept(name: str) -> dict:
    return json.loads((RESULTS_DIR / f"{name}.json").read_text())


def test_every_table_in_the_readme_and_docs_is_the_one_its_json_generates():
    assert any("<!-- table:" in path.read_text() for path in documents())
    assert stale_tables() == [], "run scripts/results_tables.py"


def test_a_table_edited_by_hand_is_stale_and_rewritten(tmp_path):
    (tmp_path / "docs").mkdir()
    doc = tmp_path / "docs" / "x.md"
    table = render("eval-real", doc)
    doc.write_text(MARKED.format(body=table.replace("|---", "|-----", 1)))
    assert stale_tables(tmp_path) == ["docs/x.md: eval-real"]
    assert write_tables(tmp_path) == [doc]
    assert doc.read_text() == MARKED.format(body=table) and stale_tables(tmp_path) == []


def test_an_unknown_table_names_the_file_and_the_fix(tmp_path):
    (tmp_path / "README.md").write_text("<!-- table:nothing -->\n<!-- /table -->\n")
    with pytest.raises(TableError, match=r"README.md: unknown table marker 'nothing'; use one of"):
        stale_tables(tmp_path)


def test_the_registry_figures_are_the_kept_eval_real_r1():
    recall = kept("eval-real")["recall"]
    for name, per_check in recall.items():
        weights = PRESETS[name].weights
        if weights:
            figures = weights.provenance.figures["eval_real"]
            assert figures == {check: round(r["R@1"], 1) for check, r in per_check.items()}, name


@pytest.mark.slow
@pytest.mark.shared
@pytest.mark.parametrize("preset", sorted(kept("eval-real")["recall"]))
def test_a_shipped_preset_keeps_its_real_image_r1(tmp_path, corridor_dir, weights_dir, preset):
    """Every R@1 of the kept eval-real JSON, measured again, within 1 point (about 5 min a preset)."""
    from supergf.eval.real import evaluate_real

    kept_recall = kept("eval-real")["recall"][preset]
    path = evaluate_real(tmp_path, shared_dir=corridor_dir.parents[1], checks=list(kept_recall), presets=[preset])
    measured = json.loads(path.read_text())["recall"][preset]
    for check, recall in kept_recall.items():
        assert abs(measured[check]["R@1"] - recall["R@1"]) <= 1.0, check


def test_eval_town_json_reads_back_into_the_same_tables():
    from supergf.eval.town import MethodResult, markdown_tables, results_from_json, results_json

    recall = {"dusk": {1: 78.0, 5: 90.7, 10: 92.7}, "night": {1: 33.3, 5: 64.0, 10: 73.3}}
    poses = {"dusk": {"0.25m,2deg": 50.0, "0.5m,5deg": 70.0, "5m,10deg": 90.0}, "night": {"0.25m,2deg": 10.0}}
    results = [MethodResult("A", recall, recall, poses, work_dir="/somewhere")]
    assert markdown_tables(results_from_json(json.loads(results_json(results)))) == markdown_tables(results)
    assert "work_dir" not in results_json(results)


def _rejection(written: list[int], wrong_poses: list[dict], num_posed: int = 9) -> dict:
    """A town's `rejection` entry of 10 queries: `written` poses at minima 0, 0.65 and 0.9, the
    wrong ones only at 0.65, the recall stated as if all were right."""
    rows = []
    for minimum, n in zip((0.0, 0.65, 0.9), written):
        wrong = wrong_poses if minimum == 0.65 else []
        rows.append({"min_confidence": minimum, "written": n, "wrong": len(wrong), "rejected_right": 9 - n,
                     "precision": 100.0 * (n - len(wrong)) / n if n else float("nan"), "recall": 10.0 * n,
                     "wrong_poses": wrong})
    return {"threshold": "5m,10deg", "num_queries": 10, "num_posed": num_posed, "minima": rows}


def test_rejection_tables_give_a_row_per_minimum_and_what_the_default_writes():
    from supergf.eval.tables import rejection_tables

    wrong = [{"name": "n/1.jpg", "position": 5.61, "rotation_deg": 18.2, "num_inliers": 189, "confidence": 0.73},
             {"name": "n/2.jpg", "position": 152.4, "rotation_deg": 179.0, "num_inliers": 230, "confidence": 0.995}]
    results = [{"name": "A", "rejection": {"dusk": _rejection([9, 8, 0], []), "night": _rejection([9, 6, 5], wrong, 8)}}]
    lines = rejection_tables(results).splitlines()
    assert lines[0] == "| retrieval | minimum confidence | dusk precision | dusk recall | night precision | night recall |"
    assert lines[2:5] == ["| A | 0 (every PnP pose written) | 100.0 | 90.0 | 100.0 | 90.0 |",
                          "| A | **0.65 (the default)** | 100.0 | 80.0 | 66.7 | 60.0 |",
                          "| A | 0.9 | – | 0.0 | 100.0 | 50.0 |"]
    assert lines[-3] == "At the default minimum 0.65 (wrong: a written pose not within 5 m / 10°; right: a PnP pose within it):"
    assert lines[-1] == ("- A: dusk 8 of 10 written, none wrong, rejected 1 right, 1 without a PnP pose; night 6 of 10 "
                         "written, 2 wrong (5.6 to 152 m and 18 to 179° off, 189 to 230 inliers, confidence 0.730 to "
                         "0.995), rejected 3 right, 2 without a PnP pose.")


def test_eval_town_json_keeps_the_rejection_tables():
    from supergf.eval.town import MethodResult, results_from_json, results_json

    recall = {"dusk": {1: 78.0, 5: 90.7, 10: 92.7}}
    rejection = {"dusk": _rejection([9, 8, 0], [])}
    result = MethodResult("A", recall, recall, {"dusk": {"5m,10deg": 80.0}}, rejection)
    (back,) = results_from_json(json.loads(results_json([result])))
    assert back.rejection["dusk"]["minima"][1] == rejection["dusk"]["minima"][1]


def test_single_pass_table_is_the_first_of_the_three():
    from supergf.eval.tables import single_pass_table
    from supergf.eval.town import MethodResult, markdown_tables, results_json

    recall = {"dusk": {1: 78.0, 5: 90.7, 10: 92.7}, "night": {1: 33.3, 5: 64.0, 10: 73.3}}
    poses = {"dusk": {"5m,10deg": 90.0}, "night": {"5m,10deg": 40.0}}
    results = [MethodResult("A", recall, recall, poses), MethodResult("B", recall, recall, poses)]
    table = single_pass_table(json.loads(results_json(results)))
    assert table.splitlines()[2] == "| A | 78.0 / 90.7 / 92.7 | 33.3 / 64.0 / 73.3 |"
    assert table in markdown_tables(results)


def test_the_registry_town_figures_are_the_kept_validation_town_r1():
    """At each preset's default scales: eval-town's single pass for the XFeat files (two scales),
    the one-pass run for the SIFT files (one scale)."""
    town = {row["name"]: row["single_pass"] for row in kept("eval-town-val")}
    one_pass = kept("town-val-one-pass")["presets"]
    methods = {"supergf-sparse-xfeat": "SuperGF-sparse-XFeat", "supergf-dense-xfeat": "SuperGF-dense-XFeat",
               "netvlad-xfeat": "NetVLAD-XFeat"}
    for name, preset in PRESETS.items():
        if not preset.weights:
            continue
        figures = preset.weights.provenance.figures["validation_town"]
        if name in methods:
            measured = {c: town[methods[name]][c]["1"] for c in figures}
        else:
            assert preset.scales == (1.0,), name
            measured = {c: one_pass[name]["recall"][c]["R@1"] for c in figures}
        assert figures == {c: round(r, 1) for c, r in measured.items()}, name
