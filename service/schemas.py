"""Request and response bodies. Field names are the public API; change them only with the openapi.yaml."""

from __future__ import annotations

import json
from typing import Annotated, Literal

from pydantic import BaseModel, ConfigDict, Field, WithJsonSchema

from service.engine.geometry.crop import MAX_BBOX_SCALE
from service.usecases import inputs


class ErrorBody(BaseModel):
    code: str = Field(description="stable machine-readable error code, e.g. invalid_bbox")
    message: str


class ErrorResponse(BaseModel):
    error: ErrorBody


# The 400 of the routes that take a form: FastAPI/Starlette refuse a body they cannot parse before any field
# is read (``service.app`` maps it to the one error shape).
MALFORMED_BODY = {"model": ErrorResponse,
                  "description": "a body that cannot be parsed (bad_request): multipart without a boundary or with "
                                 "broken framing, or over the form parser's limits"}


class Rotation(BaseModel):
    matrix: list[list[float]] = Field(description="3×3 row-major object→camera rotation, OpenCV axes")
    quaternion: list[float] = Field(description="(w, x, y, z), w >= 0")
    frame: Literal["camera", "crop"] = Field(
        description="'camera' when K was given (corrected for the off-axis crop), else 'crop'")


_CONFIDENCE_DESCRIPTION = ("calibrated probability (0-1) that the object is right and the rotation within 15°, "
                           "fitted with the model on synthetic renders; null when the model has no calibration")
_POSE_SOURCE_DESCRIPTION = ("what the pose was solved from: 'correspondences' (the best templates' patches paired "
                            "with the query's and lifted to 3D with the templates' depth, then PnP: the rotation, and "
                            "with K the translation; setting pose_from) or 'templates' (the templates' refined "
                            "rotation, and with K the translation from the box's size and centre: where too few "
                            "patch pairs agreed, or pose_from is box) or 'refined' (one of those, then refined by "
                            "render-and-compare against the mesh: refinement)")
_TEMPLATE_DESCRIPTION = ("the best-matching template; the rotation is its pose refined towards its best-scoring "
                         "neighbours (setting refine_candidates; 0 returns the template's pose as is)")


class Refinement(BaseModel):
    """What the render-and-compare refinement did to a candidate's pose (request field refine)."""

    status: Literal["refined", "kept", "skipped"] = Field(
        description="refined: the pose is the refinement's (pose_source 'refined'); kept: the coarse pose was kept "
                    "(reason says why); skipped: refinement did not run for this candidate (reason)")
    reason: str | None = Field(None, description="why the coarse pose was kept or refinement skipped: behind_camera, "
                                                 "out_of_frame, degenerate_pose, too_few_pairs, moved_too_far, "
                                                 "not_better; no_intrinsics, no_mesh, not_a_hypothesis")
    coarse_pose_source: Literal["correspondences", "templates"] | None = Field(
        None, description="what the pose it started from was solved from")
    passes: int | None = Field(None, description="render-and-compare passes run")
    inliers: int | None = Field(None, description="the last pass's PnP inliers")
    pairs: int | None = Field(None, description="the last pass's pixel pairs")
    agreement: float | None = Field(None, description="how well the refined pose's render matches the image "
                                                      "(normalised gradient correlation, -1..1)")
    agreement_before: float | None = Field(None, description="the same for the coarse pose")


class PoseCandidate(BaseModel):
    object_id: str
    object_name: str
    score: float = Field(description="the paper's masked patch score of the template (its scale differs by object "
                                     "and model; confidence is comparable)")
    confidence: float | None = Field(description=_CONFIDENCE_DESCRIPTION)
    rotation: Rotation
    translation_mm: list[float] | None = Field(description="object origin in camera coordinates; needs K and bbox")
    pose_source: Literal["correspondences", "templates", "refined"] = Field(description=_POSE_SOURCE_DESCRIPTION)
    template_index: int = Field(description=_TEMPLATE_DESCRIPTION)
    refinement: Refinement | None = Field(None, description="the refinement's outcome; null when it was not asked "
                                                            "for")


class ModelInfo(BaseModel):
    name: str
    hash: str


_NO_MATCH = "; null when no candidate reached min_confidence (no match)"


class PoseResponse(BaseModel):
    """The answer is candidates[0] when its confidence reaches min_confidence; otherwise every answer field
    is null (an explicit "none of my objects") and the candidates are still listed."""

    object_id: str | None = Field(description="the answer's object" + _NO_MATCH)
    object_name: str | None = Field(description="its name" + _NO_MATCH)
    score: float | None = Field(description="the answer's template score" + _NO_MATCH)
    confidence: float | None = Field(description=_CONFIDENCE_DESCRIPTION + _NO_MATCH)
    rotation: Rotation | None = Field(description="the answer's rotation" + _NO_MATCH)
    translation_mm: list[float] | None = Field(description="object origin in camera coordinates; needs K and bbox"
                                               + _NO_MATCH)
    pose_source: Literal["correspondences", "templates", "refined"] | None = Field(
        description=_POSE_SOURCE_DESCRIPTION + _NO_MATCH)
    template_index: int | None = Field(description=_TEMPLATE_DESCRIPTION + _NO_MATCH)
    refinement: Refinement | None = Field(None, description="the answer's refinement outcome; null when it was not "
                                                            "asked for" + _NO_MATCH)
    min_confidence: float = Field(description="the threshold applied: the request's, else the server's default "
                                              "(0 when the model has no calibration)")
    boxes_tried: int = Field(description="crops the box search matched: 1 is the box as given only (the first "
                                         "answer was confident enough, or box_search was false)")
    candidates: list[PoseCandidate] = Field(description="top-k, best score first; candidates[0] is the answer "
                                                        "unless it is below min_confidence")
    model: ModelInfo
    timing_ms: dict[str, float]


def _documented(schema: dict):
    """The field's OpenAPI schema, written out: what the /pose parser (service.usecases.inputs) accepts."""
    return WithJsonSchema(schema)


_NUMBERS = {"type": "array", "items": {"type": "number"}}
_BBOX_SCHEMA = {
    "anyOf": [
        # [x, y, w, h]: w and h at least 1 pixel
        {"type": "array", "prefixItems": [{"type": "number"}, {"type": "number"}, {"type": "number", "minimum": 1},
                                          {"type": "number", "minimum": 1}], "items": False, "minItems": 4},
        {"type": "string", "pattern": inputs.number_text_pattern(4)},
        {"type": "null"},
    ],
    "default": None,
    "description": "[x, y, w, h] in pixels of the image (or the text form of the multipart field); the box must "
                   f"overlap the image and be at most {MAX_BBOX_SCALE:g}× its size (else 422 invalid_bbox)",
}
_K_SCHEMA = {
    "anyOf": [
        {"type": "array", "items": {**_NUMBERS, "minItems": 3, "maxItems": 3}, "minItems": 3, "maxItems": 3},
        {**_NUMBERS, "minItems": 9, "maxItems": 9},
        {"type": "string", "pattern": inputs.number_text_pattern(9)},
        {"type": "null"},
    ],
    "default": None,
    "description": "3×3 intrinsics or 9 numbers row-major (or the text form of the multipart field); a pinhole "
                   "matrix: fx, fy > 0, K[1][0] = 0, last row 0, 0, 1 (else 422 invalid_intrinsics)",
}


class PoseJsonRequest(BaseModel):
    """The JSON alternative to the multipart form of POST /pose."""

    # strict: JSON types as documented (no "5" for 5, no true for 1); extra keys are refused.
    model_config = ConfigDict(extra="forbid", strict=True)

    image_base64: Annotated[str, Field(description="PNG or JPEG bytes, base64 (standard alphabet, padded; a data: URL "
                                                   "prefix is allowed)",
                                       json_schema_extra={"pattern": inputs.BASE64_PATTERN})]
    bbox: Annotated[list[float] | str | None, _documented(_BBOX_SCHEMA)] = None
    K: Annotated[list[list[float]] | list[float] | str | None, _documented(_K_SCHEMA)] = None
    mask_base64: Annotated[str | None, Field(description="PNG mask of the image's size, base64"),
                           _documented({"anyOf": [{"type": "string", "pattern": inputs.BASE64_PATTERN},
                                                  {"type": "null"}], "default": None,
                                        "description": "PNG mask of the image's size, base64"})] = None
    object_ids: list[str] | str | None = Field(None, description="restrict to these objects (empty: all objects)")
    top_k: int = Field(1, ge=1, le=inputs.MAX_TOP_K)
    min_confidence: float | None = Field(None, ge=0, le=1, description=inputs.MIN_CONFIDENCE_DESCRIPTION)
    box_search: bool = Field(True, description=inputs.BOX_SEARCH_DESCRIPTION)
    refine: bool | None = Field(None, description=inputs.REFINE_DESCRIPTION)


class DetectJsonRequest(BaseModel):
    """The JSON alternative to the multipart form of POST /detect."""

    model_config = ConfigDict(extra="forbid", strict=True)

    image_base64: Annotated[str, Field(description="PNG or JPEG bytes, base64 (standard alphabet, padded; a data: URL "
                                                   "prefix is allowed)",
                                       json_schema_extra={"pattern": inputs.BASE64_PATTERN})]
    K: Annotated[list[list[float]] | list[float] | str | None, _documented(_K_SCHEMA)] = None
    object_ids: list[str] | str | None = Field(None, description="look for these objects only (empty: all objects)")
    max_detections: int = Field(inputs.DEFAULT_DETECTIONS, ge=1, le=inputs.MAX_DETECTIONS)
    min_confidence: float | None = Field(None, ge=0, le=1, description=inputs.DETECT_MIN_CONFIDENCE_DESCRIPTION)


class Detection(BaseModel):
    object_id: str
    object_name: str
    bbox: list[float] = Field(description="[x, y, w, h] of the object in the image, pixels: the answering template's "
                                          "silhouette box placed where the pose engine found the object")
    score: float = Field(description="the pose engine's template score at the box")
    proposal: float = Field(description="the cell heads' mean probability over the window the detection started "
                                        "from (0-1)")
    confidence: float | None = Field(description="calibrated probability (0-1) that the box holds this object at "
                                                 "IoU >= 0.5, fitted with the model on synthetic scenes; null when "
                                                 "the model has no detection calibration")
    rotation: Rotation
    translation_mm: list[float] | None = Field(description="object origin in camera coordinates; needs K")
    pose_source: Literal["correspondences", "templates", "refined"] = Field(description=_POSE_SOURCE_DESCRIPTION)
    template_index: int = Field(description=_TEMPLATE_DESCRIPTION)


class DetectResponse(BaseModel):
    """Every detection that reached min_confidence, best first (at most max_detections)."""

    detections: list[Detection]
    min_confidence: float = Field(description="the threshold applied: the request's, else the server's "
                                              "detect_min_confidence (0 when the model has no detection calibration)")
    proposals: int = Field(description="windows the pose engine verified")
    objects_searched: int = Field(description="objects searched: those asked for whose cell head is ready (after a "
                                              "registration the heads are fitted in the background; a detection "
                                              "fits at most 8 itself)")
    objects_verified: int = Field(description="objects whose proposals were verified: at most the server's "
                                              "detect_objects_verified, those whose best window scores highest")
    model: ModelInfo
    timing_ms: dict[str, float]


class MeshInfo(BaseModel):
    """What the service understood of the uploaded mesh."""

    units: Literal["mm", "cm", "m"] = Field(description="the file's units, given or inferred")
    units_inferred: bool = Field(description="true when units were not given and were inferred from the size")
    extent_mm: list[float] = Field(description="axis-aligned size (x, y, z) in millimetres")
    diameter_mm: float = Field(description="largest distance between two vertices, millimetres")
    faces: int
    vertices: int
    appearance: Literal["texture", "vertex_colors", "uniform"] = Field(
        description="what the templates are coloured by; uniform = one colour (grey when the mesh brought none)")


class ObjectCreated(BaseModel):
    id: str
    job: str
    status: str
    mesh: MeshInfo | None = None
    warnings: list[str] = Field(default_factory=list, description="what to know before relying on the templates")


class ObjectInfo(BaseModel):
    id: str
    name: str
    status: Literal["queued", "rendering", "embedding", "ready", "failed", "stale"]
    reason: str | None = Field(description="why the object failed or is stale")
    progress: float = Field(ge=0, le=1)
    template_count: int
    views: str
    inplane_step_deg: float
    units: str | None = Field(description="the mesh file's units, given or inferred (mesh.units_inferred says "
                                           "which); null only for objects registered before this was recorded")
    mesh: MeshInfo | None = Field(None, description="what the service understood of the mesh")
    warnings: list[str] = Field(default_factory=list, description="what to know before relying on the templates")
    job: str | None
    created_at: float
    updated_at: float

    @classmethod
    def from_record(cls, record) -> ObjectInfo:
        """From a ``service.store.repository.ObjectRecord``."""
        return cls(id=record.id, name=record.name, status=record.status, reason=record.reason,
                   progress=max(0.0, min(1.0, record.progress)), template_count=record.template_count,
                   views=record.views, inplane_step_deg=record.inplane_step_deg, units=record.units,
                   mesh=record_mesh_info(record), warnings=record_warnings(record),
                   job=record.job_id, created_at=record.created_at, updated_at=record.updated_at)


def record_mesh_info(record) -> MeshInfo | None:
    """The record's stored mesh facts (None for objects registered before they were recorded)."""
    return MeshInfo(**json.loads(record.mesh_info)) if record.mesh_info else None


def record_warnings(record) -> list[str]:
    return json.loads(record.warnings) if record.warnings else []


class CoarseMesh(BaseModel):
    """A coarse copy of an object's mesh, for drawing its outline over an image (the /ui page does)."""

    vertices_mm: list[list[float]] = Field(
        description="(x, y, z) in millimetres, in the frame the rotations and translations refer to: the mesh's "
                    "own axes, centred at its bounding-box centre")
    faces: list[list[int]] = Field(description="triangles as indices into vertices_mm, the mesh's winding")
    bounds_mm: list[list[float]] = Field(description="the full mesh's axis-aligned bounds: [min xyz, max xyz]")
    source_faces: int = Field(description="faces of the full mesh")
    cell_mm: float = Field(description="the vertex-clustering grid's cell: the outline is right to about this; 0 "
                                       "when the mesh was small enough to send whole")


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
    ort_providers: list[str] | None = Field(None, description="the ONNX Runtime execution providers the feature "
                                                              "model runs on, preferred first (POSEBANK_ORT_PROVIDERS)")

