"""Admin API: register, inspect, list and delete objects (Bearer admin token)."""

from __future__ import annotations

from typing import Annotated, Literal

from fastapi import APIRouter, File, Form, UploadFile, status
from fastapi.responses import Response

from service.api.deps import AdminDep, RuntimeDep
from service.api.schemas import ErrorResponse, ObjectCreated, ObjectInfo, ObjectList
from service.config import Settings

VIEWS_DESCRIPTION = ("viewpoint set, e.g. upper-2 or full-2; views × in-plane copies may not exceed "
                     f"max_templates_per_object ({Settings.model_fields['max_templates_per_object'].default:,} "
                     "by default)")

router = APIRouter(prefix="/objects", tags=["objects"], dependencies=[AdminDep],
                   responses={401: {"model": ErrorResponse}, 403: {"model": ErrorResponse}})


@router.post("", status_code=status.HTTP_202_ACCEPTED, response_model=ObjectCreated,
             summary="Upload a mesh; its templates are rendered and embedded in the background",
             responses={413: {"model": ErrorResponse}, 415: {"model": ErrorResponse},
                        422: {"model": ErrorResponse}, 503: {"model": ErrorResponse}})
def register_object(
    runtime: RuntimeDep,
    mesh: Annotated[UploadFile, File(description="PLY, OBJ, STL, GLB or GLTF; the extension picks the parser")],
    name: Annotated[str, Form(min_length=1, max_length=200)],
    units: Annotated[Literal["mm", "cm", "m"] | None, Form(description="file units; inferred if omitted")] = None,
    views: Annotated[str | None, Form(description=VIEWS_DESCRIPTION)] = None,
    inplane_step_deg: Annotated[float | None, Form(gt=0, le=360, description="360 = no in-plane copies")] = None,
) -> ObjectCreated:
    record = runtime.register_object(filename=mesh.filename, stream=mesh.file, name=name, units=units, views=views,
                                     inplane_step_deg=inplane_step_deg)
    return ObjectCreated(id=record.id, job=record.job_id, status=record.status)


@router.get("", response_model=ObjectList, summary="All objects and their build status")
def list_objects(runtime: RuntimeDep) -> ObjectList:
    return ObjectList(objects=[ObjectInfo.from_record(r) for r in runtime.list_objects()])


@router.get("/{object_id}", response_model=ObjectInfo, summary="One object's build status",
            responses={404: {"model": ErrorResponse}})
def get_object(runtime: RuntimeDep, object_id: str) -> ObjectInfo:
    return ObjectInfo.from_record(runtime.get_object(object_id))


@router.delete("/{object_id}", status_code=status.HTTP_204_NO_CONTENT, summary="Stop serving and delete",
               responses={404: {"model": ErrorResponse}})
def delete_object(runtime: RuntimeDep, object_id: str) -> None:
    runtime.delete_object(object_id)


@router.get("/{object_id}/templates/{index}.png", response_class=Response,
            summary="A rendered template image (the crop the bank embedded)",
            responses={200: {"content": {"image/png": {}}}, 404: {"model": ErrorResponse},
                       409: {"model": ErrorResponse}})
def get_template_image(runtime: RuntimeDep, object_id: str, index: int) -> Response:
    return Response(runtime.template_png(object_id, index), media_type="image/png")
