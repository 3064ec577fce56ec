"""The daemon's HTTP API and status page (FastAPI; served by uvicorn from `rig daemon`).

Read-only endpoints are open; every mutating one needs `Authorization: Bearer <token>` (the token in
`<data>/daemon/token`). Request bodies are validated (unknown keys, kinds, subject range, sweep sizes) and refused
with a 4xx that says what was wrong; bodies over 16 KiB get 413. Path parameters are checked against fixed patterns
(a capture id, a view name, a frameset number) and the file they name is resolved inside its capture directory, so
no request reaches the filesystem unchecked. The schema is at /openapi.json. Endpoints return their JSON directly
(JSONResponse): the answers are plain dicts already, and skipping FastAPI's response validation and encoder keeps
the status endpoint cheap under many clients.

No `from __future__ import annotations` here: FastAPI reads the annotations of the nested endpoint functions, which
name local objects (the bearer scheme).
"""

import hmac
from pathlib import Path
from typing import Annotated, Any

from fastapi import Depends, FastAPI, Header, HTTPException, Query, Request
from fastapi import Path as PathParam
from fastapi.exceptions import RequestValidationError
from fastapi.responses import FileResponse, JSONResponse, Response, StreamingResponse
from fastapi.security import HTTPAuthorizationCredentials, HTTPBearer
from fastapi.staticfiles import StaticFiles

import rig
from capture.daemon.jobs import STATES, JobConflict, JobNotFound
from capture.daemon.specs import MAX_SUBJECT, JobRequest
from capture.daemon.worker import Daemon
from capture.store import read_manifest
from rig.errors import RigError, StorageError

STATIC = Path(__file__).resolve().parent / "static"
MAX_BODY_BYTES = 16 * 1024
MAX_ID = 2**62  # SQLite integers are 64-bit: larger ids are refused by validation, not by an overflow
CAPTURE_ID_PATTERN = r"^\d{8}T\d{6}-[0-9a-f]{6}$"
VIEW_PATTERN = r"^r\d{1,2}c\d{1,2}$"
JobId = Annotated[int, PathParam(ge=1, le=MAX_ID, description="Job id.")]


class BodyLimit:
    """Pure ASGI middleware: 413 for a request body over `limit` bytes (by Content-Length, or while reading)."""

    def __init__(self, app: Any, limit: int = MAX_BODY_BYTES):
        self.app = app
        self.limit = limit

    async def __call__(self, scope: dict, receive: Any, send: Any) -> None:
        if scope["type"] != "http":
            return await self.app(scope, receive, send)
        for name, value in scope.get("headers", []):
            if name == b"content-length":
                try:
                    too_big = int(value) > self.limit
                except ValueError:
                    too_big = False
                if too_big:
                    return await self._refuse(send)
        received = 0

        async def limited() -> dict:
            nonlocal received
            message = await receive()
            if message["type"] == "http.request":
                received += len(message.get("body", b""))
                if received > self.limit:
                    raise _TooLarge
            return message

        try:
            await self.app(scope, limited, send)
        except _TooLarge:
            await self._refuse(send)

    async def _refuse(self, send: Any) -> None:
        body = f'{{"error": "request body over {self.limit} bytes"}}'.encode()
        await send({"type": "http.response.start", "status": 413, "headers": [(b"content-type", b"application/json")]})
        await send({"type": "http.response.body", "body": body})


class _TooLarge(Exception):
    pass


def _describe_error(error: dict[str, Any]) -> str:
    location = ".".join(str(part) for part in error.get("loc", ()) if part not in ("body",))
    message = str(error.get("msg", "invalid")).removeprefix("Value error, ")
    if "input" in error and not isinstance(error["input"], dict | list):
        message += f" (got {error['input']!r})"
    return f"{location}: {message}" if location else message


def create_app(daemon: Daemon, token: str) -> FastAPI:
    """The application over a started `daemon`; `token` guards the mutating endpoints."""
    app = FastAPI(
        title="rig daemon",
        version=rig.__version__,
        description="The lab capture daemon of the light-field rig: a job queue, the rig's state, a live event "
        "stream (Server-Sent Events at /api/events), the e-stop. Mutating endpoints need "
        "`Authorization: Bearer <token>` (the token is in <data>/daemon/token).",
        docs_url=None,  # the Swagger UI pulls its scripts from a CDN; a lab machine may be offline
        redoc_url=None,
    )
    app.add_middleware(BodyLimit)
    bearer = HTTPBearer(auto_error=False, description="The token in <data>/daemon/token.")

    def authorized(credentials: Annotated[HTTPAuthorizationCredentials | None, Depends(bearer)]) -> None:
        given = credentials.credentials if credentials is not None else ""
        if not given or not hmac.compare_digest(given.encode(), token.encode()):
            what = "no bearer token" if not given else "a wrong bearer token"
            raise HTTPException(
                401,
                f"this endpoint needs Authorization: Bearer <token> (got {what}); the token is in "
                f"{daemon.directory / 'token'}",
                headers={"WWW-Authenticate": "Bearer"},
            )

    Authorized = Depends(authorized)

    @app.exception_handler(RequestValidationError)
    async def _invalid(request: Request, exc: RequestValidationError) -> JSONResponse:
        errors = exc.errors()
        summary = "; ".join(_describe_error(e) for e in errors[:5])
        return JSONResponse({"error": f"invalid request: {summary}", "detail": jsonable(errors)}, status_code=422)

    @app.exception_handler(JobNotFound)
    async def _not_found(request: Request, exc: JobNotFound) -> JSONResponse:
        return JSONResponse({"error": str(exc)}, status_code=404)

    @app.exception_handler(JobConflict)
    async def _conflict(request: Request, exc: JobConflict) -> JSONResponse:
        return JSONResponse({"error": str(exc)}, status_code=409)

    @app.exception_handler(HTTPException)
    async def _http(request: Request, exc: HTTPException) -> JSONResponse:
        return JSONResponse({"error": exc.detail, "detail": exc.detail}, exc.status_code, headers=exc.headers)

    # --- the page ---------------------------------------------------------------------------------------------------
    @app.get("/", include_in_schema=False)
    def index() -> FileResponse:
        return FileResponse(STATIC / "index.html", headers={"Cache-Control": "no-cache"})

    app.mount("/static", StaticFiles(directory=STATIC), name="static")

    # --- state ------------------------------------------------------------------------------------------------------
    @app.get("/api/status", summary="The daemon's state (idle, busy, paused, estop), the running job, the rig")
    def status() -> JSONResponse:
        return JSONResponse(daemon.status())

    @app.post("/api/pause", dependencies=[Authorized], summary="Hold the queue and the running capture")
    def pause() -> JSONResponse:
        return JSONResponse(daemon.pause())

    @app.post("/api/resume", dependencies=[Authorized], responses={409: {"description": "e-stopped"}})
    def resume() -> JSONResponse:
        return JSONResponse(daemon.resume())

    @app.post("/api/estop", dependencies=[Authorized], summary="Emergency stop: turntable held, capture aborted")
    def estop() -> JSONResponse:
        return JSONResponse(daemon.estop("e-stop pressed (POST /api/estop)"))

    @app.post("/api/estop/clear", dependencies=[Authorized], responses={409: {"description": "not e-stopped"}})
    def clear_estop() -> JSONResponse:
        return JSONResponse(daemon.clear_estop())

    # --- jobs -------------------------------------------------------------------------------------------------------
    @app.post("/api/jobs", status_code=202, dependencies=[Authorized], summary="Queue a capture job")
    def submit(request: JobRequest) -> JSONResponse:
        event_id = daemon.hub.last_id
        job = daemon.submit(request)
        return JSONResponse({"id": job.id, "state": job.state, "job": job.to_json(), "event_id": event_id}, 202)

    @app.get("/api/jobs", summary="Jobs in queue order (or newest first)")
    def jobs(
        state: Annotated[str | None, Query(pattern="^(" + "|".join(STATES) + ")$")] = None,
        limit: Annotated[int, Query(ge=1, le=1000)] = 200,
        newest_first: bool = False,
    ) -> JSONResponse:
        found = daemon.queue.list(state, limit, newest_first) if daemon.queue else []
        return JSONResponse(
            {"jobs": [daemon.job(j.id).to_json() if j.state == "running" else j.to_json() for j in found]}
        )

    @app.get("/api/jobs/{job_id}", responses={404: {"description": "no such job"}})
    def job(job_id: JobId) -> JSONResponse:
        return JSONResponse(daemon.job(job_id).to_json())

    @app.post(
        "/api/jobs/{job_id}/cancel",
        dependencies=[Authorized],
        responses={404: {"description": "no such job"}, 409: {"description": "the job already ended"}},
    )
    def cancel(job_id: JobId) -> JSONResponse:
        return JSONResponse(daemon.cancel(job_id).to_json())

    @app.get("/api/events", summary="Server-Sent Events: status, job, progress, thumbnail")
    async def events(
        job: Annotated[int | None, Query(ge=1, le=MAX_ID, description="Only this job's events.")] = None,
        since: Annotated[int | None, Query(ge=0, le=MAX_ID, description="Replay the events after this id.")] = None,
        last_event_id: Annotated[str | None, Header(max_length=20)] = None,
    ) -> StreamingResponse:
        if since is None and last_event_id is not None and last_event_id.isdigit():
            since = int(last_event_id)
        return StreamingResponse(
            daemon.hub.stream(since, job),
            media_type="text/event-stream",
            headers={"Cache-Control": "no-cache", "X-Accel-Buffering": "no"},
        )

    # --- the contact sheet and the captures -------------------------------------------------------------------------
    @app.get("/api/thumbnails", summary="The version of every view's latest thumbnail")
    def thumbnails() -> JSONResponse:
        return JSONResponse({"views": daemon.thumbnails.versions()})

    @app.get("/api/thumbnails/{view}", responses={200: {"content": {"image/jpeg": {}}}, 404: {}})
    def thumbnail(view: Annotated[str, PathParam(pattern=VIEW_PATTERN)]) -> Response:
        found = daemon.thumbnails.get(view)
        if found is None:
            raise HTTPException(404, f"no frame from {view} yet")
        return Response(found.jpeg, media_type="image/jpeg", headers={"Cache-Control": "max-age=3600"})

    @app.get("/api/captures", summary="Captures in the catalog, newest first")
    def captures(
        limit: Annotated[int, Query(ge=1, le=500)] = 20,
        subject: Annotated[int | None, Query(ge=1, le=MAX_SUBJECT)] = None,
    ) -> JSONResponse:
        return JSONResponse({"captures": daemon.store.catalog.captures(subject, limit)})

    def capture_dir(capture_id: str) -> Path:
        try:
            return daemon.store.find(capture_id)
        except StorageError as exc:
            raise HTTPException(404, str(exc)) from None

    @app.get("/api/captures/{capture_id}", responses={404: {"description": "no such capture"}})
    def capture(capture_id: Annotated[str, PathParam(pattern=CAPTURE_ID_PATTERN)]) -> JSONResponse:
        directory = capture_dir(capture_id)
        try:
            return JSONResponse({"capture_dir": str(directory), "manifest": read_manifest(directory)})
        except RigError as exc:
            raise HTTPException(404, str(exc)) from None

    @app.get(
        "/api/captures/{capture_id}/frames/{index}/{view}",
        responses={200: {"content": {"image/png": {}, "image/jpeg": {}}}, 404: {}},
    )
    def frame(
        capture_id: Annotated[str, PathParam(pattern=CAPTURE_ID_PATTERN)],
        index: Annotated[int, PathParam(ge=0, le=9999)],
        view: Annotated[str, PathParam(pattern=VIEW_PATTERN)],
    ) -> FileResponse:
        directory = capture_dir(capture_id).resolve()
        for extension, media in (("png", "image/png"), ("jpg", "image/jpeg")):
            path = (directory / "frames" / f"{index:03d}" / f"{view}.{extension}").resolve()
            if path.is_relative_to(directory) and path.is_file():
                return FileResponse(path, media_type=media)
        raise HTTPException(404, f"capture {capture_id} has no frame {index:03d}/{view}")

    return app


def jsonable(errors: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """Validation errors with their context made JSON-safe (pydantic puts exception objects there)."""
    clean = []
    for error in errors:
        item = {k: v for k, v in error.items() if k in ("type", "loc", "msg")}
        if "input" in error and isinstance(error["input"], str | int | float | bool | None):
            item["input"] = error["input"]
        clean.append(item)
    return clean
