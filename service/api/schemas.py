"""Request and response bodies. Field names are the public API; change them only with the openapi.yaml."""

from __future__ import annotations

from typing import Literal

from pydantic import BaseModel, ConfigDict, Field


class ErrorBody(BaseModel):
    code: str = Field(description="stable machine-readable error code, e.g. invalid_bbox")
    message: str


class ErrorResponse(BaseModel):
    error: ErrorBody


class Rotation(BaseModel):
    matrix: list[list[float]] = Field(description="3×3 row-major object→camera rotation, OpenCV axes")
    quaternion: list[float] = Field(description="(w, x, y, z), w >= 0")
    frame: Literal["camera", "crop"] = Field(
        description="'camera' when K was given (corrected for the off-axis crop), else 'crop'")


class PoseCandidate(BaseModel):
    object_id: str
    object_name: str
    score: float
    rotation: Rotation
    translation_mm: list[float] | None = Field(description="object origin in camera coordinates; needs K and bbox")
    template_index: int = Field(
        description="the best-matching template; the rotation is its pose refined towards its best-scoring "
                    "neighbours (setting refine_candidates; 0 returns the template's pose as is)")


class ModelInfo(BaseModel):
    name: str
    hash: str


class PoseResponse(PoseCandidate):
    candidates: list[PoseCandidate] = Field(description="top-k, best first; candidates[0] is the answer")
    model: ModelInfo
    timing_ms: dict[str, float]


class PoseJsonRequest(BaseModel):
    """The JSON alternative to the multipart form of POST /pose."""

    model_config = ConfigDict(extra="forbid")

    image_base64: str = Field(description="PNG or JPEG bytes, base64")
    bbox: list[float] | str | None = Field(None, description="[x, y, w, h] in pixels of the image")
    K: list[list[float]] | list[float] | str | None = Field(None, description="3×3 intrinsics or 9 numbers row-major")
    mask_base64: str | None = Field(None, description="PNG mask of the image's size, base64")
    object_ids: list[str] | str | None = Field(None, description="restrict to these objects (empty: all objects)")
    top_k: int = Field(1, ge=1, le=100)


class ObjectCreated(BaseModel):
    id: str
    job: str
    status: str


class ObjectInfo(BaseModel):
    id: str
    name: str
    status: Literal["queued", "rendering", "embedding", "ready", "failed", "stale"]
    reason: str | None = Field(description="why the object failed or is stale")
    progress: float = Field(ge=0, le=1)
    template_count: int
    views: str
    inplane_step_deg: float
    units: str | None
    job: str | None
    created_at: float
    updated_at: float

    @classmethod
    def from_record(cls, record) -> ObjectInfo:
        """From a ``service.store.repository.ObjectRecord``."""
        return cls(id=record.id, name=record.name, status=record.status, reason=record.reason,
                   progress=max(0.0, min(1.0, record.progress)), template_count=record.template_count,
                   views=record.views, inplane_step_deg=record.inplane_step_deg, units=record.units,
                   job=record.job_id, created_at=record.created_at, updated_at=record.updated_at)


class ObjectList(BaseModel):
    objects: list[ObjectInfo]


class Health(BaseModel):
    status: Literal["ok"]


class Readiness(BaseModel):
    ready: bool
    objects_loaded: int
    objects_failed: int
    model: ModelInfo | None
    reason: str | None

