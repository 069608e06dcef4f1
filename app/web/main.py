"""The web tool: ``create_app(settings)`` builds the FastAPI app (JSON API under ``/api``, pages,
the package data folder ``app/web/static/`` at ``/static``), every request checked for the access
token (:mod:`app.web.access`, the token in ``app.state.access_token``); its lifespan starts and
stops the 3D viewer and the background jobs."""

from __future__ import annotations

from contextlib import asynccontextmanager

from fastapi import FastAPI, Request
from fastapi.staticfiles import StaticFiles

from app.store import software_version

from .access import AccessGuard, allowed_hosts, check_exposure, load_users, make_token
from .routes import ROUTERS
from .routes.errors import install_error_handlers
from .routes.pages import STATIC_DIR
from .settings import Settings
from .state import WebState


def create_app(settings: Settings | None = None) -> FastAPI:
    """The web tool for ``settings`` (default: :class:`Settings` from ``SFL_*`` variables).

    Run it with one uvicorn worker and no reload (each copy would start its own viewer); see
    :func:`app.web.serve.serve`.
    """
    settings = settings or Settings()
    users = load_users(settings.users_file) if settings.users_file is not None else None
    check_exposure(settings.host, settings.token, users)
    token = settings.token or (None if users else make_token())

    @asynccontextmanager
    async def lifespan(app: FastAPI):
        state = WebState(settings, token=token or next(iter(users)))
        state.start()
        app.state.web = state
        try:
            yield
        finally:
            state.stop()

    app = FastAPI(title="sfl", version=software_version(), lifespan=lifespan,
                  description="Scene flow auto-labelling studio: projects, pairs, fits, reviews, label sets, jobs, exports.")
    install_error_handlers(app)
    for router in ROUTERS:
        app.include_router(router)

    @app.get("/api/whoami", tags=["health"])
    def read_whoami(request: Request) -> dict:
        """``{"user": name}``: the reviewer whose token this request carries (None for the tool's own
        token); the pages fill the reviewer name with it."""
        return {"user": getattr(request.state, "sfl_user", None)}

    @app.get("/api/health", tags=["health"])
    def read_health() -> dict:
        """``{"ok": true, "version", "viewer_port"}`` (viewer_port None when the viewer is off)."""
        state = app.state.web
        return {"ok": True, "version": software_version(),
                "viewer_port": None if state.viewer is None else state.viewer.port}

    app.mount("/static", StaticFiles(directory=STATIC_DIR), name="static")
    app.add_middleware(HeadAsGet)
    app.add_middleware(AccessGuard, token=token, hosts=allowed_hosts(settings.host), users=users)
    app.state.access_token = token
    return app


class HeadAsGet:
    """ASGI middleware: a ``HEAD`` request is answered as its ``GET`` would be, without the body
    (the routes declare ``GET`` only)."""

    def __init__(self, app) -> None:
        self.app = app

    async def __call__(self, scope, receive, send) -> None:
        if scope["type"] != "http" or scope["method"] != "HEAD":
            await self.app(scope, receive, send)
            return

        async def no_body(message) -> None:
            if message["type"] == "http.response.body":
                message = {**message, "body": b""}
            await send(message)

        await self.app({**scope, "method": "GET"}, receive, no_body)
