"""A regular (non-editable) wheel carries the web pages: built from a copy of the sources, installed
into a fresh venv, it serves the pages and ``/static`` from its own site-packages."""

from __future__ import annotations

import importlib.util
import json
import os
import shutil
import subprocess
import sys
import sysconfig
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]

# Run inside the fresh venv: where the app was imported from, and what its pages answer.
SERVE_SCRIPT = """
import json, sys
from fastapi.testclient import TestClient
import app
from app.web.main import create_app
from app.web.routes.pages import STATIC_DIR
from app.web.settings import Settings

token = "wheel-test-token-0123456789"
settings = Settings(projects_dir=sys.argv[1], viewer=False, token=token, label_engine="inline", label_workers=1)
client = TestClient(create_app(settings), base_url="http://127.0.0.1", headers={"Authorization": f"Bearer {token}"})
with client:
    index, js = client.get("/"), client.get("/static/app.js")
print(json.dumps({
    "app": app.__file__, "static_dir": str(STATIC_DIR),
    "index": [index.status_code, index.headers["content-type"], index.text],
    "app_js": [js.status_code, js.text],
}))
"""


def _run(cmd: list[str], **kw) -> subprocess.CompletedProcess:
    res = subprocess.run(cmd, capture_output=True, text=True, timeout=300, **kw)
    assert res.returncode == 0, f"{' '.join(map(str, cmd))} failed:\n{res.stdout}\n{res.stderr}"
    return res


def _clean_env() -> dict[str, str]:
    """This process's environment without what would point a child at the checkout or the project venv."""
    return {k: v for k, v in os.environ.items()
            if k not in ("PYTHONPATH", "VIRTUAL_ENV", "PYTHONHOME") and not k.startswith("SFL_")}


def test_a_regular_wheel_serves_its_pages_from_site_packages(tmp_path):
    for module in ("pip", "setuptools"):
        if importlib.util.find_spec(module) is None:
            pytest.skip(f"{module} is not installed in {sys.prefix}, so the wheel cannot be built offline")
    env = _clean_env()

    # Build from a copy, so that setuptools' build/ and egg-info land in tmp_path, not the checkout.
    src = tmp_path / "src"
    src.mkdir()
    for name in ("pyproject.toml", "README.md"):
        shutil.copy2(REPO / name, src / name)
    for name in ("app", "sfl_core"):
        shutil.copytree(REPO / name, src / name, ignore=shutil.ignore_patterns("__pycache__", "*.pyc"))
    dist = tmp_path / "dist"
    _run([sys.executable, "-m", "pip", "wheel", "--no-deps", "--no-build-isolation", "--no-index", "-q",
          "-w", str(dist), str(src)], env=env)
    (wheel,) = dist.glob("sfl-*.whl")

    # A fresh venv that sees this venv's packages (the dependencies) through a .pth file: a .pth
    # line only adds the folder to sys.path, without running that folder's own .pth files, so the
    # editable install of the checkout stays invisible.
    venv = tmp_path / "venv"
    _run([sys.executable, "-m", "venv", "--without-pip", str(venv)], env=env)
    python = venv / "bin" / "python"
    purelib = Path(_run([str(python), "-c", "import sysconfig; print(sysconfig.get_path('purelib'))"],
                        env=env).stdout.strip())
    deps = dict.fromkeys([sysconfig.get_path("purelib"), sysconfig.get_path("platlib")])
    (purelib / "sfl_test_deps.pth").write_text("".join(f"{p}\n" for p in deps))
    _run([sys.executable, "-m", "pip", "--python", str(python), "install", "--no-deps", "--no-index", "-q",
          str(wheel)], env=env)
    assert (venv / "bin" / "sfl").is_file(), "the wheel should install the sfl command"

    projects = tmp_path / "projects"
    projects.mkdir()
    out = _run([str(python), "-c", SERVE_SCRIPT, str(projects)], cwd=tmp_path, env=env).stdout
    got = json.loads(out.strip().splitlines()[-1])
    installed = purelib / "app"
    assert Path(got["app"]).is_relative_to(installed), got["app"]
    assert Path(got["static_dir"]) == installed / "web" / "static"
    assert not Path(got["static_dir"]).is_relative_to(REPO)
    status, content_type, html = got["index"]
    assert status == 200 and content_type.startswith("text/html")
    assert html == (REPO / "app" / "web" / "static" / "index.html").read_text()
    assert got["app_js"] == [200, (REPO / "app" / "web" / "static" / "app.js").read_text()]
