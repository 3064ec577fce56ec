"""The daemon's HTTP API and status page (FastAPI; served by uvicorn from `rig daemon`).

Every endpoint under /api needs `Authorization: Bearer <token>` (the token in `<data>/daemon/token`), reads
included (frames and thumbnails are photos of people; manifests, jobs, captures and events name subjects), except
`GET /api/hello` (the challenge by which a client makes the daemon prove it holds the token before sending it) and
`GET /api/status`, which without the token tells only the state and the rig's grid (no data root, pid, config
path or job). Every request must name the daemon by its address in its `Host` header (the IP literal it reached, a
localhost name on loopback, the machine's host name, or an allowed name): anything else gets 421, which stops DNS
rebinding (a page of attacker.example resolved to 127.0.0.1). Request bodies are validated (unknown keys, kinds,
strict types: no true for 1, no NaN; the CLI's ranges from rig.values) and refused with a 4xx that says what was
wrong; bodies over 16 KiB get 413, chunked ones included (a photo for a match job, POST /api/uploads, may be
8 MiB, sent as base64 in JSON: that route alone has the larger limit). Path parameters are checked against fixed
patterns (a capture id, a view name, a frameset number, a result's id and file) and the file they name is resolved
inside its capture or result directory, so no request reaches the filesystem unchecked. The schema is at
/openapi.json. Endpoints return their JSON directly (JSONResponse): the answers are plain dicts already, and skipping
FastAPI's response validation and encoder keeps the status endpoint cheap under many clients.

No `from __future__ import annotations` here: FastAPI reads the annotations of the nested endpoint functions, which
name local objects (the bearer scheme).
"""

import base64
import binascii
import contextlib
import hashlib
import hmac
import ipaddress
import math
import re
import secrets
import socket
from collections.abc import Iterable
from pathlib import Path
from typing import Annotated, Any

from fastapi import Depends, FastAPI, Header, HTTPException, Query, Request
from fastapi import Path as PathParam
from fastapi.exceptions import RequestValidationError
from fastapi.responses import FileResponse, JSONResponse, Response, StreamingResponse
from fastapi.security import HTTPAuthorizationCredentials, HTTPBearer
from fastapi.staticfiles import StaticFiles
from pydantic import BaseModel, ConfigDict, Field

import rig
from capture.daemon.jobs import STATES
from capture.daemon.lock import token_proof
from capture.daemon.specs import MAX_SUBJECT, JobRequest
from capture.daemon.worker import RESULT_AREAS, UPLOADS, Daemon
from capture.store import read_manifest, verify_capture
from rig.errors import JobConflict, JobNotFound, RigError, StorageError

STATIC = Path(__file__).resolve().parent / "static"
MAX_BODY_BYTES = 16 * 1024
# A photo for a match job: POST /api/uploads, JSON with the image in base64 (4/3 of its size); only that route
MAX_UPLOAD_BYTES = 8 * 1024 * 1024  # the image file
MAX_UPLOAD_BODY_BYTES = MAX_UPLOAD_BYTES * 4 // 3 + 4096  # its base64 and the JSON around it
MAX_UPLOAD_PIXELS = 40_000_000
UPLOAD_PATH = "/api/uploads"
RESULT_ID_PATTERN = r"^[A-Za-z0-9][A-Za-z0-9_.-]{0,79}$"
RESULT_FILE_PATTERN = r"^[A-Za-z0-9_][A-Za-z0-9_.-]{0,79}(/[A-Za-z0-9_][A-Za-z0-9_.-]{0,79}){0,3}$"
RESULT_MEDIA = {
    ".png": "image/png",
    ".jpg": "image/jpeg",
    ".json": "application/json",
    ".html": "text/html; charset=utf-8",
    ".mp4": "video/mp4",
    ".ply": "application/octet-stream",
    ".txt": "text/plain; charset=utf-8",
}
RESULT_DOCUMENTS = {  # the JSON document that says what a result is
    "calibrations": "calibration.json",
    "models": "model.json",
    "matches": "match.json",
    "morphs": "morph.json",
    "lumigraphs": "cameras.json",
}
MAX_LISTED_FILES = 5000
MAX_ID = 2**62  # SQLite integers are 64-bit: larger ids are refused by validation, not by an overflow
CAPTURE_ID_PATTERN = r"^\d{8}T\d{6}-[0-9a-f]{6}$"
VIEW_PATTERN = r"^r\d{1,2}c\d{1,2}$"
NONCE_PATTERN = r"^[0-9a-f]{32,128}$"
LOCALHOST_NAMES = ("localhost", "localhost.")
JobId = Annotated[int, PathParam(ge=1, le=MAX_ID, description="Job id.")]
TOKEN_HELP = (
    "the token was printed when the daemon first started; it is kept in the daemon's data root (daemon/token), "
    "readable only by the daemon's user"
)


def exposure_warning(host: str, port: int) -> str | None:
    """What `rig daemon --host HOST` must print when HOST is not loopback (None on loopback): what is exposed."""
    if _is_loopback(host):
        return None
    return (
        f"warning: listening on {host}:{port}, beyond loopback: anyone who can reach this port sees the status page "
        "and the daemon's state (idle/busy/paused/e-stop, the rig's name and camera grid). Frames and thumbnails "
        "(photos of subjects), manifests, jobs, captures, the event stream and every action need the token, but "
        "plain HTTP carries it unencrypted: anyone on the network path can read it and the photos. Prefer the "
        "default 127.0.0.1 and an SSH tunnel (ssh -L 8470:127.0.0.1:8470 this-host). Browsers must name this "
        "machine by its IP address or host name (other Host headers get 421)."
    )


def _is_loopback(host: str) -> bool:
    if host.strip("[]").lower() in LOCALHOST_NAMES:
        return True
    try:
        return ipaddress.ip_address(host.strip("[]")).is_loopback
    except ValueError:
        return False


class HostCheck:
    """Pure ASGI middleware: 421 unless the Host header names this daemon (DNS rebinding: a browser that reached
    127.0.0.1 through attacker.example sends Host: attacker.example). Accepted: the IP literal of the daemon's end
    of the connection, localhost names when that end is loopback, and `names` (the machine's host name, names the
    operator allows). The port is not compared: an SSH tunnel's local port differs from the daemon's."""

    def __init__(self, app: Any, names: Iterable[str] = ()):
        self.app = app
        self.names = {name.lower().rstrip(".") for name in names if name}

    def allowed(self, host_header: str, server: tuple[str, int] | None) -> bool:
        name = host_header.strip().lower()
        if name.startswith("["):  # [v6]:port
            name = name[1 : name.find("]")] if "]" in name else ""
        elif name.count(":") == 1:
            name = name.rsplit(":", 1)[0]
        elif ":" in name:
            return False  # an unbracketed IPv6 literal is not a valid Host
        if not name:
            return False
        local = server[0] if server else None
        try:
            literal = ipaddress.ip_address(name)
        except ValueError:
            literal = None
        if literal is not None:
            try:
                return local is not None and literal == ipaddress.ip_address(local)
            except ValueError:
                return False
        if name.rstrip(".") in ("localhost",):
            return local is not None and _is_loopback(local)
        return name.rstrip(".") in self.names

    async def __call__(self, scope: dict, receive: Any, send: Any) -> None:
        if scope["type"] != "http":
            return await self.app(scope, receive, send)
        host = next((value for name, value in scope.get("headers", []) if name == b"host"), None)
        text = host.decode("latin-1") if host is not None else ""
        if self.allowed(text, scope.get("server")):
            return await self.app(scope, receive, send)
        status = 421 if host is not None else 400
        message = (
            f"Host {text!r} does not name this rig daemon: open it by its address (e.g. http://127.0.0.1:PORT/ on "
            "this machine); requests through other names are refused (DNS rebinding)"
            if host is not None
            else "no Host header: name the rig daemon by its address"
        )
        await _send_json(send, status, {"error": message})


async def _send_json(send: Any, status: int, content: dict[str, Any]) -> None:
    import json

    body = json.dumps(content).encode()
    headers = [(b"content-type", b"application/json"), (b"content-length", str(len(body)).encode())]
    await send({"type": "http.response.start", "status": status, "headers": headers})
    await send({"type": "http.response.body", "body": body})


class BodyLimit:
    """Pure ASGI middleware: 413 for a request body over `limit` bytes (over `limits[path]` for the routes given
    one: the photo upload), by Content-Length or (a chunked body) while reading it. The body is read in full here,
    before the application sees it, so the refusal is never turned into another error by the application's own
    body parsing."""

    def __init__(self, app: Any, limit: int = MAX_BODY_BYTES, limits: dict[str, int] | None = None):
        self.app = app
        self.limit = limit
        self.limits = dict(limits or {})

    async def __call__(self, scope: dict, receive: Any, send: Any) -> None:
        if scope["type"] != "http":
            return await self.app(scope, receive, send)
        limit = self.limits.get(scope.get("path", ""), self.limit)
        for name, value in scope.get("headers", []):
            if name == b"content-length":
                try:
                    too_big = int(value) > limit
                except ValueError:
                    too_big = False
                if too_big:
                    return await self._refuse(send, limit, scope)
        chunks: list[bytes] = []
        received = 0
        while True:
            message = await receive()
            if message["type"] != "http.request":  # the client went away
                return
            chunk = message.get("body", b"")
            received += len(chunk)
            if received > limit:
                return await self._refuse(send, limit, scope)
            chunks.append(chunk)
            if not message.get("more_body", False):
                break
        replayed = False

        async def buffered() -> dict:
            nonlocal replayed
            if not replayed:
                replayed = True
                return {"type": "http.request", "body": b"".join(chunks), "more_body": False}
            return await receive()  # after the body: http.disconnect, which streaming responses wait for

        await self.app(scope, buffered, send)

    async def _refuse(self, send: Any, limit: int, scope: dict) -> None:
        message = f"request body over {limit} bytes"
        if scope.get("path") == UPLOAD_PATH:
            message = (
                f"the upload is over {limit} bytes: a photo is at most {MAX_UPLOAD_BYTES // (1024 * 1024)} MiB "
                "(sent as base64 in JSON); scale it down or send it as JPEG (the model's views are far smaller)"
            )
        await _send_json(send, 413, {"error": message})


def _describe_error(error: dict[str, Any]) -> str:
    location = ".".join(str(part) for part in error.get("loc", ()) if part not in ("body",))
    message = str(error.get("msg", "invalid")).removeprefix("Value error, ")
    if "input" in error and not isinstance(error["input"], dict | list):
        message += f" (got {error['input']!r})"
    return f"{location}: {message}" if location else message


def create_app(daemon: Daemon, token: str, allowed_hosts: Iterable[str] = ()) -> FastAPI:
    """The application over a started `daemon`; `token` guards every endpoint but the challenge and the public part
    of the status. `allowed_hosts`: host names besides the IP literals, localhost and this machine's host name that
    a request's Host header may give (e.g. a DNS alias of the lab machine)."""
    app = FastAPI(
        title="rig daemon",
        version=rig.__version__,
        description="The lab capture daemon of the light-field rig: a job queue, the rig's state, a live event "
        "stream (Server-Sent Events at /api/events), the e-stop. Mutating endpoints need "
        "`Authorization: Bearer <token>` (the token is in <data>/daemon/token).",
        docs_url=None,  # the Swagger UI pulls its scripts from a CDN; a lab machine may be offline
        redoc_url=None,
    )
    app.add_middleware(BodyLimit, limits={UPLOAD_PATH: MAX_UPLOAD_BODY_BYTES})
    app.add_middleware(HostCheck, names=[socket.gethostname(), *allowed_hosts])  # added last: runs first
    bearer = HTTPBearer(auto_error=False, description="The token in <data>/daemon/token.")

    def check_token(credentials: HTTPAuthorizationCredentials | None, needed: bool) -> bool:
        """True for the right token; 401 for a wrong one, and for none where `needed`."""
        given = credentials.credentials if credentials is not None else ""
        if given and hmac.compare_digest(given.encode(), token.encode()):
            return True
        if not given and not needed:
            return False
        what = "no bearer token" if not given else "a wrong bearer token"
        raise HTTPException(
            401,
            f"this endpoint needs Authorization: Bearer <token> (got {what}); {TOKEN_HELP}",
            headers={"WWW-Authenticate": "Bearer"},
        )

    def authorized(credentials: Annotated[HTTPAuthorizationCredentials | None, Depends(bearer)]) -> None:
        check_token(credentials, needed=True)

    def optional_token(credentials: Annotated[HTTPAuthorizationCredentials | None, Depends(bearer)]) -> bool:
        return check_token(credentials, needed=False)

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
    @app.get(
        "/api/hello",
        summary="A client's challenge: the daemon proves it holds the token (before the client sends it)",
    )
    def hello(
        request: Request,
        nonce: Annotated[str, Query(pattern=NONCE_PATTERN, description="The client's random nonce, hex.")],
    ) -> JSONResponse:
        server = request.scope.get("server") or ("", 0)
        server_nonce = secrets.token_hex(16)
        return JSONResponse(
            {
                "service": "rig daemon",
                "version": rig.__version__,
                "server_nonce": server_nonce,
                "proof": token_proof(token, nonce, server_nonce, (server[0], server[1])),
            }
        )

    @app.get(
        "/api/status",
        summary="The daemon's state (idle, busy, paused, estop); with the token also the running job, queue, daemon",
    )
    def status(full: Annotated[bool, Depends(optional_token)]) -> JSONResponse:
        answer = daemon.status()
        return JSONResponse(answer if full else public_status(answer))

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
    @app.post("/api/jobs", status_code=202, dependencies=[Authorized], summary="Queue a capture or processing job")
    def submit(request: JobRequest) -> JSONResponse:
        event_id = daemon.hub.last_id
        job = daemon.submit(request)
        return JSONResponse({"id": job.id, "state": job.state, "job": job.to_json(), "event_id": event_id}, 202)

    @app.get("/api/jobs", summary="Jobs in queue order (or newest first)", dependencies=[Authorized])
    def jobs(
        state: Annotated[str | None, Query(pattern="^(" + "|".join(STATES) + ")$")] = None,
        limit: Annotated[int, Query(ge=1, le=1000)] = 200,
        newest_first: bool = False,
    ) -> JSONResponse:
        found = daemon.queue.list(state, limit, newest_first) if daemon.queue else []
        return JSONResponse(
            {"jobs": [daemon.job(j.id).to_json() if j.state == "running" else j.to_json() for j in found]}
        )

    @app.get("/api/jobs/{job_id}", responses={404: {"description": "no such job"}}, dependencies=[Authorized])
    def job(job_id: JobId) -> JSONResponse:
        return JSONResponse(daemon.job(job_id).to_json())

    @app.post(
        "/api/jobs/{job_id}/cancel",
        dependencies=[Authorized],
        responses={404: {"description": "no such job"}, 409: {"description": "the job already ended"}},
    )
    def cancel(job_id: JobId) -> JSONResponse:
        return JSONResponse(daemon.cancel(job_id).to_json())

    guided_errors = {404: {"description": "no such job"}, 409: {"description": "not a running guided job"}}

    @app.post(
        "/api/jobs/{job_id}/take",
        status_code=202,
        dependencies=[Authorized],
        responses=guided_errors,
        summary="A guided calibration job: take the next frameset (the terminal's Enter)",
    )
    def take(job_id: JobId) -> JSONResponse:
        return JSONResponse(daemon.guided_take(job_id), 202)

    @app.post(
        "/api/jobs/{job_id}/stop",
        dependencies=[Authorized],
        responses=guided_errors,
        summary="A guided calibration job: finish after the frameset in progress, the capture complete (q)",
    )
    def stop(job_id: JobId) -> JSONResponse:
        return JSONResponse(daemon.guided_stop(job_id).to_json())

    @app.get("/api/events", summary="Server-Sent Events: status, job, progress, thumbnail", dependencies=[Authorized])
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
    @app.get("/api/thumbnails", summary="The version of every view's latest thumbnail", dependencies=[Authorized])
    def thumbnails() -> JSONResponse:
        return JSONResponse({"views": daemon.thumbnails.versions()})

    @app.get(
        "/api/thumbnails/{view}", responses={200: {"content": {"image/jpeg": {}}}, 404: {}}, dependencies=[Authorized]
    )
    def thumbnail(view: Annotated[str, PathParam(pattern=VIEW_PATTERN)]) -> Response:
        found = daemon.thumbnails.get(view)
        if found is None:
            raise HTTPException(404, f"no frame from {view} yet")
        return Response(found.jpeg, media_type="image/jpeg", headers={"Cache-Control": "private, max-age=3600"})

    @app.get("/api/captures", summary="Captures in the catalog, newest first", dependencies=[Authorized])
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

    @app.get(
        "/api/captures/{capture_id}", responses={404: {"description": "no such capture"}}, dependencies=[Authorized]
    )
    def capture(capture_id: Annotated[str, PathParam(pattern=CAPTURE_ID_PATTERN)]) -> JSONResponse:
        directory = capture_dir(capture_id)
        try:
            return JSONResponse({"capture_dir": str(directory), "manifest": read_manifest(directory)})
        except RigError as exc:
            raise HTTPException(404, str(exc)) from None

    @app.get(
        "/api/captures/{capture_id}/frames/{index}/{view}",
        dependencies=[Authorized],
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

    @app.get(
        "/api/captures/{capture_id}/verify",
        responses={404: {"description": "no such capture"}},
        dependencies=[Authorized],
        summary="Re-hash every file the capture's manifest lists: the problems found (none: intact)",
    )
    def verify(capture_id: Annotated[str, PathParam(pattern=CAPTURE_ID_PATTERN)]) -> JSONResponse:
        directory = capture_dir(capture_id)
        try:
            problems = verify_capture(directory)
        except RigError as exc:
            raise HTTPException(404, str(exc)) from None
        return JSONResponse({"capture_id": capture_id, "intact": not problems, "problems": problems[:500]})

    # --- photos for match jobs ----------------------------------------------------------------------------------------
    @app.post(
        UPLOAD_PATH,
        status_code=201,
        dependencies=[Authorized],
        responses={413: {"description": "over the upload limit"}, 422: {"description": "not a PNG or JPEG image"}},
        summary="Upload a photo (PNG or JPEG, base64 in JSON) for a match job; its upload id names it there",
    )
    def upload(body: UploadRequest) -> JSONResponse:
        return JSONResponse(store_upload(daemon.store.root, body.image_base64), 201)

    # --- results of processing jobs -----------------------------------------------------------------------------------
    Area = Annotated[str, PathParam(pattern="^(" + "|".join(RESULT_AREAS) + ")$", description="What kind of result.")]
    ResultId = Annotated[str, PathParam(pattern=RESULT_ID_PATTERN, description="The result's id (its folder).")]

    def result_dir(area: str, result_id: str) -> Path:
        base = (daemon.store.root / area).resolve()
        directory = (base / result_id).resolve()
        if not directory.is_relative_to(base) or not directory.is_dir() or result_id.endswith(".partial"):
            raise HTTPException(404, f"no {area[:-1]} {result_id!r} in the data root (GET /api/results/{area})")
        return directory

    @app.get("/api/results/{area}", dependencies=[Authorized], summary="Results of one kind, newest first")
    def results(area: Area, limit: Annotated[int, Query(ge=1, le=500)] = 50) -> JSONResponse:
        base = daemon.store.root / area
        found = []
        if base.is_dir():
            for entry in base.iterdir():
                if entry.is_dir() and not entry.name.startswith(".") and not entry.name.endswith(".partial"):
                    found.append((entry.stat().st_mtime, entry))
        found.sort(key=lambda item: (-item[0], item[1].name))
        return JSONResponse({"area": area, "results": [_result_entry(area, p) for _, p in found[:limit]]})

    @app.get(
        "/api/results/{area}/{result_id}",
        dependencies=[Authorized],
        responses={404: {"description": "no such result"}},
        summary="One result: its document (calibration.json, model.json, match.json, morph.json, cameras.json) and "
        "its files",
    )
    def result(area: Area, result_id: ResultId) -> JSONResponse:
        directory = result_dir(area, result_id)
        files = []
        for path in sorted(directory.rglob("*")):
            relative = path.relative_to(directory).as_posix()
            if path.is_file() and path.suffix in RESULT_MEDIA and re.fullmatch(RESULT_FILE_PATTERN, relative):
                files.append(relative)
                if len(files) >= MAX_LISTED_FILES:
                    break
        return JSONResponse({**_result_entry(area, directory), "files": files})

    @app.get(
        "/api/results/{area}/{result_id}/files/{name:path}",
        dependencies=[Authorized],
        responses={200: {"content": {m: {} for m in set(RESULT_MEDIA.values())}}, 404: {}},
        summary="One file of a result (report.html, a figure, a view, the video)",
    )
    def result_file(area: Area, result_id: ResultId, name: str) -> FileResponse:
        if not re.fullmatch(RESULT_FILE_PATTERN, name) or Path(name).suffix not in RESULT_MEDIA:
            raise HTTPException(404, f"{name!r} is not a file a result serves ({', '.join(RESULT_MEDIA)})")
        directory = result_dir(area, result_id)
        path = (directory / name).resolve()
        if not path.is_relative_to(directory) or not path.is_file():
            raise HTTPException(404, f"{area}/{result_id} has no file {name}")
        headers = {"X-Content-Type-Options": "nosniff", "Cache-Control": "private, max-age=60"}
        if path.suffix == ".html":
            headers["Content-Security-Policy"] = "default-src 'none'; img-src 'self' data:; style-src 'unsafe-inline'"
        return FileResponse(path, media_type=RESULT_MEDIA[path.suffix], headers=headers)

    return app


class UploadRequest(BaseModel):
    """A photo for a match job: the PNG or JPEG file's bytes in base64 (standard alphabet, padded)."""

    model_config = ConfigDict(extra="forbid")
    image_base64: str = Field(strict=True, min_length=8, max_length=MAX_UPLOAD_BODY_BYTES)


def store_upload(data_root: Path, encoded: str) -> dict[str, Any]:
    """Decode, check and keep an uploaded photo as <data>/daemon/uploads/<upload id>.png|.jpg (the id: the first
    16 hex digits of its sha256, so the same photo is kept once). 422 for what is not a PNG or JPEG image."""
    import cv2
    import numpy as np

    from rig.atomic import write_atomic

    try:
        data = base64.b64decode(encoded, validate=True)
    except (binascii.Error, ValueError):
        raise HTTPException(422, "image_base64: not base64 (standard alphabet, padded)") from None
    if len(data) > MAX_UPLOAD_BYTES:
        raise HTTPException(413, f"image_base64: the photo is {len(data)} bytes, over {MAX_UPLOAD_BYTES}")
    if data.startswith(b"\x89PNG\r\n\x1a\n"):
        suffix = ".png"
    elif data.startswith(b"\xff\xd8\xff"):
        suffix = ".jpg"
    else:
        raise HTTPException(422, "image_base64: not a PNG or JPEG file (send the photo's file as it is)")
    header = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_REDUCED_COLOR_8)
    if header is None:
        raise HTTPException(422, f"image_base64: a damaged {suffix[1:].upper()} file (it does not decode)")
    image = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR)
    if image is None or image.shape[0] * image.shape[1] > MAX_UPLOAD_PIXELS:
        raise HTTPException(422, f"image_base64: the photo does not decode within {MAX_UPLOAD_PIXELS} pixels")
    digest = hashlib.sha256(data).hexdigest()
    upload_id = digest[:16]
    path = data_root / "daemon" / UPLOADS / f"{upload_id}{suffix}"
    if not path.is_file():
        try:
            path.parent.mkdir(parents=True, exist_ok=True, mode=0o700)
            write_atomic(path, data, mode=0o600)
        except OSError as exc:
            raise HTTPException(507, f"cannot keep the upload in {path.parent}: {exc.strerror or exc}") from None
    height, width = image.shape[:2]
    return {"upload_id": upload_id, "sha256": digest, "bytes": len(data), "size": [width, height], "format": suffix[1:]}


def _result_entry(area: str, directory: Path) -> dict[str, Any]:
    """{area, id, created, document}: the result's JSON document as written (None while it has none: unfinished)."""
    import json

    document: Any = None
    with contextlib.suppress(OSError, ValueError):  # unfinished: no document yet
        document = json.loads((directory / RESULT_DOCUMENTS[area]).read_text())
    if area == "lumigraphs" and isinstance(document, dict):
        document = {"views": document.get("views"), "depth_scale_m": document.get("depth_scale_m")}
    created = document.get("created") if isinstance(document, dict) else None
    return {"area": area, "id": directory.name, "created": created, "document": document}


def public_status(status: dict[str, Any]) -> dict[str, Any]:
    """What /api/status tells a caller without the token: the state and the rig's grid, nothing that names a file,
    a process, a subject or a job."""
    rig_info = status.get("rig", {})
    return {
        "state": status.get("state"),
        "paused": status.get("paused"),
        "estop": status.get("estop"),
        "rig": {key: rig_info[key] for key in ("name", "backend", "rows", "cols", "views") if key in rig_info},
        "daemon": {"version": status.get("daemon", {}).get("version")},
        "authorized": False,
    }


def jsonable(errors: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """Validation errors with their context made JSON-safe (pydantic puts exception objects there; a NaN or
    Infinity given is echoed as text: JSON has no such number)."""
    clean = []
    for error in errors:
        item = {k: v for k, v in error.items() if k in ("type", "loc", "msg")}
        value = error.get("input")
        if isinstance(value, float) and not math.isfinite(value):
            item["input"] = repr(value)
        elif "input" in error and isinstance(value, str | int | float | bool | None):
            item["input"] = value
        clean.append(item)
    return clean
