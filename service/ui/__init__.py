"""The browser page: ``GET /ui/`` serves a static page that drives the API from the browser.

Why static files and nothing else: the service must work offline and ship as a
plain wheel, so the page is three hand-written files in ``static/`` (package
data, see pyproject.toml), with no build step, no framework and no CDN. The
page holds no data and no secret: everything it shows comes from the page's own
``fetch`` calls to ``/models``, ``/decompose``, ``/episode`` and
``/episode/video``, which carry the API key the user typed (kept in the
browser's session storage) as ``Authorization: Bearer``.

That is also why exactly these files (``UI_PATHS``) are reachable without the
key (``service.middleware.PUBLIC_PATHS``): a browser cannot attach a bearer
header to a page navigation, so a key-protected page could never be opened.
Every request still passes ``RequestGuard`` (body size limits included) and
every API call the page makes is checked exactly like any other client's.

The routes are left out of ``openapi.yaml`` (``include_in_schema=False``): the
schema describes the API, not its page.
"""

from __future__ import annotations

from functools import cache
from importlib import resources

from fastapi import APIRouter
from fastapi.responses import RedirectResponse, Response

from service.errors import ApiError

ASSETS: dict[str, str] = {
    "index.html": "text/html; charset=utf-8",
    "app.js": "text/javascript; charset=utf-8",
    "cube.js": "text/javascript; charset=utf-8",
    "style.css": "text/css; charset=utf-8",
}
"""Every file the page is made of, with its media type; nothing else under /ui/ is served."""

UI_PATHS: frozenset[str] = frozenset({"/", "/ui", "/ui/", *(f"/ui/{name}" for name in ASSETS)})
"""The paths a browser must fetch without a key to open the page (see the module docstring)."""

SECURITY_HEADERS: dict[str, str] = {
    # Only this origin's own scripts, styles and API; GIFs arrive as blob: URLs.
    "Content-Security-Policy": "default-src 'none'; script-src 'self'; style-src 'self'; "
                               "img-src 'self' blob: data:; connect-src 'self'; "
                               "base-uri 'none'; form-action 'none'; frame-ancestors 'none'",
    "X-Content-Type-Options": "nosniff",
    "Referrer-Policy": "no-referrer",
    # Revalidate on every load, so a new release's page never runs against a stale script.
    "Cache-Control": "no-cache",
}

router = APIRouter(include_in_schema=False)


@cache
def asset(name: str) -> bytes:
    """The bytes of a shipped file, read once (``importlib.resources``: works from a wheel)."""
    return (resources.files(__package__) / "static" / name).read_bytes()


def _redirect() -> RedirectResponse:
    # Relative, so the page still resolves when a proxy serves the service under a prefix.
    return RedirectResponse("ui/", status_code=307)


@router.api_route("/", methods=["GET", "HEAD"])
async def root() -> RedirectResponse:
    """A person opening the bare address lands on the page."""
    return _redirect()


@router.api_route("/ui", methods=["GET", "HEAD"])
async def ui_bare() -> RedirectResponse:
    """``/ui`` -> ``/ui/``, so the page's relative asset and API URLs resolve."""
    return _redirect()


@router.api_route("/ui/", methods=["GET", "HEAD"])
async def ui_index() -> Response:
    return Response(asset("index.html"), media_type=ASSETS["index.html"],
                    headers=SECURITY_HEADERS)


@router.api_route("/ui/{name}", methods=["GET", "HEAD"])
async def ui_asset(name: str) -> Response:
    """One of ``ASSETS``; any other name is a 404 (never a path into the filesystem)."""
    if name not in ASSETS:
        raise ApiError(404, "not_found", f"no such file in the page: {name!r}")
    return Response(asset(name), media_type=ASSETS[name], headers=SECURITY_HEADERS)
