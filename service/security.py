"""Bearer tokens: writes need the write token; reads need the read token if one is set.

Tokens are compared in constant time (`hmac.compare_digest` over SHA-256
digests, so not even the length leaks). With no write token configured the
write routes are refused outright, with a message that says how to enable
them: an open write API would let anyone poison the online model.
"""

from __future__ import annotations

import hashlib
import hmac
from typing import Annotated, Literal

from fastapi import Depends, HTTPException, Request
from fastapi.security import HTTPAuthorizationCredentials, HTTPBearer
from starlette.datastructures import Headers

from service.headers import single_header
from service.settings import ENV_PREFIX, Settings

bearer_scheme = HTTPBearer(
    auto_error=False,
    description=f"`Authorization: Bearer <token>`; the tokens are the settings "
    f"{ENV_PREFIX}WRITE_TOKEN (writes, and reads) and {ENV_PREFIX}READ_TOKEN (reads).",
)

Bearer = Annotated[HTTPAuthorizationCredentials | None, Depends(bearer_scheme)]

WRITE_DISABLED = (
    f"write routes are disabled: set {ENV_PREFIX}WRITE_TOKEN to a secret when starting the "
    "service, then send it as 'Authorization: Bearer <token>'"
)


def _digest(token: str) -> bytes:
    return hashlib.sha256(token.encode()).digest()


def bearer_token(authorization: str | None) -> str | None:
    """The token of an 'Authorization: Bearer <token>' header, else None."""
    if not authorization:
        return None
    scheme, _, token = authorization.partition(" ")
    if scheme.lower() != "bearer" or not token.strip():
        return None
    return token.strip()


class Auth:
    """Decides per request; `problem_*` return (status, message) or None when allowed."""

    def __init__(self, settings: Settings) -> None:
        self._write = _digest(settings.write_token.get_secret_value()) if settings.write_token \
            else None
        self._read = _digest(settings.read_token.get_secret_value()) if settings.read_token \
            else None

    @property
    def reads_open(self) -> bool:
        return self._read is None

    @property
    def writes_enabled(self) -> bool:
        return self._write is not None

    @staticmethod
    def _matches(token: str | None, expected: bytes | None) -> bool:
        if token is None or expected is None:
            return False
        return hmac.compare_digest(_digest(token), expected)

    def problem_write(self, authorization: str | None) -> tuple[int, str] | None:
        if self._write is None:
            return 403, WRITE_DISABLED
        token = bearer_token(authorization)
        if token is None:
            return 401, "missing bearer token: send 'Authorization: Bearer <write token>'"
        if not self._matches(token, self._write):
            return 401, "invalid bearer token for a write route"
        return None

    def problem_read(self, authorization: str | None) -> tuple[int, str] | None:
        if self._read is None:
            return None
        token = bearer_token(authorization)
        if token is None:
            return 401, "missing bearer token: reads need 'Authorization: Bearer <read token>'"
        # Both comparisons always run: which token matched must not show in the timing.
        ok_read = self._matches(token, self._read)
        ok_write = self._matches(token, self._write)
        if not (ok_read or ok_write):
            return 401, "invalid bearer token"
        return None


def authorize(auth: Auth, kind: Literal["read", "write"], headers: Headers) -> None:
    """The HTTP check of every route: HTTPException (401 asks for Bearer) unless allowed;
    400 for a request with two Authorization headers, even where reads are open."""
    authorization = single_header(headers, "authorization")
    if kind == "read":
        if auth.reads_open:
            return
        problem = auth.problem_read(authorization)
    else:
        problem = auth.problem_write(authorization)
    if problem is not None:
        status, message = problem
        headers = {"WWW-Authenticate": "Bearer"} if status == 401 else None
        raise HTTPException(status, message, headers=headers)


async def require_write(request: Request, _: Bearer = None) -> None:
    """Dependency of every write route (`_` puts the bearer scheme into the OpenAPI)."""
    authorize(request.app.state.auth, "write", request.headers)


async def require_read(request: Request) -> None:
    """Dependency of the read routes (the mask routes call `authorize` themselves).

    No bearer scheme in its signature: reads are open unless a read token is set, and
    `service.openapi` declares the scheme on them only then.
    """
    authorize(request.app.state.auth, "read", request.headers)
