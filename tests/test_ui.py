"""The browser page's serving rules, through TestClient (fast; the browser itself:
``test_ui_browser.py``): public static shell, protected API, body limits, no schema entry,
nothing fetched from elsewhere, every file shipped as package data.
"""

from __future__ import annotations

import fnmatch
import re
import tomllib
from collections.abc import Iterator
from importlib import resources
from pathlib import Path

import pytest
from fastapi.testclient import TestClient

from service.app import create_app
from service.config import Settings
from service.ui import ASSETS, UI_PATHS, asset

ROOT = Path(__file__).resolve().parent.parent
KEY = "ui-test-key-0123456789abcdef"
AUTH = {"Authorization": f"Bearer {KEY}"}


@pytest.fixture(scope="module")
def client(tmp_path_factory: pytest.TempPathFactory) -> Iterator[TestClient]:
    settings = Settings(models_dir=tmp_path_factory.mktemp("no-models"), api_key=KEY,
                        max_body_bytes=4096, pool_threads=1)
    with TestClient(create_app(settings)) as c:
        yield c


def test_page_opens_without_the_key_but_the_api_does_not(client: TestClient) -> None:
    page = client.get("/ui/")
    assert page.status_code == 200 and page.headers["content-type"].startswith("text/html")
    assert "script-src 'self'" in page.headers["content-security-policy"]
    assert page.headers["x-content-type-options"] == "nosniff"
    for name, media_type in ASSETS.items():
        r = client.get(f"/ui/{name}")
        assert r.status_code == 200 and r.headers["content-type"] == media_type, name
        assert r.content == asset(name)
    for bare in ("/", "/ui"):
        r = client.get(bare, follow_redirects=False)
        assert r.status_code == 307 and r.headers["location"] == "ui/", bare
    # The API the page calls stays behind the key, and only the page's own files are public.
    assert client.get("/models").status_code == 401
    assert client.get("/ui/secrets.txt").status_code == 401
    missing = client.get("/ui/secrets.txt", headers=AUTH)
    assert missing.status_code == 404 and missing.json()["error"]["code"] == "not_found"
    assert client.get("/ui/..%2Fapp.py", headers=AUTH).status_code == 404
    assert client.get("/models", headers=AUTH).status_code == 200


def test_page_takes_no_body(client: TestClient) -> None:
    """The page's routes pass the same guard as the API and accept no body of any size:
    an oversize one is refused (413, or 405 before it is read) like any other path's."""
    for size in (1, 5000):
        for path in ("/ui/", "/ui/app.js", "/"):
            r = client.post(path, content=b"x" * size, headers={"content-type": "text/plain"})
            assert r.status_code in (405, 413), (path, size, r.status_code)
            assert r.json()["error"]["code"] in ("method_not_allowed", "body_too_large")


def test_page_is_not_in_the_schema() -> None:
    paths = set(create_app().openapi()["paths"])
    assert not paths & UI_PATHS and not any(p.startswith("/ui") for p in paths)
    assert {"/models", "/decompose", "/episode", "/episode/video"} <= paths


def test_page_loads_nothing_from_elsewhere_and_calls_only_the_api() -> None:
    html = asset("index.html").decode()
    referenced = set(re.findall(r'(?:src|href)="([^"]+)"', html))
    assert referenced == {"style.css", "cube.js", "app.js", "data:,"}
    for name in ASSETS:
        text = asset(name).decode()
        assert not re.search(r"https?://|//[a-z0-9]|@import", text, re.I), name
    calls = set(re.findall(r'call\("([a-z/]+)"', asset("app.js").decode()))
    api = set(create_app().openapi()["paths"])
    assert calls and {f"/{c}" for c in calls} <= api, calls - {p[1:] for p in api}


def test_every_page_file_is_package_data() -> None:
    """A non-editable install (the Dockerfile's) must carry the files: pyproject says so."""
    config = tomllib.loads((ROOT / "pyproject.toml").read_text())
    patterns = config["tool"]["setuptools"]["package-data"]["service.ui"]
    static = resources.files("service.ui") / "static"
    shipped = {p.name for p in static.iterdir() if p.is_file()}
    assert shipped == set(ASSETS)
    for name in shipped:
        assert any(fnmatch.fnmatch(f"static/{name}", p) for p in patterns), name
