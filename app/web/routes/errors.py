"""One JSON error shape for every error the web tool returns: ``{"ok": false, "error": "...", "status": N}``.

Errors raised on purpose map to statuses by class through :data:`app.errors.ERROR_TABLE` (the
table the command line's exit codes come from): not found -> 404, invalid argument -> 422,
conflict / busy project -> 409, disk full -> 507, database locked -> 503. Request validation
errors become one sentence naming the field (422), so bad input never ends in a 500.
"""

from __future__ import annotations

import logging

from fastapi import FastAPI, Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse
from pydantic import BaseModel
from starlette.exceptions import HTTPException as StarletteHTTPException

from app.errors import USER_ERRORS, http_status

log = logging.getLogger("sfl.web")


class ErrorBody(BaseModel):
    """What every error response holds."""

    ok: bool = False
    """Always false."""
    error: str
    """One sentence for a person."""
    status: int
    """The HTTP status, repeated."""


ERROR_RESPONSES = {code: {"model": ErrorBody, "description": text} for code, text in (
    (400, "the request could not be read"), (404, "no such project, pair, fit, job, export or view"),
    (405, "the method is not allowed on this route (the Allow header lists the ones that are)"),
    (409, "the project's state refuses it (busy, changed since, being labelled)"),
    (422, "a parameter or field is invalid (the message names it)"),
    (503, "the project database or its disk failed, or the database is busy"), (507, "the disk is full"))}
"""The ``responses=`` entry of routers, so /docs shows the error shape."""

MAX_MESSAGE = 2000
"""The longest error message sent (longer ones are cut, saying so)."""


def error_response(status: int, message: str, headers: dict | None = None) -> JSONResponse:
    """The one error shape, as a response (the message at most :data:`MAX_MESSAGE` characters)."""
    if len(message) > MAX_MESSAGE:
        message = message[:MAX_MESSAGE] + f"... ({len(message) - MAX_MESSAGE:,} more characters)"
    return JSONResponse({"ok": False, "error": message, "status": status}, status_code=status, headers=headers)


def _field(loc: tuple) -> str:
    where = {"query": "query parameter", "path": "path parameter", "body": "field"}.get(str(loc[0]), str(loc[0]))
    rest = ".".join(str(p) for p in loc[1:])
    return f"{where} {rest!r}" if rest else ("the request body" if loc[0] == "body" else where)


def validation_message(exc: RequestValidationError) -> str:
    """One sentence per problem, e.g. ``field 'prob_noise': must be <= 0.3 (got 0.5)``."""
    parts = []
    for err in exc.errors()[:5]:
        msg = str(err.get("msg", "is invalid"))
        if msg.startswith("Input should be "):
            msg = "must be " + msg[len("Input should be "):]
        got = err.get("input")
        shown = "" if err.get("type") == "missing" or isinstance(got, (dict, list)) else f" (got {got!r})"
        parts.append(f"{_field(tuple(err.get('loc', ('body',))))}: {msg}{shown}")
    return "; ".join(parts) or "the request is invalid"


def install_error_handlers(app: FastAPI) -> None:
    """Register the handlers that give every error the one shape."""

    @app.exception_handler(StarletteHTTPException)
    async def http_error(request: Request, exc: StarletteHTTPException) -> JSONResponse:
        message = exc.detail if isinstance(exc.detail, str) else "request failed"
        if exc.status_code == 404 and message == "Not Found":
            message = f"no such route: {request.method} {request.url.path}"
        elif exc.status_code == 405:
            allowed = (exc.headers or {}).get("Allow", "")
            message = f"method {request.method} is not allowed on {request.url.path}" + (
                f" (allowed: {allowed})" if allowed else "")
        return error_response(exc.status_code, message, headers=exc.headers)

    @app.exception_handler(RequestValidationError)
    async def invalid_request(request: Request, exc: RequestValidationError) -> JSONResponse:
        return error_response(422, validation_message(exc))

    async def user_error(request: Request, exc: Exception) -> JSONResponse:
        status = http_status(exc)
        if status == 500:
            log.error("error on %s %s: %s", request.method, request.url.path, exc)
        return error_response(status, str(exc))

    for cls in USER_ERRORS:
        app.add_exception_handler(cls, user_error)

    @app.exception_handler(Exception)
    async def internal(request: Request, exc: Exception) -> JSONResponse:
        import sqlite3

        log.exception("error on %s %s", request.method, request.url.path)
        if isinstance(exc, sqlite3.Error):
            return error_response(503, "the project database could not be read or written "
                                       f"({str(exc)[:200]}); nothing more was changed, see the server log")
        if isinstance(exc, OSError):
            return error_response(503, f"a project file could not be read or written "
                                       f"({exc.strerror or type(exc).__name__}); see the server log")
        return error_response(500, f"internal error ({type(exc).__name__}); the server log has the details")
