"""The README's tour runs as written: every ```bash block under its `## Tour` heading is executed,
in order, with bash -euo pipefail in one empty folder, `supergf` taken from this interpreter's
environment, and every ```python block with this interpreter in the same folder.

Both tests point `../shared` at the shared folder (SUPERGF_SHARED_DIR) and the service's port at a
free one. The default test makes one more documented substitution to stay fast on a CPU:
`--matcher lighterglue` becomes `--matcher nn-mutual` (LighterGlue has its own tests in
tests/test_matching.py); the slow test runs the blocks otherwise verbatim. Both need the XFeat weights (SUPERGF_WEIGHTS_DIR)."""

from __future__ import annotations

import json
import os
import re
import socket
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

README = Path(__file__).resolve().parents[1] / "README.md"
FAST = {"--matcher lighterglue": "--matcher nn-mutual"}


def tour_blocks(text: str, languages: tuple[str, ...] = ("bash",)) -> list[str]:
    """The code blocks of `languages` between `## Tour` and the next `## ` heading, in order."""
    return [block for language, block in tour_code(text) if language in languages]


def tour_code(text: str) -> list[tuple[str, str]]:
    section = text.split("\n## Tour\n", 1)[1].split("\n## ", 1)[0]
    return re.findall(r"```(bash|python)\n(.*?)```", section, flags=re.S)


def run_tour(folder: Path, substitutions: dict[str, str]) -> list[str]:
    env = {**os.environ, "PATH": f"{Path(sys.executable).parent}{os.pathsep}{os.environ['PATH']}"}
    outputs = []
    for language, block in tour_code(README.read_text()):
        for old, new in substitutions.items():
            block = block.replace(old, new)
        command = ["bash", "-euo", "pipefail", "-c", block] if language == "bash" else [sys.executable, "-c", block]
        done = subprocess.run(command, cwd=folder, env=env, capture_output=True, text=True)
        assert done.returncode == 0, f"README block failed:\n{block}\n{done.stdout[-2000:]}\n{done.stderr[-4000:]}"
        outputs.append(done.stdout)
    return outputs


def test_the_tour_has_every_stage():
    commands = re.findall(r"^supergf (\S+)", "\n".join(tour_blocks(README.read_text())), flags=re.M)
    for stage in ("synth", "pipeline", "extract", "pairs", "match", "map", "rerank", "localize", "eval-loc", "eval-vpr",
                  "fit-vlad"):
        assert stage in commands


def _check_results(folder: Path, outputs: list[str]) -> None:
    from supergf.geometry import pose_error
    from supergf.io.text import read_poses

    truth = read_poses(folder / "town" / "query_poses.txt")
    one_call = read_poses(folder / "out" / "poses.txt")  # of the 3 night queries
    staged = read_poses(folder / "poses.txt")  # of the 10 queries
    assert len((folder / "out" / "poses.log.jsonl").read_text().splitlines()) == 3 and len(staged) >= 5
    # no written night pose is grossly wrong: with nn-mutual matches all three were 32-154 m off and
    # rejected; with LighterGlue two 26-28 m off were rejected and one 5.6 m / 8.8 deg off written
    # (2026-12-18)
    for name, (R, t) in one_call.items():
        metres, degrees = pose_error(R, t, *truth[f"query_night/{name}"])
        assert metres < 10 and degrees < 10, name
    assert any("localized" in output for output in outputs) and (folder / "vpr" / "recall.json").is_file()
    _check_localize_run(folder)
    unposed = json.loads((folder / "sfm" / "poses.log.jsonl").read_text().splitlines()[0])
    assert unposed["status"] == "ok"
    assert "aligned the map to the ground truth with 9 of 9 database images" in "".join(outputs)
    assert "0.25m,2deg  100.0%" in "".join(outputs)
    serve_output = outputs[-1] if "kill -TERM" in tour_blocks(README.read_text())[-1] else ""
    assert serve_output.split()[0] in ("ok", "rejected", "failed"), serve_output
    python_output = outputs[[language for language, _ in tour_code(README.read_text())].index("python")]
    assert python_output.split()[0] in ("ok", "rejected", "failed")  # Localizer.from_run
    assert (folder / "vlad-db.safetensors").is_file() and (folder / "global-vlad.h5").is_file()


def _local(shared_dir: Path) -> dict[str, str]:
    """The tour's two references to its machine: ../shared (beside the repository) and the port."""
    with socket.socket() as free:
        free.bind(("127.0.0.1", 0))
        port = free.getsockname()[1]
    return {"../shared": str(shared_dir), "8765": str(port)}


def _check_localize_run(folder: Path) -> None:
    """`localize --run` gives each photo what `Localizer.from_run` gives it (its accuracy with
    estimated focal lengths is tests/test_localizer.py's)."""
    import supergf
    from supergf.io.images import read_image
    from supergf.io.text import read_poses

    localizer = supergf.Localizer.from_run(folder / "out")
    logged = {record["name"]: record for record in map(json.loads, (folder / "day-poses.log.jsonl").open())}
    written = read_poses(folder / "day-poses.txt")
    day = sorted(path.name for path in (folder / "town" / "images" / "query_day").iterdir())
    assert sorted(logged) == day
    for name in day:
        result = localizer.localize(read_image(folder / "town" / "images" / "query_day" / name), name=name)
        assert result.status == logged[name]["status"], name
        if result.status == "ok":
            np.testing.assert_allclose(written[name][1], result.t, atol=1e-6)


@pytest.mark.shared
def test_readme_tour_runs(tmp_path, weights_dir, shared_dir):
    _check_results(tmp_path, run_tour(tmp_path, {**FAST, **_local(shared_dir)}))


@pytest.mark.slow
@pytest.mark.shared
def test_readme_tour_runs_verbatim(tmp_path, weights_dir, shared_dir):
    _check_results(tmp_path, run_tour(tmp_path, _local(shared_dir)))


def test_the_readme_is_short_and_its_links_and_picture_exist():
    text = README.read_text()
    assert len(text.split()) < 1500
    assert text.startswith("# supergf\n\n```\nmake demo") and "make test" in text.split("\n## ")[0]
    targets = re.findall(r"\]\(([^)#]+)\)", text)
    assert "docs/images/demo-map.png" in targets
    for target in targets:
        assert (README.parent / target).exists(), target
