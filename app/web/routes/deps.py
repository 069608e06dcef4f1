"""What the routes depend on: the server's :class:`~app.web.state.WebState` and one store per request."""

from __future__ import annotations

from typing import Annotated, Iterator

from fastapi import Depends, Request
from fastapi import Path as PathParam

from app.store import Store
from app.web.state import WebState


def get_state(request: Request) -> WebState:
    """The app's :class:`WebState` (set up by the lifespan)."""
    return request.app.state.web


def get_store(
    state: Annotated[WebState, Depends(get_state)],
    project: Annotated[str, PathParam(description="Project name (a folder name, no path).")],
) -> Iterator[Store]:
    """One store connection per request on the project named in the path; closed afterwards."""
    store = state.open_store(project)
    try:
        yield store
    finally:
        store.close()


StateDep = Annotated[WebState, Depends(get_state)]
StoreDep = Annotated[Store, Depends(get_store)]
