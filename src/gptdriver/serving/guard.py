"""What every request to the server passes before any endpoint sees it (an ASGI middleware).

* **Authentication**: with an API key, ``/v1/`` requests need ``Authorization: Bearer KEY``
  (401 ``invalid_api_key`` otherwise, as OpenAI answers); ``/health`` and ``/docs`` stay open.
* **Size**: a body over ``max_body_bytes`` is refused with 413 before it is read whole, so a huge
  upload costs neither time nor memory.
* **Safe JSON**: a JSON body is parsed by :func:`gptdriver.safejson.parse` (bounded depth and
  integer length, no NaN or Infinity) and refused with 400 when it fails; the endpoint then
  parses a body known to be safe.

Errors have OpenAI's shape, ``{"error": {"message", "type", "param", "code"}}``.
"""

from __future__ import annotations

import hmac
import json

from gptdriver.errors import GptDriverError
from gptdriver.safejson import JsonLimits, parse

# A prompt with many objects and exemplars is ~100 KB; larger prompts are still read, to be answered
# 400 context_length_exceeded as OpenAI does, up to this size.
DEFAULT_MAX_BODY_BYTES = 8 << 20
BODY_LIMITS = JsonLimits(max_depth=16)


def error_body(message: str, error_type: str, code: str | int | None) -> dict:
    return {"error": {"message": message, "type": error_type, "param": None, "code": code}}


class RequestGuard:
    """ASGI middleware around ``app``; ``api_key`` None serves everyone."""

    def __init__(self, app, *, api_key: str | None = None, max_body_bytes: int = DEFAULT_MAX_BODY_BYTES):
        self.app = app
        self.api_key = api_key
        self.max_body_bytes = max_body_bytes

    async def __call__(self, scope, receive, send):
        if scope["type"] != "http":
            return await self.app(scope, receive, send)
        headers = {name.decode("latin-1").lower(): value.decode("latin-1") for name, value in scope["headers"]}
        if self.api_key is not None and scope["path"].startswith("/v1/") and not self._authorised(headers):
            return await _answer(
                send,
                401,
                error_body(
                    "Incorrect or missing API key; send 'Authorization: Bearer KEY'",
                    "invalid_request_error",
                    "invalid_api_key",
                ),
            )
        if scope["method"] not in ("POST", "PUT", "PATCH"):
            return await self.app(scope, receive, send)
        declared = headers.get("content-length", "")
        if declared.isdigit() and int(declared) > self.max_body_bytes:
            return await _answer(send, 413, self._too_large())
        body, more = bytearray(), True
        while more:
            message = await receive()
            if message["type"] == "http.disconnect":
                return
            body += message.get("body", b"")
            more = message.get("more_body", False)
            if len(body) > self.max_body_bytes:
                return await _answer(send, 413, self._too_large())
        if "json" in headers.get("content-type", "json"):
            try:
                parse(bytes(body), "request body", limits=BODY_LIMITS)
            except GptDriverError as exc:
                return await _answer(send, 400, error_body(str(exc), "invalid_request_error", "invalid_json"))
        replayed = False

        async def replay():
            nonlocal replayed
            if replayed:
                return await receive()  # the disconnect, when it comes
            replayed = True
            return {"type": "http.request", "body": bytes(body), "more_body": False}

        return await self.app(scope, replay, send)

    def _authorised(self, headers: dict[str, str]) -> bool:
        scheme, _, token = headers.get("authorization", "").partition(" ")
        return scheme.lower() == "bearer" and hmac.compare_digest(token.strip().encode(), self.api_key.encode())

    def _too_large(self) -> dict:
        return error_body(
            f"request body larger than the {self.max_body_bytes} bytes this server takes",
            "invalid_request_error",
            "request_too_large",
        )


async def _answer(send, status: int, body: dict) -> None:
    payload = json.dumps(body).encode()
    headers = [(b"content-type", b"application/json"), (b"content-length", str(len(payload)).encode())]
    await send({"type": "http.response.start", "status": status, "headers": headers})
    await send({"type": "http.response.body", "body": payload})
