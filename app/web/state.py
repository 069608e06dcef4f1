"""What one running web tool holds: its settings, the projects it serves, the 3D viewer and the
background jobs.

Projects are addressed by bare name only: the folders of ``settings.project_paths`` by their folder
name, then ``settings.projects_dir/NAME``. A name is checked before it touches the filesystem
(:func:`app.projects.check_project_name`), so no request reaches outside those folders.
"""

from __future__ import annotations

import threading
from pathlib import Path
from typing import TYPE_CHECKING

from app.errors import InvalidArgument, ProjectNotFound, ViewerOff
from app.projects import check_project_name, project_dir_for_name
from app.store import DB_NAME, Store

from .settings import Settings

if TYPE_CHECKING:
    from .jobs import WebJobs
    from .viewer import Viewer


class ProjectRegistry:
    """Which project folder a name means (explicit folders first, then the projects folder)."""

    def __init__(self, projects_dir: Path, project_paths: tuple[Path, ...] = ()) -> None:
        self.projects_dir = Path(projects_dir)
        self.explicit: dict[str, Path] = {}
        for path in project_paths:
            path = Path(path)
            name = check_project_name(path.resolve().name)
            if name in self.explicit and self.explicit[name].resolve() != path.resolve():
                raise InvalidArgument(
                    f"two served projects are both named {name!r} ({self.explicit[name]} and {path}); "
                    "rename one folder")
            if not (path / DB_NAME).is_file():
                raise ProjectNotFound(path)
            self.explicit[name] = path

    def path(self, name: str) -> Path:
        """The folder of project ``name``: :class:`InvalidProjectPath` for a bad name,
        :class:`ProjectNotFound` when there is no project of that name."""
        check_project_name(name)
        if name in self.explicit:
            return self.explicit[name]
        path = project_dir_for_name(self.projects_dir, name)
        if not (path / DB_NAME).is_file():
            raise ProjectNotFound(name, "")
        return path

    def names(self) -> list[str]:
        """Every project served: the explicit ones, then those under the projects folder, by name."""
        found = dict(self.explicit)
        if self.projects_dir.is_dir():
            for child in sorted(self.projects_dir.iterdir()):
                if child.name not in found and (child / DB_NAME).is_file():
                    try:
                        found[check_project_name(child.name)] = child
                    except InvalidArgument:
                        continue
        return list(found)


class WebState:
    """Everything one running web tool holds: settings, projects, the viewer, the jobs runner."""

    def __init__(self, settings: Settings, *, token: str | None = None) -> None:
        from .jobs import WebJobs

        self.settings = settings
        self.token = token or settings.token
        self.projects = ProjectRegistry(settings.projects_dir, settings.project_paths)
        self.viewer: Viewer | None = None
        self.jobs: WebJobs = WebJobs(self)

    def start(self) -> None:
        """Start the viewer (when enabled)."""
        if self.settings.viewer:
            from .viewer import Viewer

            s = self.settings
            self.viewer = Viewer(host=s.host, port=s.viser_port, max_points=s.max_cloud_points,
                                 flow_vectors=s.flow_vectors, preview_points=s.preview_points,
                                 live_rate_hz=s.live_rate_hz, secret=self.token)
            self._warming = threading.Thread(target=_warm_imports, name="sfl-warm-imports", daemon=True)
            self._warming.start()
            self.viewer.loader = self.load_pair_scene
            self.viewer.on_reoptimise = self.jobs.reoptimise_from_viewer
            self.viewer.start()

    def stop(self) -> None:
        """Cancel this server's running jobs, wait briefly for them, and stop the viewer."""
        self.jobs.shutdown(timeout=10.0)
        warming = getattr(self, "_warming", None)
        if warming is not None:
            # An interpreter that exits while a thread is inside an extension's import (open3d)
            # can abort; a server stopped at once after starting waits for the imports instead.
            warming.join(timeout=60.0)
        if self.viewer is not None:
            self.viewer.stop()
            self.viewer = None

    def open_store(self, project: str) -> Store:
        """A new store on project ``project`` (the caller closes it)."""
        return Store.open(self.projects.path(project))

    def load_pair_scene(self, project: str, pair_id: int):
        """Pair ``pair_id`` of ``project`` with its current fit, as the 3D view draws it."""
        from .viewer import load_pair_scene

        with self.open_store(project) as store:
            return load_pair_scene(store, pair_id)

    def refresh_views(self, project: str, pair_id: int, *, message: str | None = None) -> None:
        """Redraw the open 3D views of a pair whose fit changed (nothing when the viewer is off)."""
        if self.viewer is not None:
            self.viewer.refresh_pair(project, pair_id, message=message)

    def need_viewer(self) -> "Viewer":
        """The running viewer, or :class:`ViewerOff`."""
        if self.viewer is None:
            raise ViewerOff("the 3D viewer is not running (the server was started with the viewer off)")
        return self.viewer


def _warm_imports() -> None:
    """Import what the first edit of a fit needs (open3d's normals, scipy's KD-tree) in the
    background, so a reviewer's first "Fit motion" does not wait a second for them."""
    try:
        import scipy.spatial  # noqa: F401

        import sfl_core.preprocess.normals  # noqa: F401
        from sfl_core.labeller import edit, movers  # noqa: F401
        import open3d  # noqa: F401
    except Exception:  # a missing optional piece shows up, with its message, where it is used
        pass
