"""Request-body size limits enforced while the body streams in, before anything buffers it whole."""

from __future__ import annotations

import json

from starlette.types import ASGIApp, Message, Receive, Scope, Send

from service.errors import PayloadTooLarge

BODY_TOO_LARGE_SCOPE_KEY = "posebank.body_too_large"


class BodySizeLimit:
    """Refuses bodies over a per-path limit with 413: at once from Content-Length when declared, else by
    counting streamed bytes and raising ``PayloadTooLarge`` from ``receive`` (the app's handler maps it)."""

    def __init__(self, app: ASGIApp, limits: dict[str, int], default_limit: int):
        self.app = app
        self.limits = limits
        self.default_limit = default_limit

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        limit = self.limits.get(scope.get("path", ""), self.default_limit)
        declared = dict(scope.get("headers") or ()).get(b"content-length")
        if declared is not None:
            try:
                too_large = int(declared) > limit
            except ValueError:
                too_large = False  # the server rejects a malformed header itself
            if too_large:
                await _send_413(send, f"request body is {int(declared)} bytes; the limit here is {limit}")
                return
        received = 0

        async def counting_receive() -> Message:
            nonlocal received
            message = await receive()
            if message["type"] == "http.request":
                received += len(message.get("body", b""))
                if received > limit:
                    scope[BODY_TOO_LARGE_SCOPE_KEY] = True
                    raise PayloadTooLarge(f"request body is over the {limit}-byte limit here")
            return message

        await self.app(scope, counting_receive, send)


async def _send_413(send: Send, message: str) -> None:
    body = json.dumps({"error": {"code": PayloadTooLarge.code, "message": message}}).encode()
    await send({"type": "http.response.start", "status": 413,
                "headers": [(b"content-type", b"application/json"), (b"content-length", str(len(body)).encode()),
                            (b"connection", b"close")]})
    await send({"type": "http.response.body", "body": body})
