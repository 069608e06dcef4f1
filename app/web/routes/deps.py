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


def get_user(request: Request) -> str | None:
    """The reviewer whose token the request carries (``--users``), or None."""
    return getattr(request.state, "sfl_user", None)


UserDep = Annotated[str | None, Depends(get_user)]


def who(user: str | None, given: str | None, what: str = "reviewer") -> str:
    """The name a decision or edit is recorded under: the logged-in reviewer's, else the one
    given (``ValueError`` when there is neither)."""
    name = user or (given or "").strip()
    if not name:
        raise ValueError(f"a {what} name is needed (the field {what!r})")
    return name
