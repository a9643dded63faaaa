"""Admin API: register, inspect, list and delete objects (Bearer admin token)."""

from __future__ import annotations

from typing import Annotated, Any, Literal

from fastapi import APIRouter, File, Form, UploadFile, status
from fastapi.responses import Response
from pydantic import WithJsonSchema

from service.api.deps import AdminDep, ObjectsDep
from service.config import Settings
from service.schemas import (
    MALFORMED_BODY,
    CoarseMesh,
    ErrorResponse,
    ObjectCreated,
    ObjectInfo,
    ObjectList,
    record_mesh_info,
    record_warnings,
)
from service.store.files import MESH_EXTENSIONS
from service.usecases.objects import COARSE_MESH_MAX_FACES, NAME_PATTERN, VIEWS_PATTERN

UNITS_DESCRIPTION = "file units; inferred if omitted or empty"
_EMPTY_TEXT = {"type": "string", "maxLength": 0}  # a form field sent empty: as if omitted
INPLANE_DESCRIPTION = "in-plane step in degrees; 360 = no in-plane copies"
VIEWS_DESCRIPTION = ("viewpoint set, e.g. upper-2 or full-2; views × in-plane copies may not exceed "
                     f"max_templates_per_object ({Settings.model_fields['max_templates_per_object'].default:,} "
                     "by default; else 422)")


def _any_case(text: str) -> str:
    return "".join(f"[{c.lower()}{c.upper()}]" if c.isalpha() else c for c in text)


# The part's filename picks the parser by its extension, in any case (``ObjectService.register``).
_MESH_FILENAME_PATTERN = (r'(?:^|;)[ \t]*filename="[^"]*[^"/]\.(?:'
                          + "|".join(_any_case(ext) for ext in MESH_EXTENSIONS) + r')"[ \t]*(?:;|$)')
_MESH_PART_ENCODING = {
    "contentType": "application/octet-stream",
    "headers": {
        "Content-Disposition": {
            "description": "the part's filename ends in the mesh format's extension "
                           f"({', '.join('.' + ext for ext in MESH_EXTENSIONS)}, any case), else 422 "
                           "unsupported_mesh_format",
            "required": True,
            "schema": {"type": "string", "pattern": _MESH_FILENAME_PATTERN},
            "example": 'form-data; name="mesh"; filename="mesh.ply"',
        },
    },
}

# The object a response names, for the stateful clients (and readers) of this document.
_OBJECT_LINKS: dict[str, dict[str, Any]] = {
    "get_object": {"operationId": "get_object", "description": "its build status"},
    "delete_object": {"operationId": "delete_object", "description": "stop serving it and delete it"},
    "get_template_image": {"operationId": "get_template_image", "description": "its first template image",
                           "parameters": {"index": 0}},
}


def _links(object_id: str, delete: bool = True) -> dict:
    """The links from a response naming an object; ``delete`` False leaves out deleting it (a listing's first
    object is one the caller did not make: a stateful client that follows links must not delete what others
    registered)."""
    return {name: {**link, "parameters": {"object_id": object_id, **link.get("parameters", {})}}
            for name, link in _OBJECT_LINKS.items() if delete or name != "delete_object"}


router = APIRouter(prefix="/objects", tags=["objects"], dependencies=[AdminDep],
                   responses={401: {"model": ErrorResponse}, 403: {"model": ErrorResponse},
                              422: {"model": ErrorResponse, "description": "invalid parameters (validation_error)"},
                              503: {"model": ErrorResponse, "description": "replicas: the database or the S3 bank "
                                    "store cannot be reached (store_unavailable, bank_store_unavailable)"}})


@router.post("", status_code=status.HTTP_202_ACCEPTED, response_model=ObjectCreated,
             summary="Upload a mesh; its templates are rendered and embedded in the background",
             responses={202: {"links": _links("$response.body#/id")},
                        400: MALFORMED_BODY, 413: {"model": ErrorResponse}, 415: {"model": ErrorResponse},
                        422: {"model": ErrorResponse,
                              "description": "invalid fields, a file that is not a mesh of its extension's format "
                                             "(invalid_mesh and its subcodes), or more templates than "
                                             "max_templates_per_object"},
                        503: {"model": ErrorResponse, "description": "the build queue is full (job_queue_full); "
                              "replicas: the database or the S3 bank store cannot be reached (store_unavailable, "
                              "bank_store_unavailable)"}},
             openapi_extra={"requestBody": {"content": {"multipart/form-data": {
                 "encoding": {"mesh": _MESH_PART_ENCODING}}}}})
def register_object(
    objects: ObjectsDep,
    mesh: Annotated[UploadFile, File(description="PLY, OBJ, STL, GLB or GLTF, or a ZIP of one of them with the "
                                                 "files it references (MTL, textures, .bin); the extension picks "
                                                 "the parser")],
    # ObjectService.register checks name and views (invalid_input) as the patterns say.
    name: Annotated[str, Form(min_length=1, max_length=200, description="not only white space",
                              json_schema_extra={"pattern": NAME_PATTERN})],
    # A multipart field is text or absent, never null: the schema offers no null. Sent empty, it counts as
    # absent (FastAPI's form handling), which the schema says too.
    units: Annotated[Literal["mm", "cm", "m"] | None, Form(description=UNITS_DESCRIPTION),
                     WithJsonSchema({"type": "string", "enum": ["mm", "cm", "m", ""],
                                     "description": UNITS_DESCRIPTION})] = None,
    views: Annotated[str | None, Form(description=VIEWS_DESCRIPTION),
                     WithJsonSchema({"anyOf": [{"type": "string", "pattern": VIEWS_PATTERN}, _EMPTY_TEXT],
                                     "description": VIEWS_DESCRIPTION})] = None,
    inplane_step_deg: Annotated[float | None, Form(gt=0, le=360, description=INPLANE_DESCRIPTION),
                                WithJsonSchema({"anyOf": [{"type": "number", "exclusiveMinimum": 0, "maximum": 360},
                                                          _EMPTY_TEXT],
                                                "description": INPLANE_DESCRIPTION})] = None,
) -> ObjectCreated:
    record = objects.register(filename=mesh.filename, stream=mesh.file, name=name, units=units, views=views,
                                     inplane_step_deg=inplane_step_deg)
    return ObjectCreated(id=record.id, job=record.job_id, status=record.status, mesh=record_mesh_info(record),
                         warnings=record_warnings(record))


@router.get("", response_model=ObjectList, summary="All objects and their build status",
            responses={200: {"links": _links("$response.body#/objects/0/id", delete=False)}})
def list_objects(objects: ObjectsDep) -> ObjectList:
    return ObjectList(objects=[ObjectInfo.from_record(r) for r in objects.list()])


@router.get("/{object_id}", response_model=ObjectInfo, summary="One object's build status",
            responses={404: {"model": ErrorResponse}})
def get_object(objects: ObjectsDep, object_id: str) -> ObjectInfo:
    return ObjectInfo.from_record(objects.get(object_id))


@router.delete("/{object_id}", status_code=status.HTTP_204_NO_CONTENT, summary="Stop serving and delete",
               responses={404: {"model": ErrorResponse}})
def delete_object(objects: ObjectsDep, object_id: str) -> None:
    objects.delete(object_id)


@router.get("/{object_id}/templates/{index}.png", response_class=Response,
            summary="A rendered template image (the crop the bank embedded)",
            responses={200: {"content": {"image/png": {}}}, 404: {"model": ErrorResponse},
                       409: {"model": ErrorResponse}})
def get_template_image(objects: ObjectsDep, object_id: str, index: int) -> Response:
    return Response(objects.template_png(object_id, index), media_type="image/png")


@router.get("/{object_id}/coarse-mesh", response_model=CoarseMesh,
            summary=f"The mesh reduced to at most {COARSE_MESH_MAX_FACES:,} faces, to draw its outline",
            responses={404: {"model": ErrorResponse}})
def get_coarse_mesh(objects: ObjectsDep, object_id: str) -> CoarseMesh:
    coarse, bounds = objects.coarse_mesh(object_id)
    return CoarseMesh(vertices_mm=coarse.vertices.round(2).tolist(), faces=coarse.faces.tolist(),
                      bounds_mm=bounds.round(3).tolist(), source_faces=coarse.source_faces,
                      cell_mm=round(coarse.cell, 3))
