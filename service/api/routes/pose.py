"""POST /pose: the public inference route (optional X-API-Key)."""

from __future__ import annotations

from typing import Any

from fastapi import APIRouter, Request

from service.api.deps import ApiKeyDep, PosesDep
from service.api.pose_request import POSE_REQUEST_BODY, read_pose_request
from service.api.pose_response import pose_response
from service.schemas import MALFORMED_BODY, ErrorResponse, PoseResponse

router = APIRouter(tags=["pose"])

def image_route_errors(unprocessable: str) -> dict[int | str, dict[str, Any]]:
    """The error answers of a route that takes an image (/pose, /detect); ``unprocessable`` says what its 422s
    are beyond the schema."""
    errors: dict[int | str, dict[str, Any]] = {code: {"model": ErrorResponse}
                                               for code in (401, 403, 404, 409, 413, 415, 422, 503)}
    errors[400] = MALFORMED_BODY
    errors[401] = {"model": ErrorResponse, "description": "an API key is configured and X-API-Key is missing"}
    errors[403] = {"model": ErrorResponse, "description": "an API key is configured and X-API-Key is wrong"}
    errors[422] = {"model": ErrorResponse, "description": unprocessable}
    return errors


_ERRORS = image_route_errors("invalid fields, or what the schema cannot say: an image that does not decode (or a "
                             "mask of another size), a box that misses the image or dwarfs it, K not a pinhole "
                             "matrix")


# X-API-Key is checked only when Settings.api_key is set; the empty requirement says that a request without
# it is served otherwise.
@router.post("/pose", response_model=PoseResponse, dependencies=[ApiKeyDep], responses=_ERRORS,
             summary="Orientation (and, with K and bbox, position) of the object in an image crop",
             openapi_extra={"requestBody": POSE_REQUEST_BODY, "security": [{}]})
async def estimate_pose(poses: PosesDep, request: Request) -> PoseResponse:
    # Admission first: an overloaded server refuses without parsing or decoding anything. It still reads the
    # upload off the socket: closing a connection with unread bytes makes the kernel send a reset, which a
    # client can see instead of the 503.
    async with poses.admit(before_refusal=lambda: discard_body(request)):
        pose_request = await read_pose_request(request, poses.settings)
        return pose_response(await poses.estimate_async(pose_request))


async def discard_body(request: Request) -> None:
    """Read and drop the request body (its size is already capped by the body-size middleware)."""
    async for _ in request.stream():
        pass
