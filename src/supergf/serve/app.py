"""The HTTP API of the visual positioning service: FastAPI routes over a pool of `Localizer`s.

POST /localize takes one photo (a raw JPEG/PNG/... body or a multipart form's file) and answers
its pose as JSON; GET /health, GET /map, GET /openapi.json and the web page at /. Every limit
answers at once with a one-line `{"error": ...}`: 413 for an upload over `max_upload_bytes`, 400
for a body that is not a readable image or a bad parameter, 503 with Retry-After when the queue is
full, 504 past `timeout_s`, 500 when the pipeline raises (the service goes on). With a token,
every route but /health and the page (which holds no data and asks for the token) needs
`Authorization: Bearer TOKEN`. No request value is used as a file path.
"""

from __future__ import annotations

import asyncio
import hmac
import logging
import math
import time
from collections.abc import Sequence
from contextlib import asynccontextmanager
from dataclasses import dataclass
from typing import Any, Literal

import numpy as np
from fastapi import Depends, FastAPI, Request
from fastapi.responses import HTMLResponse, JSONResponse
from pydantic import BaseModel
from starlette.exceptions import HTTPException as StarletteHTTPException

from supergf.errors import SupergfError
from supergf.geometry import camera_center, rotmat_to_qvec
from supergf.io.images import ImageReadError, decode_image
from supergf.io.text import Camera
from supergf.serve.mapview import map_summary
from supergf.serve.page import PAGE
from supergf.serve.pool import LocalizerPool
from supergf.serve.sessions import Sessions, valid_session

log = logging.getLogger(__name__)

IMAGE_FIELD = "image"  # the multipart form's file field


@dataclass(frozen=True)
class ServeSettings:
    """The service's limits. queue_size: requests that may wait for a worker beyond the running
    ones; timeout_s: the longest a request may take, waiting included; retry_after_s: what a 503
    tells the client to wait."""

    max_upload_bytes: int = 20 * 1024 * 1024
    queue_size: int = 8
    timeout_s: float = 30.0
    retry_after_s: int = 1
    token: str | None = None
    max_sessions: int = 1024

    def __post_init__(self) -> None:
        if self.max_upload_bytes < 1 or self.queue_size < 0 or not 0 < self.timeout_s < float("inf"):
            raise SupergfError(f"serve limits out of range (upload {self.max_upload_bytes} bytes, queue {self.queue_size}, "
                               f"timeout {self.timeout_s} s); give --max-upload-mb > 0, --queue >= 0 and --timeout > 0")
        if self.token is not None and not self.token.strip():
            raise SupergfError("--token is empty; give a non-empty token or leave --token out")


class RequestError(Exception):
    """A request the service answers with `status` and a one-line message."""

    def __init__(self, status: int, message: str, headers: dict[str, str] | None = None) -> None:
        super().__init__(message)
        self.status, self.message, self.headers = status, message, headers


class Pose(BaseModel):
    qvec: list[float]  # world-to-camera rotation, (w, x, y, z)
    tvec: list[float]  # world-to-camera translation
    center: list[float]  # the camera centre in the world


class CameraOut(BaseModel):
    model: str
    width: int
    height: int
    params: list[float]


class LocalizeAnswer(BaseModel):
    name: str
    status: Literal["ok", "rejected", "failed"]
    reason: str
    pose: Pose | None
    camera: CameraOut | None
    confidence: float
    num_inliers: int
    num_matches: int
    db_images: list[str]
    chosen_by: str
    session: str | None
    time_s: dict[str, float]


class ErrorAnswer(BaseModel):
    error: str


def create_app(localizers: Sequence[Any], settings: ServeSettings | None = None, *, run_name: str = "") -> FastAPI:
    """The service over `localizers` (one per worker thread; `supergf.Localizer`s of one map)."""
    settings = settings or ServeSettings()
    pool = LocalizerPool(localizers, settings.queue_size)
    sessions = Sessions(settings.max_sessions)
    summary = map_summary(localizers[0], run_name)
    app = FastAPI(title="supergf visual positioning", version="1", docs_url=None, redoc_url=None, openapi_url=None,
                  lifespan=_closing(pool))
    errors = {code: {"model": ErrorAnswer} for code in (400, 401, 413, 500, 503, 504)}
    guarded = [Depends(_bearer(settings.token))]

    @app.exception_handler(RequestError)
    async def request_error(_request: Request, err: RequestError) -> JSONResponse:
        return JSONResponse({"error": err.message}, status_code=err.status, headers=err.headers)

    @app.exception_handler(StarletteHTTPException)
    async def http_error(_request: Request, err: StarletteHTTPException) -> JSONResponse:
        return JSONResponse({"error": str(err.detail)}, status_code=err.status_code)

    @app.get("/", response_class=HTMLResponse, include_in_schema=False)
    async def page() -> HTMLResponse:
        return HTMLResponse(PAGE)

    @app.get("/health")
    async def health() -> dict:
        return {"status": "ok", "workers": pool.workers, "admitted": pool.admitted, "capacity": pool.capacity}

    @app.get("/map", dependencies=guarded, responses=errors)
    async def map_info() -> dict:
        return summary

    @app.get("/openapi.json", dependencies=guarded, include_in_schema=False)
    async def openapi() -> dict:
        return app.openapi()

    @app.post("/localize", dependencies=guarded, response_model=LocalizeAnswer, responses=errors,
              openapi_extra={"requestBody": _REQUEST_BODY, "parameters": _PARAMETERS})
    async def localize(request: Request) -> LocalizeAnswer:
        return await _localize(request, pool, sessions, settings)

    return app


def _closing(pool: LocalizerPool):
    """Close the pool (its running and waiting requests finish) when the server stops."""

    @asynccontextmanager
    async def lifespan(_app: FastAPI):
        yield
        await asyncio.to_thread(pool.close)

    return lifespan


def _bearer(token: str | None):
    """A dependency refusing requests without `Authorization: Bearer token` (none without a token)."""
    expected = f"Bearer {token}".encode()

    async def check(request: Request) -> None:
        if token is None:
            return
        given = request.headers.get("authorization", "").encode()
        if not hmac.compare_digest(given, expected):
            raise RequestError(401, "missing or wrong token: send the header 'Authorization: Bearer TOKEN'",
                               {"WWW-Authenticate": "Bearer"})

    return check


async def _localize(request: Request, pool: LocalizerPool, sessions: Sessions, settings: ServeSettings) -> LocalizeAnswer:
    start = time.perf_counter()
    data, fields = await _upload(request, settings.max_upload_bytes)
    params = {**request.query_params, **fields}
    name, session = str(params.get("name") or "upload")[:200], params.get("session") or None
    if session is not None and not valid_session(session):
        raise RequestError(400, "session must be 1-64 characters of A-Z a-z 0-9 _ . -")
    try:
        image = decode_image(data, "image")
    except ImageReadError as err:
        raise RequestError(400, " ".join(str(err).split())) from None
    camera, estimate_focal = _camera(params, image.shape[1], image.shape[0])
    decoded = time.perf_counter()

    def job(localizer):
        near = sessions.get(session) if session else None
        return localizer.localize(image, camera, name=name, estimate_focal=estimate_focal, near=near)

    future = pool.submit(job)
    if future is None:
        raise RequestError(503, f"busy: {pool.capacity} requests running or queued; retry after {settings.retry_after_s} s",
                           {"Retry-After": str(settings.retry_after_s)})
    result = await _within(future, settings.timeout_s - (decoded - start), settings.timeout_s)
    if session and result.status == "ok":
        sessions.put(session, result.R, result.t)
    times = {"total": time.perf_counter() - start, "decode": decoded - start,
             "queue": max(0.0, time.perf_counter() - decoded - result.time_s), **result.stage_times}
    return _answer(result, session, times)


async def _within(future, remaining_s: float, timeout_s: float):
    try:
        return await asyncio.wait_for(asyncio.wrap_future(future), max(0.0, remaining_s))
    except TimeoutError:
        raise RequestError(504, f"no answer within {timeout_s:g} s (queue and pipeline); retry later or raise --timeout") from None
    except RequestError:
        raise
    except Exception as err:
        log.exception("the pipeline raised on a request")
        raise RequestError(500, f"the pipeline failed on this photo ({type(err).__name__}: {' '.join(str(err).split())[:300]}); "
                                "the service goes on, report the photo if it repeats") from None


async def _upload(request: Request, limit: int) -> tuple[bytes, dict[str, str]]:
    """The photo's bytes and the form's other fields: a multipart form's `image` file, or the raw
    body. Reading stops at `limit` bytes (413)."""
    declared = request.headers.get("content-length")
    if declared and declared.isdigit() and int(declared) > limit:
        raise _too_large(limit)
    body = bytearray()
    async for chunk in request.stream():
        body += chunk
        if len(body) > limit:
            raise _too_large(limit)
    if not request.headers.get("content-type", "").startswith("multipart/form-data"):
        return bytes(body), {}
    return await _form_image(request, bytes(body), limit)


async def _form_image(request: Request, body: bytes, limit: int) -> tuple[bytes, dict[str, str]]:
    async def replay():
        return {"type": "http.request", "body": body, "more_body": False}

    try:
        async with Request(request.scope, replay).form(max_files=1, max_fields=20, max_part_size=limit) as form:
            upload = form.get(IMAGE_FIELD)
            if upload is None or isinstance(upload, str):
                raise RequestError(400, f"the form has no file field {IMAGE_FIELD!r}; send the photo as {IMAGE_FIELD}=@photo.jpg")
            fields = {key: value for key, value in form.items() if isinstance(value, str)}
            fields.setdefault("name", upload.filename or "")
            return await upload.read(), fields
    except StarletteHTTPException as err:
        raise RequestError(400, f"malformed multipart form ({err.detail})") from None


def _too_large(limit: int) -> RequestError:
    return RequestError(413, f"upload over {limit} bytes; send a smaller photo (JPEG, at most {limit // 1024 // 1024} MiB)")


def _camera(params: dict, width: int, height: int) -> tuple[Camera | None, bool | None]:
    """The query camera: `intrinsics=fx,fy,cx,cy` (a calibrated PINHOLE camera, focal kept),
    `focal=F` (a guess in pixels, refined with the pose) or neither (COLMAP's guess, refined)."""
    if params.get("intrinsics"):
        values = _numbers(params["intrinsics"], "intrinsics", 4)
        if values[0] <= 0 or values[1] <= 0:
            raise RequestError(400, "intrinsics fx and fy must be positive pixels")
        return Camera("PINHOLE", width, height, np.array(values)), False
    if params.get("focal"):
        (focal,) = _numbers(params["focal"], "focal", 1)
        if focal <= 0:
            raise RequestError(400, "focal must be a positive number of pixels")
        return Camera("SIMPLE_RADIAL", width, height, np.array([focal, width / 2, height / 2, 0.0])), True
    return None, None


def _numbers(text: str, key: str, count: int) -> list[float]:
    try:
        values = [float(part) for part in str(text).split(",")]
    except ValueError:
        values = []
    if len(values) != count or not all(math.isfinite(v) for v in values):
        raise RequestError(400, f"{key} must be {count} comma-separated finite numbers, got {str(text)[:60]!r}")
    return values


def _answer(result, session: str | None, times: dict[str, float]) -> LocalizeAnswer:
    pose = None
    if result.status == "ok":
        pose = Pose(qvec=rotmat_to_qvec(result.R).tolist(), tvec=np.asarray(result.t, float).tolist(),
                    center=camera_center(result.R, result.t).tolist())
    camera = None
    if result.camera is not None:
        camera = CameraOut(model=result.camera.model, width=result.camera.width, height=result.camera.height,
                           params=np.asarray(result.camera.params, float).tolist())
    return LocalizeAnswer(name=result.name, status=result.status, reason=result.reason, pose=pose, camera=camera,
                          confidence=round(float(result.confidence), 4), num_inliers=result.num_inliers,
                          num_matches=result.num_matches, db_images=list(result.db_images), chosen_by=result.chosen_by,
                          session=session, time_s={k: round(v, 4) for k, v in times.items()})


_PARAMETERS = [
    {"name": "intrinsics", "in": "query", "required": False, "schema": {"type": "string"},
     "description": "fx,fy,cx,cy of a calibrated pinhole camera at the photo's size"},
    {"name": "focal", "in": "query", "required": False, "schema": {"type": "number"},
     "description": "a focal length guess in pixels, refined with the pose"},
    {"name": "session", "in": "query", "required": False, "schema": {"type": "string"},
     "description": "one camera's sequence: its previous pose chooses the database images"},
    {"name": "name", "in": "query", "required": False, "schema": {"type": "string"}, "description": "a label echoed back"},
]
_REQUEST_BODY = {
    "required": True,
    "content": {
        "image/jpeg": {"schema": {"type": "string", "format": "binary"}},
        "image/png": {"schema": {"type": "string", "format": "binary"}},
        "multipart/form-data": {"schema": {"type": "object", "required": [IMAGE_FIELD], "properties": {
            IMAGE_FIELD: {"type": "string", "format": "binary"}, "intrinsics": {"type": "string"},
            "focal": {"type": "number"}, "session": {"type": "string"}, "name": {"type": "string"}}}},
    },
}
