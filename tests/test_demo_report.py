"""The demo end to end on the tiny town, and its report checked in a real headless Chromium."""

from __future__ import annotations

import json
import re
import shutil
import subprocess
from pathlib import Path

import numpy as np
import pytest

from supergf.eval.demo import DEMO_CONFIG, run_demo
from supergf.localization.verify import DEFAULT_MIN_CONFIDENCE

CHROMIUM = shutil.which("chromium") or shutil.which("chromium-browser")
FLAGS = ["--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
         "--disable-background-networking", "--disable-component-update", "--disable-sync"]
# Appended to a copy of the page: once everything has loaded it writes what the browser saw.
PROBE = """<script>window.addEventListener('load', () => {
  const images = [...document.images];
  const shown = images.filter(i => i.complete && i.naturalWidth > 0).length;
  document.body.insertAdjacentHTML('beforeend', `<p id="probe">images ${images.length} shown ${shown}</p>`);
});</script>"""


@pytest.fixture(scope="module")
def report(tmp_path_factory):
    return run_demo(tmp_path_factory.mktemp("demo"), DEMO_CONFIG.with_overrides({"extract.frontend": "sift"}),
                    town_preset="town-tiny", seed=3, progress=False)


def test_demo_writes_tables_and_figures(report):
    from supergf.eval.localization import posed_records, read_log
    from supergf.io.text import read_poses

    results = json.loads((report.parent / "work" / "results.json").read_text())
    assert results[0]["single_pass"]["day"]["10"] > 0 and "5m,10deg" in results[0]["localization"]["day"]
    config = results[0]["config"]  # the settings each method ran with
    assert (config["extract"]["frontend"], config["match"]["matcher"], config["mapping"]["neighbours"]) == (
        "sift", "nn-ratio", 5)
    # PnP found right day poses; SIFT's few inliers on the tiny town may fall under the confidence
    # minimum fitted to XFeat + LighterGlue, so written and rejected poses both count
    work = Path(results[0]["work_dir"])
    records, errors = posed_records(read_log(work / "poses.log.jsonl"), read_poses(work / "poses.txt"),
                                    read_poses(report.parent / "town" / "query_poses.txt"))
    day = np.array([r["name"].startswith("query_day/") for r in records])
    assert ((errors[day, 0] < 5.0) & (errors[day, 1] < 10.0)).any()
    # demo.json: the same results in eval-town --json's form, the rejection replay agreeing with
    # the localization table at the default minimum
    kept = json.loads((report.parent / "demo.json").read_text())
    assert [r["name"] for r in kept] == [r["name"] for r in results] and "work_dir" not in kept[0]
    for result in kept:
        default = next(row for row in result["rejection"]["day"]["minima"] if row["min_confidence"] == DEFAULT_MIN_CONFIDENCE)
        assert default["recall"] == pytest.approx(result["localization"]["day"]["5m,10deg"])
    page = report.read_text()
    for heading in ["Single-pass retrieval", "Two-stage retrieval", "Localization recall"]:
        assert heading in page
    for figure in ["retrieval.png", "matches.png", "map.png"]:
        assert (report.parent / "figures" / figure).stat().st_size > 5000


@pytest.mark.skipif(CHROMIUM is None, reason="SKIPPED LOUDLY: Debian's chromium is not installed (.ci/run installs it)")
def test_report_loads_in_headless_chromium_with_every_image(report, tmp_path):
    probe = report.with_name("report-probe.html")
    probe.write_text(report.read_text().replace("</body>", PROBE + "</body>"))
    dom = subprocess.run(
        [CHROMIUM, *FLAGS, f"--user-data-dir={tmp_path / 'profile'}", "--virtual-time-budget=10000", "--dump-dom",
         probe.as_uri()],
        capture_output=True, text=True, timeout=120, check=True,
    ).stdout
    found = re.search(r'id="probe">images (\d+) shown (\d+)<', dom)
    assert found, dom[-2000:]
    total, shown = map(int, found.groups())
    assert total == 3 and shown == total


def test_demo_rows_are_the_trained_supergf_heads_and_gem():
    from supergf.eval.demo import choose_methods
    from supergf.models.registry import get_preset

    for frontend in ("xfeat", "sift"):
        methods, notes = choose_methods(frontend)
        presets = [m.global_preset for m in methods]
        assert presets[-1] == f"gem-{frontend}"
        for kind in ("sparse", "dense"):
            preset = get_preset(f"supergf-{kind}-{frontend}")
            assert (preset.name in presets) == preset.trained
            assert any(preset.name in note for note in notes) != preset.trained
