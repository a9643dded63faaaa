"""The FastAPI application: ``create_app(settings)``; ``uvicorn service.app:create_app --factory``."""

from __future__ import annotations

import logging
from contextlib import asynccontextmanager

from fastapi import FastAPI, Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse
from fastapi.routing import APIRoute
from starlette.exceptions import HTTPException as StarletteHTTPException
from starlette.routing import Match

from service.api.errors import Unauthorized
from service.api.limits import BODY_TOO_LARGE_SCOPE_KEY, BodySizeLimit
from service.api.pose_request import validation_message
from service.api.routes import detect, health, metrics, objects, pose, ui
from service.config import Settings, get_settings
from service.errors import PayloadTooLarge, PosebankError
from service.metrics import MetricsMiddleware
from service.runtime import Runtime

log = logging.getLogger(__name__)

API_VERSION = "1.0.0"
# Multipart framing and form fields around the file itself.
_MULTIPART_SLACK_BYTES = 256 * 1024


def operation_id(route: APIRoute) -> str:
    """Operation ids are the endpoint function names: stable, readable, and what clients generate from."""
    return route.name


def error_response(error: PosebankError) -> JSONResponse:
    headers = {}
    if error.http_status == 503:
        headers["Retry-After"] = "1"
    if isinstance(error, Unauthorized):
        headers["WWW-Authenticate"] = "Bearer"
    return JSONResponse({"error": {"code": error.code, "message": error.message}}, status_code=error.http_status,
                        headers=headers)


async def _posebank_error(request: Request, error: Exception) -> JSONResponse:
    assert isinstance(error, PosebankError)  # registered for PosebankError; Starlette types handlers loosely
    if error.http_status >= 500 and error.http_status != 503:
        log.error("%s %s failed: %s", request.method, request.url.path, error.message)
    return error_response(error)


async def _validation_error(request: Request, error: Exception) -> JSONResponse:
    assert isinstance(error, RequestValidationError)
    return JSONResponse({"error": {"code": "validation_error", "message": validation_message(error.errors())}},
                        status_code=422)


_HTTP_CODES = {400: "bad_request", 404: "not_found", 405: "method_not_allowed", 413: PayloadTooLarge.code,
               415: "unsupported_media_type"}


_METHODS = ("GET", "HEAD", "POST", "PUT", "PATCH", "DELETE", "OPTIONS", "TRACE", "QUERY")


def allowed_methods(request: Request) -> list[str]:
    """Every method some route answers at this request's path. The router picks one route of the path for
    a 405 and names only that route's methods, but GET /objects and POST /objects are two routes."""
    allowed = []
    for method in _METHODS:
        probe = {**request.scope, "method": method}
        if any(route.matches(probe)[0] == Match.FULL for route in request.app.router.routes):
            allowed.append(method)
    return allowed


async def _http_error(request: Request, error: Exception) -> JSONResponse:
    assert isinstance(error, StarletteHTTPException)
    # FastAPI turns any failure while parsing a form body into a 400; one caused by our size limit is a 413.
    if request.scope.get(BODY_TOO_LARGE_SCOPE_KEY) or isinstance(error.__cause__, PayloadTooLarge):
        return error_response(PayloadTooLarge("request body is over the size limit"))
    code = _HTTP_CODES.get(error.status_code, f"http_{error.status_code}")
    headers = dict(getattr(error, "headers", None) or {})
    if error.status_code == 405:
        methods = allowed_methods(request)
        if methods:
            headers["Allow"] = ", ".join(methods)
    return JSONResponse({"error": {"code": code, "message": str(error.detail)}}, status_code=error.status_code,
                        headers=headers or None)


async def _unexpected_error(request: Request, error: Exception) -> JSONResponse:
    log.exception("%s %s: unexpected error", request.method, request.url.path, exc_info=error)
    return JSONResponse({"error": {"code": "internal_error", "message": "internal error; see the server log"}},
                        status_code=500)


def limit_malloc_arenas(arenas: int) -> bool:
    """Cap glibc's malloc arenas for arenas created from now on (``mallopt(M_ARENA_MAX)``); False where
    there is no glibc or ``arenas`` is 0. Called before the request and build threads start."""
    if arenas <= 0:
        return False
    import ctypes
    import ctypes.util

    name = ctypes.util.find_library("c")
    try:
        libc = ctypes.CDLL(name) if name else None
        mallopt = getattr(libc, "mallopt", None)
    except OSError:
        mallopt = None
    if mallopt is None:
        return False
    M_ARENA_MAX = -8
    return bool(mallopt(M_ARENA_MAX, int(arenas)))


def limit_blas_threads(threads: int) -> bool:
    """Hold numpy's BLAS to ``threads`` threads for the rest of the process (threadpoolctl); False for 0 (its
    default left as it is) or where no BLAS library is loaded."""
    if threads <= 0:
        return False
    import numpy  # noqa: F401  (its BLAS must be loaded for threadpoolctl to find it)
    from threadpoolctl import threadpool_info, threadpool_limits

    if not any(library["user_api"] == "blas" for library in threadpool_info()):
        return False
    threadpool_limits(limits=threads, user_api="blas")
    return True


def create_app(settings: Settings | None = None) -> FastAPI:
    settings = settings or get_settings()
    limit_malloc_arenas(settings.malloc_arena_max)
    limit_blas_threads(settings.blas_threads)
    runtime = Runtime(settings)

    @asynccontextmanager
    async def lifespan(app: FastAPI):
        runtime.start()
        try:
            yield
        finally:
            runtime.close()

    app = FastAPI(
        title="posebank",
        version=API_VERSION,
        description="3D orientation (and, with camera intrinsics, position) of a known object in an image "
                    "crop, by matching neural features against templates rendered from its CAD mesh.",
        lifespan=lifespan,
        generate_unique_id_function=operation_id,
    )
    app.state.runtime = runtime
    for router_module in (health, pose, detect, objects, metrics, ui):
        app.include_router(router_module.router)
    app.add_exception_handler(PosebankError, _posebank_error)
    app.add_exception_handler(RequestValidationError, _validation_error)
    app.add_exception_handler(StarletteHTTPException, _http_error)
    app.add_exception_handler(Exception, _unexpected_error)
    pose_body_limit = settings.max_upload_bytes * 4 // 3 + _MULTIPART_SLACK_BYTES  # base64 JSON is 4/3
    app.add_middleware(BodySizeLimit, limits={"/pose": pose_body_limit, "/detect": pose_body_limit,
                                              "/objects": settings.max_mesh_bytes + _MULTIPART_SLACK_BYTES},
                       default_limit=_MULTIPART_SLACK_BYTES)
    app.add_middleware(MetricsMiddleware, metrics=runtime.metrics)
    return app
