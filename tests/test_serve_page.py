"""The service's web page in a real browser (Playwright driving Debian's chromium): it loads the
map, a dropped town photo shows its camera near the ground-truth position, and a bad file shows
its error. Skipped loudly when playwright or chromium is missing (.ci/run installs both)."""

from __future__ import annotations

import json
import shutil

import numpy as np
import pytest
from _serving import ThreadServer

from supergf.geometry import camera_center
from supergf.io.text import read_poses
from supergf.pipeline import Localizer
from supergf.serve.app import create_app

CHROMIUM = shutil.which("chromium") or shutil.which("chromium-browser")
WAIT_MS = 60_000


@pytest.fixture(scope="module")
def browser_page():
    try:
        from playwright.sync_api import sync_playwright
    except ImportError:
        pytest.skip("SKIPPED LOUDLY: playwright is not installed (pip install -e '.[dev]' installs it)")
    if CHROMIUM is None:
        pytest.skip("SKIPPED LOUDLY: Debian's chromium is not installed (.ci/run installs it: apt-get install chromium)")
    with sync_playwright() as playwright:
        browser = playwright.chromium.launch(executable_path=CHROMIUM, args=["--no-sandbox"])
        try:
            yield browser.new_page()
        finally:
            browser.close()


def test_the_page_shows_a_town_photo_near_its_true_position_and_a_bad_files_error(served_town, browser_page, tmp_path):
    town, run = served_town
    page = browser_page
    with ThreadServer(create_app([Localizer.from_run(run)], run_name="town")) as url:
        page.goto(url)
        page.wait_for_function("document.getElementById('map-info').textContent.includes('30 database images')", timeout=WAIT_MS)
        photo = sorted((town / "images" / "query_day").glob("*.jpg"))[0]
        page.set_input_files("#files", str(photo))
        item = page.wait_for_selector("#queries li[data-status=ok]", timeout=WAIT_MS)
        centre = np.array(json.loads(item.get_attribute("data-center")))
        truth = camera_center(*read_poses(town / "query_poses.txt")[f"query_day/{photo.name}"])
        assert np.linalg.norm(centre - truth) < 1.0
        assert item.get_attribute("data-name") == photo.name and "confidence" in item.inner_text()
        bad = tmp_path / "notes.jpg"
        bad.write_text("not a photo at all")
        page.set_input_files("#files", str(bad))
        error = page.wait_for_selector("#queries li[data-status=error]", timeout=WAIT_MS)
        assert "400" in error.inner_text() and "not an image" in error.inner_text()
        assert page.evaluate("window.supergfQueries.length") == 2
        page.screenshot(path=str(tmp_path / "page.png"))
