"""The web dashboard: one static page (HTML + vanilla JS + CSS) served by the API itself, no build step.

The page holds no data of its own: it asks the ``/v1`` API with the key the user pastes (kept in
``sessionStorage``), so every tenant check stays in the API. The files are read from ``static/`` beside
this module; only the files found there at import time are served (no path from the URL reaches the disk).
"""

from __future__ import annotations

from pathlib import Path

from fastapi import APIRouter, HTTPException
from fastapi.responses import FileResponse, RedirectResponse

STATIC_DIR = Path(__file__).resolve().parent / "static"
CONTENT_TYPES = {
    ".html": "text/html; charset=utf-8",
    ".js": "text/javascript; charset=utf-8",
    ".css": "text/css; charset=utf-8",
    ".svg": "image/svg+xml",
}
# Scripts and styles only from this origin (no inline script, so an injected tag cannot run); artifact
# previews and downloads come from presigned URLs, which may be another origin (the S3 endpoint).
CSP = (
    "default-src 'none'; script-src 'self'; style-src 'self'; connect-src 'self'; "
    "img-src 'self' http: https: data:; media-src 'self' http: https:; "
    "base-uri 'none'; form-action 'self'; frame-ancestors 'none'"
)
HEADERS = {
    "Content-Security-Policy": CSP,
    "X-Content-Type-Options": "nosniff",
    # Presigned links carry credentials in the query string: never leak the page URL or theirs.
    "Referrer-Policy": "no-referrer",
    "Cache-Control": "no-cache",
}

FILES: dict[str, Path] = {
    p.name: p for p in sorted(STATIC_DIR.iterdir()) if p.is_file() and p.suffix in CONTENT_TYPES
}

router = APIRouter(tags=["dashboard"], include_in_schema=False)


def _file(name: str) -> FileResponse:
    path = FILES.get(name)
    if path is None:
        raise HTTPException(404, f"no dashboard file {name!r}")
    return FileResponse(path, media_type=CONTENT_TYPES[path.suffix], headers=HEADERS)


@router.get("/dashboard")
def dashboard() -> FileResponse:
    """The single-page app (its routes live in the URL fragment: ``#/jobs``, ``#/jobs/<id>``)."""
    return _file("index.html")


@router.get("/dashboard/")
def dashboard_slash() -> RedirectResponse:
    return RedirectResponse("/dashboard", status_code=308)


@router.get("/dashboard/static/{name}")
def static_file(name: str) -> FileResponse:
    return _file(name)
