"""``sfl serve``: run the web tool (one uvicorn worker) on some projects and print where it is."""

from __future__ import annotations

import socket
import threading
from pathlib import Path
from typing import Sequence
from urllib.parse import quote

from app.errors import InvalidArgument, ProjectNotFound
from app.store import DB_NAME


def _display_host(host: str) -> str:
    return "127.0.0.1" if host in ("0.0.0.0", "::", "") else host


def project_url(host: str, port: int, project: str | None = None) -> str:
    """URL of a project's page (or of the project list when ``project`` is None), as printed by
    :func:`serve`; a server bound to every interface is shown as 127.0.0.1."""
    root = f"http://{_display_host(host)}:{int(port)}"
    return f"{root}/projects/{quote(project, safe='')}" if project else f"{root}/"


def check_port_free(host: str, port: int) -> None:
    """Raise :class:`InvalidArgument` with a sentence when ``host:port`` cannot be bound."""
    if port == 0:
        return
    family = socket.AF_INET6 if ":" in host else socket.AF_INET
    with socket.socket(family, socket.SOCK_STREAM) as s:
        s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            s.bind((host, int(port)))
        except OSError as exc:
            raise InvalidArgument(f"cannot listen on {host}:{port} ({exc.strerror or exc}); "
                                  "pass another --port or stop the program using it") from None


def serve(
    project_paths: Sequence[str | Path],
    *,
    host: str = "127.0.0.1",
    port: int = 8000,
    viser_port: int = 8080,
    open_browser: bool = False,
    projects_dir: str | Path | None = None,
    token: str | None = None,
    users_file: str | Path | None = None,
) -> None:
    """Serve ``project_paths`` (project folders; others under ``projects_dir`` are served too) until
    Ctrl-C, printing the URL of the first project's page (the project list when none is given)
    and of the 3D viewer once both listen.

    Runs uvicorn with one worker and no reload: a second copy would start a second viewer.
    token: the access secret (:mod:`app.web.access`); None makes a fresh one, which only a
    loopback ``host`` allows. The printed URL carries it (``?token=...``). users_file: reviewer
    accounts (``TOKEN NAME`` lines); with it and no ``token`` the printed URL has no token: each
    reviewer adds their own.
    Raises :class:`~app.store.ProjectNotFound` for a folder that is not a project and
    :class:`~app.store.InvalidArgument` for a busy port or a network address without a token.
    """
    import uvicorn

    from app.web.main import create_app
    from app.web.settings import Settings

    paths = [Path(p) for p in project_paths]
    for p in paths:
        if not (p / DB_NAME).is_file():
            raise ProjectNotFound(p)
    from .access import check_exposure, is_loopback, load_users, make_token

    try:
        users = load_users(users_file) if users_file is not None else None
        check_exposure(host, token, users)
    except ValueError as exc:
        raise InvalidArgument(str(exc)) from None
    check_port_free(host, port)
    token = token or (None if users else make_token())
    extra = {} if projects_dir is None else {"projects_dir": Path(projects_dir)}
    settings = Settings(host=host, port=port, viser_port=viser_port, project_paths=tuple(paths), token=token,
                        users_file=None if users_file is None else Path(users_file), **extra)
    app = create_app(settings)
    first = paths[0].resolve().name if paths else None
    page = f"{project_url(host, port, first)}?token={token if token else 'YOUR-TOKEN'}"
    network = None
    if host in ("0.0.0.0", "::", ""):
        network = page.replace("://127.0.0.1:", f"://{socket.gethostname()}:", 1)
    elif not is_loopback(host):
        network = page

    class Server(uvicorn.Server):
        async def startup(self, sockets=None) -> None:
            await super().startup(sockets=sockets)
            if not self.started:
                return
            viewer = app.state.web.viewer
            print(f"sfl web tool: {page}", flush=True)
            if users:
                print(f"reviewer accounts: {len(users)} (each reviewer opens the link with their own token)", flush=True)
            if network and network != page:
                print(f"from the network: {network}", flush=True)
            if viewer is not None:
                print(f"3D viewer:    {viewer.url}", flush=True)
            print("press Ctrl-C to stop", flush=True)
            if open_browser:
                import webbrowser

                threading.Thread(target=webbrowser.open, args=(page,), daemon=True).start()

    config = uvicorn.Config(app, host=host, port=port, workers=1, reload=False, log_level="warning",
                            lifespan="on", timeout_graceful_shutdown=5)
    try:
        Server(config).run()
    except KeyboardInterrupt:  # uvicorn re-raises the Ctrl-C it handled once it has shut down
        pass
    print("sfl web tool stopped", flush=True)
