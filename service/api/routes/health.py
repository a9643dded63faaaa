"""Liveness and readiness probes (no auth: orchestrators call them)."""

from __future__ import annotations

from dataclasses import asdict

from fastapi import APIRouter
from fastapi.responses import JSONResponse

from service.api.deps import RuntimeDep
from service.schemas import ErrorResponse, Health, Readiness

router = APIRouter(tags=["health"])


@router.get("/healthz", response_model=Health, summary="The process is alive")
def healthz() -> Health:
    return Health(status="ok")


@router.get("/readyz", response_model=Readiness, summary="Model and every ready object's bank are loaded",
            responses={503: {"model": Readiness, "description": "still loading (or loading failed)"}})
def readyz(runtime: RuntimeDep):
    body = Readiness(**asdict(runtime.readiness_report()))
    if not body.ready:
        return JSONResponse(body.model_dump(), status_code=503, headers={"Retry-After": "1"})
    return body


__all__ = ["router", "ErrorResponse"]
