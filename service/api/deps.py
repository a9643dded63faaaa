"""FastAPI dependencies: the app's Runtime, its two use-case services, and the two auth checks.

All are ``async def``: none of them blocks, and FastAPI runs a plain ``def`` dependency in its thread pool, a
thread hop per dependency on every request."""

from __future__ import annotations

import hmac
from typing import Annotated, Any, Protocol

from fastapi import Depends, Request
from fastapi.security import APIKeyHeader, HTTPAuthorizationCredentials, HTTPBearer

from service.api.errors import AdminDisabled, Forbidden, Unauthorized
from service.config import Settings
from service.errors import NotReady
from service.usecases.objects import ObjectService
from service.usecases.pose import PoseService


class Runtime(Protocol):
    """What the routes use of the app's composition root (``service.runtime.Runtime``, on ``app.state``): typed
    here so that the HTTP layer does not import the module that wires it."""

    settings: Settings
    objects: ObjectService | None
    poses: PoseService | None

    def readiness_report(self) -> Any: ...

    def render_metrics(self) -> bytes: ...


async def get_runtime(request: Request) -> Runtime:
    return request.app.state.runtime


RuntimeDep = Annotated[Runtime, Depends(get_runtime)]


async def get_objects(runtime: RuntimeDep) -> ObjectService:
    if runtime.objects is None:  # only before the lifespan has started the runtime
        raise NotReady("the service is starting")
    return runtime.objects


async def get_poses(runtime: RuntimeDep) -> PoseService:
    if runtime.poses is None:
        raise NotReady("the service is starting")
    return runtime.poses


ObjectsDep = Annotated[ObjectService, Depends(get_objects)]
PosesDep = Annotated[PoseService, Depends(get_poses)]

# auto_error=False: we raise our own typed errors (401 vs 403, one error shape); these objects only
# read the headers and declare the security schemes in the OpenAPI document.
_bearer = HTTPBearer(auto_error=False, scheme_name="AdminToken", description="Settings.admin_token")
_api_key = APIKeyHeader(name="X-API-Key", auto_error=False, scheme_name="ApiKey",
                        description="Settings.api_key (only enforced when set)")


def _same_secret(given: str, expected: str) -> bool:
    return hmac.compare_digest(given.encode("utf-8"), expected.encode("utf-8"))


async def require_admin(request: Request, runtime: RuntimeDep,
                        credentials: Annotated[HTTPAuthorizationCredentials | None, Depends(_bearer)] = None) -> None:
    """Bearer token for the admin routes. With no token configured the admin API is switched off (403),
    never open: an unconfigured deployment must not let anyone upload meshes."""
    token = runtime.settings.admin_token
    if token is None or not token.get_secret_value():
        raise AdminDisabled("the admin API is disabled: no admin token is configured (set POSEBANK_ADMIN_TOKEN)")
    if credentials is None:
        if request.headers.get("authorization"):
            raise Unauthorized("Authorization header must be 'Bearer <admin token>'")
        raise Unauthorized("missing Authorization: Bearer <admin token>")
    if not _same_secret(credentials.credentials, token.get_secret_value()):
        raise Forbidden("wrong admin token")


async def require_api_key(runtime: RuntimeDep, x_api_key: Annotated[str | None, Depends(_api_key)] = None) -> None:
    """Optional key for /pose: enforced only when Settings.api_key is set."""
    key = runtime.settings.api_key
    if key is None or not key.get_secret_value():
        return
    if not x_api_key:
        raise Unauthorized("missing X-API-Key header")
    if not _same_secret(x_api_key, key.get_secret_value()):
        raise Forbidden("wrong API key")


AdminDep = Depends(require_admin)
ApiKeyDep = Depends(require_api_key)
