"""Map the errors a user can cause to 4xx with a message that says what to fix (never a bare 500)."""

from __future__ import annotations

import logging

from fastapi import FastAPI, Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse
from starlette.exceptions import HTTPException as StarletteHTTPException

from api.demos import DemoInvalid
from services.demo.problems import format_loc
from shared.jobs import JobConflict, JobNotFound
from shared.storage import StorageUnavailable

log = logging.getLogger("wanda.api")


def error_body(where: str, problem: str, hint: str = "") -> dict[str, list[dict[str, str]]]:
    return {"errors": [{"where": where, "problem": problem, "hint": hint}]}


def install(app: FastAPI) -> None:
    @app.exception_handler(StarletteHTTPException)
    async def _http(request: Request, exc: StarletteHTTPException) -> JSONResponse:
        body: dict[str, object] = dict(error_body(request.url.path, str(exc.detail)))
        body["detail"] = exc.detail
        return JSONResponse(body, status_code=exc.status_code, headers=getattr(exc, "headers", None))

    @app.exception_handler(RequestValidationError)
    async def _validation(_: Request, exc: RequestValidationError) -> JSONResponse:
        errors = [
            {
                "where": format_loc([p for p in e.get("loc", ()) if p != "body"]) or "body",
                "problem": str(e.get("msg", "invalid")),
                "hint": f"got {str(e.get('input'))[:80]!r}" if "input" in e else "",
            }
            for e in exc.errors()
        ]
        return JSONResponse({"errors": errors}, status_code=422)

    @app.exception_handler(DemoInvalid)
    async def _demo_invalid(_: Request, exc: DemoInvalid) -> JSONResponse:
        return JSONResponse({"errors": [p.as_dict() for p in exc.problems]}, status_code=422)

    @app.exception_handler(JobNotFound)
    async def _job_not_found(_: Request, exc: JobNotFound) -> JSONResponse:
        return JSONResponse(error_body("job", f"no job {exc.args[0]!r}"), status_code=404)

    @app.exception_handler(JobConflict)
    async def _conflict(_: Request, exc: JobConflict) -> JSONResponse:
        return JSONResponse(error_body("job", str(exc)), status_code=409)

    @app.exception_handler(StorageUnavailable)
    async def _storage(_: Request, exc: StorageUnavailable) -> JSONResponse:
        log.warning("storage unavailable: %s", exc)
        return JSONResponse(
            error_body("storage", "object storage is unavailable", "retry shortly"),
            status_code=503,
            headers={"Retry-After": "5"},
        )
