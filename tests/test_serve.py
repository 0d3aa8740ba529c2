"""`supergf serve` on a rendered town, over real HTTP on 127.0.0.1: the answers are the Localizer's
poses near the ground truth; bad uploads, a full queue, a slow or raising pipeline and a missing
token get their status at once and leave the service answering good photos the same way."""

from __future__ import annotations

import io
import os
import re
import signal
import subprocess
import sys
import threading
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import httpx
import numpy as np
import pytest
from _serving import ThreadServer, free_port, start_cli, wait_healthy

from supergf.geometry import pose_error, qvec_to_rotmat
from supergf.io.images import read_image
from supergf.io.text import read_poses
from supergf.pipeline import Localizer
from supergf.serve.app import ServeSettings, create_app
from supergf.serve.server import exposure_warning

QUERY_DIR = "images/query_day"
DOCS = Path(__file__).resolve().parents[1] / "docs" / "serve.md"


@pytest.fixture(scope="module")
def town(served_town):
    return served_town


@pytest.fixture(scope="module")
def localizers(town):
    _, run = town
    return [Localizer.from_run(run) for _ in range(2)]


@pytest.fixture(scope="module")
def photos(town):
    town_dir, _ = town
    return {path.name: path.read_bytes() for path in sorted((town_dir / QUERY_DIR).glob("*.jpg"))}


@pytest.fixture(scope="module")
def url(localizers):
    with ThreadServer(create_app(localizers, ServeSettings(max_upload_bytes=200_000), run_name="town")) as base:
        yield base


class Wrapped:
    """A localizer that runs `before(image)` first (to sleep or raise), then the real one."""

    def __init__(self, localizer, before) -> None:
        self.localizer, self.before = localizer, before

    def __getattr__(self, name):
        return getattr(self.localizer, name)

    def localize(self, image, *args, **kwargs):
        self.before(image)
        return self.localizer.localize(image, *args, **kwargs)


def post(base: str, data: bytes, **params) -> httpx.Response:
    return httpx.post(f"{base}/localize", content=data, params=params, headers={"content-type": "image/jpeg"}, timeout=60)


def truncated_jpeg(photo: bytes) -> bytes:
    return photo[: len(photo) // 2]


def test_a_photo_gets_the_localizers_pose_near_the_ground_truth(town, localizers, photos, url):
    town_dir, _ = town
    truth = read_poses(town_dir / "query_poses.txt")
    located = 0
    for name, data in photos.items():
        answer = post(url, data, name=name).json()
        direct = localizers[0].localize(read_image(town_dir / QUERY_DIR / name), name=name)
        assert answer["status"] == direct.status and answer["name"] == name
        assert set(answer["time_s"]) >= {"total", "decode", "queue", "features", "retrieval", "matching", "pose"}
        assert answer["db_images"] == list(direct.db_images) and answer["chosen_by"] == "retrieval"
        if answer["status"] != "ok":
            assert answer["pose"] is None and answer["reason"]
            continue
        located += 1
        R, t = qvec_to_rotmat(np.array(answer["pose"]["qvec"])), np.array(answer["pose"]["tvec"])
        assert np.allclose(R, direct.R, atol=1e-9) and np.allclose(t, direct.t, atol=1e-9)
        assert np.allclose(answer["pose"]["center"], -R.T @ t, atol=1e-6)
        metres, degrees = pose_error(R, t, *truth[f"query_day/{name}"])
        assert metres < 1.0 and degrees < 2.0
    assert located >= 2


def test_a_multipart_upload_with_a_focal_guess_or_intrinsics_is_localized(photos, url):
    name, data = next(iter(photos.items()))
    form = httpx.post(f"{url}/localize", files={"image": (name, data, "image/jpeg")}, data={"focal": "230"}, timeout=60).json()
    assert form["name"] == name and form["status"] == "ok" and form["camera"]["model"] == "SIMPLE_RADIAL"
    fixed = post(url, data, intrinsics="231,231,160,120").json()
    assert fixed["status"] == "ok" and fixed["camera"]["params"] == [231, 231, 160, 120]


def test_health_map_and_openapi_describe_the_service(url):
    assert httpx.get(f"{url}/health").json()["status"] == "ok"
    summary = httpx.get(f"{url}/map").json()
    assert summary["num_images"] == 30 and summary["num_points"] > 100
    assert summary["settings"]["extract"]["frontend"] == "sift" and len(summary["plan"]["cameras"]) == 30
    assert len(summary["bounds"]["points"]["min"]) == 3
    spec = httpx.get(f"{url}/openapi.json").json()
    body = spec["paths"]["/localize"]["post"]["requestBody"]["content"]
    assert {"image/jpeg", "multipart/form-data"} <= set(body) and "/map" in spec["paths"]


@pytest.mark.parametrize("body, expected", [
    (b"", "empty"),
    (b"just some text, not a photo", "not an image"),
    ("truncated", "truncated"),
])
def test_a_bad_upload_is_400_with_one_line_naming_the_problem(photos, url, body, expected):
    data = truncated_jpeg(next(iter(photos.values()))) if body == "truncated" else body
    answer = post(url, data)
    assert answer.status_code == 400
    message = answer.json()["error"]
    assert expected in message and "\n" not in message


@pytest.mark.parametrize("params, expected", [
    ({"intrinsics": "1,2"}, "intrinsics must be 4"), ({"focal": "-3"}, "focal must be"),
    ({"focal": "nan"}, "focal must be 1"), ({"session": "../../etc"}, "session must be"),
])
def test_a_bad_parameter_is_400(photos, url, params, expected):
    answer = post(url, next(iter(photos.values())), **params)
    assert answer.status_code == 400 and expected in answer.json()["error"]


def test_a_form_without_the_image_field_is_400(url):
    answer = httpx.post(f"{url}/localize", files={"photo": ("a.jpg", b"x", "image/jpeg")})
    assert answer.status_code == 400 and "no file field 'image'" in answer.json()["error"]


def test_an_upload_over_the_limit_is_413_at_once(url):
    started = time.monotonic()
    answer = post(url, bytes(300_000))
    assert answer.status_code == 413 and "over 200000 bytes" in answer.json()["error"]
    chunks = (bytes(50_000) for _ in range(10))  # no content-length: the limit stops the read
    streamed = httpx.post(f"{url}/localize", content=chunks, timeout=30)
    assert streamed.status_code == 413 and time.monotonic() - started < 10


def test_a_name_is_only_echoed(photos, url, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    answer = post(url, next(iter(photos.values())), name="../../x.txt")
    assert answer.json()["name"] == "../../x.txt" and not list(tmp_path.iterdir())


def test_bad_requests_in_a_row_leave_good_answers_unchanged(photos, url):
    _many_bad_then_good(photos, url, 300)


@pytest.mark.slow
def test_ten_thousand_bad_requests_leave_good_answers_unchanged(photos, url):
    _many_bad_then_good(photos, url, 10_000)


def _many_bad_then_good(photos, url, count):
    name, data = next(iter(photos.items()))
    before = post(url, data, name=name).json()
    bad = [b"", b"not an image", truncated_jpeg(data), bytes(300_000)]
    with httpx.Client(base_url=url, timeout=30) as client:
        codes = {client.post("/localize", content=bad[i % len(bad)]).status_code for i in range(count)}
    assert codes == {400, 413}
    after = post(url, data, name=name).json()
    assert after["pose"] == before["pose"] and after["confidence"] == before["confidence"]


def test_concurrent_answers_are_the_sequential_ones(photos, url):
    sequential = {name: post(url, data, name=name).json() for name, data in photos.items()}
    jobs = [name for name in photos for _ in range(3)]
    with ThreadPoolExecutor(8) as clients:
        answers = list(clients.map(lambda name: post(url, photos[name], name=name), jobs))
    assert all(a.status_code == 200 for a in answers)
    for name, answer in zip(jobs, answers):
        got, want = answer.json(), sequential[name]
        assert (got["status"], got["pose"], got["num_inliers"], got["db_images"]) == \
               (want["status"], want["pose"], want["num_inliers"], want["db_images"])


# A photo the slow pipelines below hold for this long; "at once" is well within it, so that a
# machine shared with other jobs (an upload and a decode can take a second there) still passes.
SLOW_S = 3.0


def test_a_full_queue_answers_503_with_retry_after_at_once(localizers, photos):
    slow = Wrapped(localizers[0], lambda image: time.sleep(SLOW_S))
    data = next(iter(photos.values()))
    with ThreadServer(create_app([slow], ServeSettings(queue_size=1))) as base:
        def timed(_):
            start = time.monotonic()
            return post(base, data), time.monotonic() - start

        with ThreadPoolExecutor(6) as clients:
            answers = list(clients.map(timed, range(6)))
    busy = [(a, s) for a, s in answers if a.status_code == 503]
    assert len(busy) >= 3 and sum(a.status_code == 200 for a, _ in answers) <= 2
    assert all(a.headers["retry-after"] == "1" and s < SLOW_S / 2 and "busy" in a.json()["error"] for a, s in busy)


def test_a_request_past_the_timeout_is_504_and_the_service_goes_on(localizers, photos):
    slow = Wrapped(localizers[0], lambda image: time.sleep(SLOW_S) if image.shape[1] == 320 else None)
    data = next(iter(photos.values()))
    with ThreadServer(create_app([slow], ServeSettings(timeout_s=0.5))) as base:
        start = time.monotonic()
        late = post(base, data)
        assert late.status_code == 504 and "within 0.5 s" in late.json()["error"]
        assert time.monotonic() - start < SLOW_S - 0.5
        time.sleep(SLOW_S)  # the worker finishes the late photo
        assert post(base, _png(np.zeros((40, 48, 3), np.uint8))).status_code == 200


def test_a_pipeline_that_raises_is_500_and_the_service_goes_on(localizers, photos):
    def explode(image):
        if image.shape[1] == 17:
            raise RuntimeError("a broken stage\nwith two lines")

    name, data = next(iter(photos.items()))
    with ThreadServer(create_app([Wrapped(localizers[0], explode)])) as base:
        failed = post(base, _png(np.zeros((20, 17, 3), np.uint8)))
        assert failed.status_code == 500
        assert "RuntimeError: a broken stage with two lines" in failed.json()["error"]
        assert post(base, data, name=name).json()["status"] == "ok"


def test_a_token_guards_every_route_but_health(localizers, photos):
    data = next(iter(photos.values()))
    with ThreadServer(create_app(localizers[:1], ServeSettings(token="s3cret"))) as base:
        assert httpx.get(f"{base}/health").status_code == 200
        assert "supergf" in httpx.get(f"{base}/").text  # the page holds no data; it asks for the token
        for headers in ({}, {"Authorization": "Bearer wrong"}, {"Authorization": "s3cret"}):
            for method, route in (("GET", "/map"), ("GET", "/openapi.json"), ("POST", "/localize")):
                answer = httpx.request(method, f"{base}{route}", headers=headers, content=data if method == "POST" else None)
                assert answer.status_code == 401 and "Bearer" in answer.json()["error"], (route, headers)
        good = {"Authorization": "Bearer s3cret"}
        assert httpx.get(f"{base}/map", headers=good).status_code == 200
        assert httpx.post(f"{base}/localize", content=data, headers=good, timeout=60).json()["status"] == "ok"


def test_a_session_matches_the_next_photo_to_the_database_images_near_its_last_pose(photos, url):
    name, data = next(iter(photos.items()))
    first = post(url, data, name=name, session="cam-1").json()
    second = post(url, data, name=name, session="cam-1").json()
    assert (first["chosen_by"], second["chosen_by"]) == ("retrieval", "previous pose")
    assert second["status"] == "ok"
    assert np.allclose(second["pose"]["center"], first["pose"]["center"], atol=0.05)
    assert post(url, data, name=name, session="cam-2").json()["chosen_by"] == "retrieval"


def test_the_session_falls_back_to_retrieval_when_the_previous_pose_gives_none(localizers, photos):
    localizer = localizers[0]
    image = np.asarray(_decode(next(iter(photos.values()))))
    far = (np.eye(3), np.array([1e6, 0.0, 0.0]))  # no database camera looks that way from there
    result = localizer.localize(image, near=(far[0], far[1]))
    assert result.chosen_by == "retrieval" and result.status == "ok"
    plain = localizer.localize(image)
    assert np.allclose(result.R, plain.R) and result.num_inliers == plain.num_inliers


def test_the_command_serves_with_a_token_and_finishes_requests_in_flight_on_sigterm(town, photos):
    _, run = town
    port = free_port()
    process = start_cli(run, port, "--token", "t0k", "--workers", "1")
    base, good = f"http://127.0.0.1:{port}", {"Authorization": "Bearer t0k"}
    try:
        wait_healthy(base, alive=lambda: process.poll() is None)
        assert httpx.get(f"{base}/map").status_code == 401
        data = next(iter(photos.values()))
        results = []
        threads = [threading.Thread(target=lambda: results.append(
            httpx.post(f"{base}/localize", content=data, headers=good, timeout=60).status_code)) for _ in range(3)]
        for thread in threads:
            thread.start()
        time.sleep(0.3)
        process.send_signal(signal.SIGTERM)
        for thread in threads:
            thread.join(timeout=60)
        # uvicorn re-raises the signal once the requests have finished, so the exit is SIGTERM's own
        assert process.wait(timeout=60) in (0, -signal.SIGTERM)
        assert results == [200, 200, 200]
    finally:
        if process.poll() is None:
            process.kill()
            process.wait(timeout=30)
    output = process.stdout.read()
    assert "Finished server process" in output and "Traceback" not in output


def test_the_quick_start_of_the_docs_runs_as_written(town, tmp_path):
    town_dir, run = town
    (tmp_path / "out").symlink_to(run)  # the README tour's names: out/ and town/
    (tmp_path / "town").symlink_to(town_dir)
    block = re.search(r"## Quick start\n.*?```bash\n(.*?)```", DOCS.read_text(), flags=re.S).group(1)
    env = {**os.environ, "PATH": f"{Path(sys.executable).parent}{os.pathsep}{os.environ['PATH']}"}
    done = subprocess.run(["bash", "-euo", "pipefail", "-c", block.replace("8765", str(free_port()))], cwd=tmp_path,
                          env=env, capture_output=True, text=True, timeout=240)
    assert done.returncode == 0, done.stderr[-3000:]
    assert done.stdout.startswith("ok ") and "'center'" in done.stdout


@pytest.mark.parametrize("limits", [{"timeout_s": 0}, {"queue_size": -1}, {"max_upload_bytes": 0}, {"token": " "}])
def test_limits_out_of_range_are_refused(limits):
    from supergf.errors import SupergfError

    with pytest.raises(SupergfError, match="give"):
        ServeSettings(**limits)


def test_listening_beyond_this_machine_without_a_token_warns():
    assert exposure_warning("127.0.0.1", None) is None and exposure_warning("::1", None) is None
    assert exposure_warning("localhost", None) is None and exposure_warning("0.0.0.0", "t") is None
    assert "without a token" in exposure_warning("0.0.0.0", None)
    assert "--token" in exposure_warning("192.168.1.5", None)


def _png(image: np.ndarray) -> bytes:
    from PIL import Image

    buffer = io.BytesIO()
    Image.fromarray(image).save(buffer, format="PNG")
    return buffer.getvalue()


def _decode(data: bytes) -> np.ndarray:
    from supergf.io.images import decode_image

    return decode_image(data)
