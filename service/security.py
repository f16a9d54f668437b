"""Bearer tokens: writes need the write token; reads need the read token if one is set.

Tokens are compared in constant time (`hmac.compare_digest` over SHA-256
digests, so not even the length leaks). With no write token configured the
write routes are refused outright, with a message that says how to enable
them: an open write API would let anyone poison the online model.

Refusals follow RFC 6750 3.1, so that a controller in any language acts on the status:
401 where the token is missing (the bare challenge `Bearer`) or is no token of the service
(`error="invalid_token"`), 403 where it is valid but may not do what was asked (the read
token on a write: `error="insufficient_scope"`), 400 where its `Authorization` header is
malformed (`error="invalid_request"`): it comes twice, or it names the Bearer scheme with no
token after it, which is no request without a token (RFC 6750 3.1), or with blanks inside
its token. The code also travels
in the problem document (`bearer_error`), which a WebSocket message's error reply carries
where no header can be sent.
"""

from __future__ import annotations

import hashlib
import hmac
from collections.abc import Iterable
from typing import Annotated, Any, Literal

from fastapi import Depends, HTTPException, Request
from fastapi.security import HTTPAuthorizationCredentials, HTTPBearer
from starlette.datastructures import Headers

from service.headers import single_header
from service.schemas import BearerError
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


CHALLENGE = "WWW-Authenticate"
"""The header of an auth refusal's challenge (RFC 6750 3)."""


def challenge(status: int, bearer_error: BearerError | None) -> str | None:
    """The `WWW-Authenticate` value of a refusal (`Refused`), None where it has none: every
    401 challenges (the bare `Bearer` where no token was sent), a refusal with an RFC 6750
    code names it, and writes switched off (403 without a code) challenge nothing: no token
    would do."""
    if bearer_error is not None:
        return f'Bearer error="{bearer_error}"'
    return "Bearer" if status == 401 else None


CHALLENGES: dict[int, tuple[bool, str, str]] = {
    400: (False, 'Bearer error="invalid_request"',
          'where the Authorization header came twice, or as `Bearer` with no token or '
          'with blanks inside it (`invalid_request`)'),
    401: (True, 'Bearer( error="invalid_token")?',
          '`Bearer`, with `error="invalid_token"` where the token sent is none of the '
          'service\'s'),
    403: (False, 'Bearer error="insufficient_scope"',
          'for the read token on a write (`insufficient_scope`); none where writes are off'),
}
"""What `challenge` sends with each status it is sent with: whether every answer of that
status has it, the values it takes (a regular expression), and when; the OpenAPI
documents these (`service.openapi`), and a test holds the answers to them."""


class Refused(HTTPException):
    """An auth refusal: its status, its detail, and its RFC 6750 error code (None for a
    request with no token, which gets the bare challenge, and for writes switched off,
    which no token mends), from which its `WWW-Authenticate` header follows."""

    def __init__(self, status: int, detail: str, bearer_error: BearerError | None = None
                 ) -> None:
        value = challenge(status, bearer_error)
        super().__init__(status, detail, headers=None if value is None else {CHALLENGE: value})
        self.bearer_error = bearer_error


def _digest(token: str) -> bytes:
    return hashlib.sha256(token.encode()).digest()


EMPTY_BEARER = ("the Authorization header names the Bearer scheme but carries no token: "
                "send 'Authorization: Bearer <token>'")
"""The detail of a Bearer credential with nothing after the scheme (`authorization`)."""


BLANKS_INSIDE = ("the Bearer credential has blanks inside: send one token after the scheme, "
                 "'Authorization: Bearer <token>' (no token of the service has any)")
"""The detail of a Bearer credential that is more than one token (`authorization`)."""

_BLANKS = " \t"


def _bearer_credential(authorization: str) -> str | None:
    """What follows the Bearer scheme and the blanks after it (spaces or tabs) in an
    Authorization header's value, its own outer blanks cut ("" where nothing does), None
    where the value names another scheme."""
    value = authorization.strip(_BLANKS)
    cut = next((i for i, c in enumerate(value) if c in _BLANKS), len(value))
    return value[cut:].strip(_BLANKS) if value[:cut].lower() == "bearer" else None


def bearer_token(authorization: str | None) -> str | None:
    """The token of an 'Authorization: Bearer <token>' header, else None (no header, or
    another scheme; the Bearer scheme alone is refused before, by `authorization`)."""
    return (_bearer_credential(authorization) or None) if authorization else None


class Auth:
    """Decides per request; `problem_*` return the `Refused` to raise, or None when allowed."""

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

    def _known(self, token: str) -> tuple[bool, bool]:
        """Whether `token` is the read token, and whether it is the write token. Both
        comparisons always run: which token matched must not show in the timing."""
        return self._matches(token, self._read), self._matches(token, self._write)

    def problem_write(self, authorization: str | None) -> Refused | None:
        if self._write is None:
            return Refused(403, WRITE_DISABLED)
        token = bearer_token(authorization)
        if token is None:
            return Refused(401, "missing bearer token: send 'Authorization: Bearer <write "
                                "token>'")
        is_read, is_write = self._known(token)
        if is_write:
            return None
        if is_read:  # a valid token of another scope: sending it again cannot help
            return Refused(403, f"insufficient scope: the bearer token is the read token, "
                                f"which may read but not write; writes need the write token "
                                f"({ENV_PREFIX}WRITE_TOKEN)", "insufficient_scope")
        return Refused(401, "invalid bearer token for a write route", "invalid_token")

    def problem_read(self, authorization: str | None) -> Refused | None:
        if self._read is None:
            return None
        token = bearer_token(authorization)
        if token is None:
            return Refused(401, "missing bearer token: reads need 'Authorization: Bearer "
                                "<read token>'")
        if not any(self._known(token)):
            return Refused(401, "invalid bearer token", "invalid_token")
        return None


Access = Literal["read", "write"]


def authorization(headers: Headers) -> str | None:
    """The request's Authorization header; `Refused` (400, invalid_request) where it is
    malformed, even where reads are open: where it comes twice (`single_header`: which one
    counts is open), and where it is the Bearer scheme with no token after it (RFC 6750
    3.1: a malformed request, not one without credentials: a client that meant to send a
    token, its variable empty, is told so rather than "missing bearer token"), and where
    the credential after the scheme has blanks inside (no token of the service has any:
    `service.token_problem`)."""
    try:
        value = single_header(headers, "authorization")
    except HTTPException as e:
        raise Refused(e.status_code, str(e.detail), "invalid_request") from None
    credential = None if value is None else _bearer_credential(value)
    if credential == "":
        raise Refused(400, EMPTY_BEARER, "invalid_request")
    if credential is not None and any(c in _BLANKS for c in credential):
        raise Refused(400, BLANKS_INSIDE, "invalid_request")
    return value


def authorize(auth: Auth, kind: Access, headers: Headers) -> None:
    """The check of every route and of the stream's handshake: `Refused` unless allowed."""
    value = authorization(headers)
    if kind == "read":
        if auth.reads_open:
            return
        problem = auth.problem_read(value)
    else:
        problem = auth.problem_write(value)
    if problem is not None:
        raise problem


def required_access(dependencies: Iterable[Any]) -> Access | None:
    """What a route's dependencies (`APIRoute.dependencies`) require: "write" with
    `require_write` among them, else "read" with `require_read`, else None."""
    calls = {getattr(d, "dependency", None) for d in dependencies}
    return "write" if require_write in calls else "read" if require_read in calls else None


async def require_write(request: Request, _: Bearer = None) -> None:
    """Dependency of every write route (`_` puts the bearer scheme into the OpenAPI)."""
    authorize(request.app.state.auth, "write", request.headers)


async def require_read(request: Request) -> None:
    """Dependency of the read routes (the mask routes call `authorize` themselves).

    No bearer scheme in its signature: reads are open unless a read token is set, and
    `service.openapi` declares the scheme on them only then.
    """
    authorize(request.app.state.auth, "read", request.headers)
