"""Python client for controllers: mask queries, transitions, the stream, the admin routes.

Plain `http.client` on one keep-alive connection (no extra dependency, and
cheaper per call than a general HTTP library), JSON by orjson (numpy arrays
may be passed as they are). Every transition batch gets a batch id (a
random one unless given), so a batch whose answer was lost is simply sent
again: the service stores it once. Reads and such batches are retried on
connection errors (the stream's batches too, over a stream opened afresh), and
batches also on an answer that says "not now" (429, 503: `NOT_NOW`); checkpoint
writes and reloads are not. A batch that fails for
good raises with its id and its transitions (`_posting`): what was not
acknowledged is handed back, and a refused write token is named as such.
`timeout` bounds a whole call, its retries included, and a call that timed out
is not sent again (a stalled service would only get more load). A call that fails raises: no
error is ever read as an answer, so a controller never mistakes one for a mask.
Threads may share a client: their calls take turns on its connection (and on a
stream's); a client per thread calls in parallel.

    from service.client import SafetyClient, transition
    with SafetyClient("http://127.0.0.1:8000", token="...") as c:
        m = c.mask([0.05, -0.2], "Upright")
        action = m.choose(preferred=1)
        c.post_transitions([transition(s, "Upright", action, s2, "Upright")])
"""

from __future__ import annotations

import contextlib
import dataclasses
import datetime
import email.utils
import functools
import http.client
import io
import operator
import threading
import time
import urllib.parse
import uuid
from collections.abc import Iterable, Iterator, Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
import orjson

from service import DEFAULT_HOST, DEFAULT_URL, ENV_PREFIX, WS_FRAME_FACTOR, token_problem
from service.schemas import TransitionAck as Ack  # the API's one ack type, by its short name
from trainer.limits import checked_threshold
from trainer.outbox import WRITE_REFUSED, TokenRefusal, token_refusal
from trainer.transitions import STATE_KEYS
from trainer.transitions import wire_record as transition  # one transition in the API's shape

__all__ = ["Ack", "Mask", "SafetyClient", "ServiceError", "ServiceTimeout", "ServiceUnreachable",
           "StreamClient", "transition"]

_JSON = orjson.OPT_SERIALIZE_NUMPY
KEEPALIVE_IDLE_S = 4.0
"""A connection idle longer than this is opened afresh: uvicorn closes an idle keep-alive
connection after 5 s, and a request written into one it closed fails."""


def _query(threshold: float | None, **fields: Any) -> dict[str, Any]:
    """A mask query document; the threshold only when one is given (else the model's).

    ValueError for a threshold the service would refuse, and for a NaN or infinite state
    value: JSON has neither, and orjson would write null, so a NaN threshold would go out
    as "no threshold" and be answered at the served one."""
    for name in ("state", "states"):
        if name in fields and not _all_finite(fields[name]):
            raise ValueError(f"{name} contains NaN or infinite values, which JSON cannot "
                             "carry: no mask answers for a state not measured")
    return fields if threshold is None else {
        **fields, "threshold": checked_threshold(threshold, "threshold")}


def _all_finite(values: Any) -> bool:
    """False where `values` read as numbers hold a NaN or an infinity; True otherwise (what
    does not read as numbers is the service's to refuse, naming what is wrong)."""
    try:
        arr = np.asarray(values)
    except (TypeError, ValueError, OverflowError):
        return True
    if arr.dtype.kind not in "fc":  # ints, or what is no number (None, text): not NaN
        return True
    return bool(np.isfinite(arr).all())


class ServiceError(Exception):
    """Every failure of a call (one `except ServiceError` catches them all): the service
    answered with an error status, or with an answer that is not its answer (`status` is
    the answer's, `detail` its explanation, `errors` the problem's list of errors where it
    has one: a 422's, each with `loc`, `msg` and `type`; `problem_rows` its
    `refused_rows`, every row of a batch it refused, where it has them; `bearer_error` the
    RFC 6750 code of a token refused, where it says one: "invalid_token" for a 401 of a
    token the service does not know, "insufficient_scope" for a 403 of a token that may
    not do what was asked, the read token on a write), or no answer came (the subclasses,
    with `status` None and the cause chained). `hint`: what this client's caller does about
    it, where the client knows more than the service says (a refused write token's
    `token=`), said after the detail; the cause is the detail's alone."""

    def __init__(self, status: int | None, detail: Any,
                 errors: list[dict[str, Any]] | None = None,
                 problem_rows: list[int] | None = None,
                 bearer_error: str | None = None, hint: str | None = None) -> None:
        said = f"HTTP {status}: {detail}" if status is not None else str(detail)
        super().__init__(said if hint is None else f"{said} ({hint})")
        self.status = status
        self.detail = detail
        self.errors = errors
        self.problem_rows = problem_rows
        self.bearer_error = bearer_error
        self.hint = hint


class ServiceUnreachable(ServiceError, ConnectionError):
    """No answer: the connection could not be made, or broke before the answer was read
    (a service that restarted, a stream it closed). A ConnectionError too."""

    def __init__(self, detail: str) -> None:
        super().__init__(None, detail)


class ServiceTimeout(ServiceError, TimeoutError):
    """No whole answer within the client's timeout (it bounds a whole call, retries
    included); a call that timed out is not sent again. A TimeoutError too."""

    def __init__(self, detail: str) -> None:
        super().__init__(None, detail)


def _checked_retries(retries: int, backoff_s: float) -> tuple[int, float]:
    """(retries, backoff_s) as given, or ValueError naming the one that is not a count >= 0
    or a finite number of seconds >= 0."""
    if isinstance(retries, bool) or not isinstance(retries, int) or retries < 0:
        raise ValueError(f"retries must be a whole number >= 0, got {retries!r}")
    if isinstance(backoff_s, bool) or not isinstance(backoff_s, (int, float)) or \
            not 0 <= backoff_s < float("inf"):
        raise ValueError(f"backoff_s must be a number of seconds >= 0, got {backoff_s!r}")
    return retries, float(backoff_s)


def _encoded(doc: Any) -> bytes:
    """A request document as JSON, or ValueError for what JSON cannot carry (an integer
    beyond 64 bits, an object orjson does not know)."""
    try:
        return orjson.dumps(doc, option=_JSON, default=_as_lists)
    except orjson.JSONEncodeError as e:
        raise ValueError(f"the request cannot be sent as JSON: {e}") from None


def _as_lists(obj: Any) -> Any:
    """What orjson's numpy option leaves to its `default`: an array it does not write
    natively (not C-contiguous, such as a slice `a[:, ::2]` or a transpose, or of a dtype
    such as longdouble, sent in float64 as the service reads it) or a numpy scalar of such
    a dtype, as Python numbers. (A big-endian array orjson refuses itself, saying so.)"""
    if isinstance(obj, np.ndarray | np.generic):
        values = np.asarray(obj)
        return values.astype(np.float64 if values.dtype.kind == "f" else values.dtype).tolist()
    raise TypeError(f"{type(obj).__name__} is not JSON")


def _checked_transitions(transitions: Iterable[Mapping[str, Any]]) -> list[Any]:
    """The batch as a list; ValueError naming the first transition with a NaN or infinite
    state value (JSON has neither: orjson would send null, refused as "not a number")."""
    items = list(transitions)
    for i, t in enumerate(items):
        if isinstance(t, Mapping):
            for key in STATE_KEYS:
                if key in t and not _all_finite(t[key]):
                    raise ValueError(f"transition {i}: {key} contains NaN or infinite "
                                     "values, which JSON cannot carry")
    return items


MAX_TIMEOUT_S = 1e9
"""The longest timeout a client takes (about 31 years): past some 9.2e9 s the waits it
bounds (a lock's, a socket's) overflow the platform's clock and raise instead of waiting."""


def _checked_timeout(timeout: float) -> float:
    """`timeout` (seconds, in (0, MAX_TIMEOUT_S): it bounds a whole call), or ValueError
    naming it."""
    if isinstance(timeout, bool) or not isinstance(timeout, (int, float)) or \
            not 0 < timeout < MAX_TIMEOUT_S:
        raise ValueError(f"timeout must be a number of seconds > 0 and < {MAX_TIMEOUT_S:g} "
                         f"(it bounds a whole call, retries included), got {timeout!r}")
    return float(timeout)


def _retry_pause(backoff_s: float, attempt: int, attempts: int, now: float, deadline: float,
                 at_least: float = 0.0) -> float | None:
    """The pause before trying a call again after its try `attempt` (from 0) got no answer
    (or one that said "not now"): `backoff_s` doubled at each try, or `at_least` where that
    is longer; None where no try is left (that was the last of `attempts`, or the pause
    would end past the call's `deadline`, which bounds it)."""
    pause = max(backoff_s * (2**attempt), at_least)
    return None if attempt + 1 >= attempts or now + pause >= deadline else pause


NOT_NOW = frozenset({429, 503})
"""Answers that say "not now" (too many requests; the service starting or stopping, or its
log unable to commit): a transition batch so answered is sent again under its id, as after
a lost connection (`_not_now_pause`). A mask query is not: its answer would come for a
state gone by, and a controller does better to hear the 503 now and fail closed."""


def _not_now_pause(status: int, retry_after: str | None, backoff_s: float, attempt: int,
                   attempts: int, now: float, deadline: float) -> float | None:
    """The pause before sending a batch again that the service answered `status` (with the
    header Retry-After `retry_after`, where it sent one; None over the stream, whose error
    replies carry no header); None where it is not sent again: the status is not
    `NOT_NOW`, or no try is left within the call's timeout, counting the wait Retry-After
    asks for (`_retry_after_s`)."""
    if status not in NOT_NOW:
        return None
    return _retry_pause(backoff_s, attempt, attempts, now, deadline,
                        _retry_after_s(retry_after))


def _resend_pause(e: ServiceError, backoff_s: float, attempt: int, attempts: int, now: float,
                  deadline: float) -> float | None:
    """The pause before a stream sends again a message that is stored once however often
    it comes (a batch under its id), whose try `attempt` raised `e`; the HTTP clients' two
    rules, by what `e` says: no answer (`ServiceUnreachable`: the stream lost with the
    message unanswered, or one that would not open again) waits as after a connection
    error (`_retry_pause`), a reply in `NOT_NOW` as after such an answer (`_not_now_pause`,
    without a Retry-After: replies carry no header). None for anything else, a timeout
    included (a stalled service would only get more load)."""
    if isinstance(e, ServiceUnreachable):
        return _retry_pause(backoff_s, attempt, attempts, now, deadline)
    if e.status is None:
        return None
    return _not_now_pause(e.status, None, backoff_s, attempt, attempts, now, deadline)


def _retry_after_s(value: str | None) -> float:
    """The seconds a Retry-After header asks to wait: its delay-seconds, or the time until
    its HTTP-date (0 for a date gone by); 0 where it is neither, and the backoff stands.
    Either is bounded alike: a wait that would end past the call's deadline is not waited
    for (`_retry_pause`), the call raises the answer at once."""
    wait = value.strip() if value else ""
    # ASCII digits only (RFC 9110's delay-seconds): str.isdigit() also takes '²', which a
    # Latin-1 header can carry and float() refuses.
    if wait.isascii() and wait.isdigit():
        return float(wait)
    try:
        when = email.utils.parsedate_to_datetime(wait)
    except (TypeError, ValueError, OverflowError):  # no date (or a year datetime cannot hold)
        return 0.0
    if when.tzinfo is None:  # "-0000" or asctime's form: RFC 9110 dates are in GMT
        when = when.replace(tzinfo=datetime.UTC)
    return max(0.0, (when - datetime.datetime.now(datetime.UTC)).total_seconds())


def _unreachable(base_url: str, attempt: int, e: BaseException) -> ServiceUnreachable:
    """What a call raises that got no answer at its last try `attempt` (from 0), from `e`."""
    tries = f" (tried {attempt + 1} times)" if attempt else ""
    return ServiceUnreachable(f"no answer from {base_url}{tries}: {type(e).__name__}: {e}")


def _auth_headers(token: str | None) -> dict[str, str]:
    """The header that carries `token` (none without one, or an empty one), with the
    spaces around it cut, as the service cuts them (a token read from a file with its
    newline: no header could carry that newline). ValueError for one of spaces alone, which
    would reach the service as `Bearer` with no token, a malformed request (400
    invalid_request), where the caller meant to send one, and for one that no service can
    hold (`service.token_problem`), which would fail only at the first call, as a refused
    or unsendable header that named the token or as a service that cannot be reached."""
    if not token:
        return {}
    sent = token.strip()
    if not sent:
        raise ValueError(f"token is blank ({token!r}): pass the service's token, or None "
                         "for none")
    problem = token_problem(sent)
    if problem:
        raise ValueError(f"token: {problem}; pass the service's token as it is set")
    return {"Authorization": f"Bearer {sent}"}


def _says_ready(doc: Any) -> bool:
    """Whether a `/health/ready` answer says ready (its status "ready")."""
    return isinstance(doc, dict) and doc.get("status") == "ready"


def _batch(transitions: Iterable[Mapping[str, Any]], batch_id: str | None
           ) -> tuple[str, list[Any]]:
    """A batch as it is posted: its id (a random one unless given: every batch has one, so
    that one whose answer was lost is sent again under it and stored once) and its
    transitions (`_checked_transitions`)."""
    return batch_id or uuid.uuid4().hex, _checked_transitions(transitions)


@contextlib.contextmanager
def _posting(batch_id: str, items: list[Any], ndjson: bool = False) -> Iterator[None]:
    """The post of a batch (every client's, one rule): whatever it raises names the batch,
    hands its transitions back and says which of them a 422 refused (`_naming_batch`;
    `ndjson`: the batch went one transition per line); a refused write token is said as
    such (`_write_refused`)."""
    try:
        yield
    except ServiceError as e:
        if e.status not in WRITE_REFUSED:
            _naming_batch(e, batch_id, items, ndjson)
            raise
        refused = _write_refused(e)
        _naming_batch(refused, batch_id, items, ndjson)
        raise refused from e
    except BaseException as e:
        _naming_batch(e, batch_id, items, ndjson)
        raise


def _refused_rows(e: BaseException, n: int, ndjson: bool) -> tuple[int, ...] | None:
    """The rows (indexes into the batch of `n` posted) that a 422 refuses for what each row
    holds, where every one of its errors names a row: its `loc` is "body", "transitions",
    the row's index (NDJSON's: "body", "line", the row's line, from 1), then the field.
    The service checks each row on its own (a state out of its domain, a next location
    that is not the monitor's step, a field of the wrong type), so the batch less them
    would be taken. None for any other refusal, or one with an error of the batch itself
    (its size, its id, its JSON): no rows left out make it one the service takes. The
    errors name at most MAX_ERRORS rows; the problem's `refused_rows` (`e.problem_rows`,
    in the same places) names every one, so that one post without them does (from a
    service that does not say them, the batch posted again may be refused naming more;
    a list that names a row beyond the batch is not taken, the errors are)."""
    errors = getattr(e, "errors", None)
    if getattr(e, "status", None) != 422 or not errors:
        return None
    at, first = (["body", "line"], 1) if ndjson else (["body", "transitions"], 0)
    named = set()
    for error in errors:
        loc = error.get("loc")
        if not isinstance(loc, list) or len(loc) < 3 or loc[:2] != at:
            return None
        named.add(loc[2])

    def in_batch(rows: set[Any]) -> bool:
        return all(type(row) is int and first <= row < n + first for row in rows)

    for rows in (named | set(getattr(e, "problem_rows", None) or ()), named):
        if in_batch(rows):
            return tuple(sorted(row - first for row in rows))
    return None


WRITE_HINTS: dict[TokenRefusal, str] = {
    "insufficient_scope": "pass the write token as token=",
    "invalid_token": f"pass the service's write token, {ENV_PREFIX}WRITE_TOKEN, as token=",
    "writes_off": f"once the service has a write token ({ENV_PREFIX}WRITE_TOKEN), pass it "
                  "as token=; a proxy before the service may refuse so too",
}
"""What the caller of a transitions post does about a 401 or 403 (`_write_refused`), by
`trainer.outbox.token_refusal`: the service's detail says why (a missing token, the read
token, writes off), which is not said again; the hint ties it to this client's `token=`,
which the service's words (a bearer token, a write route) do not name."""


def _write_refused(e: ServiceError) -> ServiceError:
    """A 401 or 403 of a transitions post, with what to do about it (`WRITE_HINTS`): the
    service's detail as it is, its cause said once."""
    refusal = token_refusal(e)
    refused = ServiceError(e.status, e.detail, e.errors, bearer_error=e.bearer_error,
                           hint=WRITE_HINTS.get(refusal or "writes_off"))
    refused.tried_before = getattr(e, "tried_before", False)  # type: ignore[attr-defined]
    return refused


def _not_stored(e: BaseException) -> bool:
    """Whether `e` says the service took nothing of the batch: a refusal (4xx), other than a
    408 (a proxy may say it where the request went on), of the call's only try; not a 5xx,
    a timeout, a connection lost or a cancellation, after which the batch may have been
    committed, nor a refusal after such a try (`_decoded_try`)."""
    status = getattr(e, "status", None)
    return isinstance(e, ServiceError) and status is not None and 400 <= status < 500 \
        and status != 408 and not getattr(e, "tried_before", False)


def _decoded_try(status: int, data: bytes, attempt: int) -> Any:
    """`_decoded` of the answer to try `attempt` (from 0) of a call. An error raised after
    an earlier try says so (`e.tried_before`): that try may have been taken though its
    answer was lost, and a refusal speaks for its own try only (`_not_stored`)."""
    try:
        return _decoded(status, data)
    except ServiceError as e:
        e.tried_before = attempt > 0  # type: ignore[attr-defined]
        raise


def _naming_batch(e: BaseException, batch_id: str, items: list[Any], ndjson: bool) -> None:
    """`e` with the batch id it failed under (`e.batch_id`), the batch's transitions
    (`e.transitions`: handed back, a generator the post used up included), the indexes of
    those a 422 refuses for what they hold (`e.refused_rows`, `_refused_rows`: None where
    it names none, or not each), and a note that
    says whether the service took nothing of it (`_not_stored`) or may have: a batch
    committed though its answer was lost is stored once when sent again under that id (a
    new id would store it twice). Also a cancellation or an interrupt (a BaseException):
    the post may have been committed all the same."""
    e.batch_id = batch_id  # type: ignore[attr-defined]
    e.transitions = items  # type: ignore[attr-defined]
    e.refused_rows = _refused_rows(e, len(items), ndjson)  # type: ignore[attr-defined]
    if _not_stored(e):
        rows = e.refused_rows  # type: ignore[attr-defined]
        e.add_note(f"batch_id {batch_id!r}: not stored (refused, HTTP {e.status}: "  # type: ignore[attr-defined]
                   f"{len(items)} transitions in e.transitions)" + (
                       f"; refused for what they hold: rows {_first_rows(rows)} "
                       "(e.refused_rows), "
                       "the others may be posted again under this batch id" if rows else ""))
    else:
        e.add_note(f"batch_id {batch_id!r}: it may have been stored; send it again with "
                   f"batch_id={batch_id!r} (never under a new id; its {len(items)} "
                   "transitions are e.transitions), and it is stored once")


def _first_rows(rows: Sequence[int], shown: int = 20) -> str:
    """Rows as a note says them: the first `shown`, so that it does not grow with the batch."""
    if len(rows) <= shown:
        return str(list(rows))
    return f"{str(list(rows[:shown]))[:-1]}, ...] ({len(rows)} in all)"


@dataclass(frozen=True)
class Mask:
    """The answer to one mask query (see MaskResult in the API docs)."""

    mask: list[int]
    safety: list[float]
    all_blocked: bool
    fallback: int
    state_value: float
    threshold: float
    model_version: int
    out_of_domain: bool
    """The model cannot vouch for the state (beyond what it learned from, a location the
    monitor calls unsafe, ...): every action is blocked and `reason` says why."""
    reason: str | None
    """Why the state is out of domain; None inside it."""
    vouched: bool | None = None
    """Whether something vouches for this answer's mask: False where nothing vouches for
    the model that answered (every action is served blocked, and the fallback is a
    guess), where the query's own threshold is below the served one, or where a higher
    one leaves a state with no action the served one allows some at; None from a
    service that does not say."""

    @property
    def allowed(self) -> list[int]:
        return [a for a, ok in enumerate(self.mask) if ok]

    def choose(self, preferred: int) -> int:
        """`preferred` if allowed, else the safest allowed action, else the fallback (the
        network's least unsafe action: from a model that is not `vouched`, a guess).
        ValueError for an index that is no action."""
        try:
            index = -1 if isinstance(preferred, bool) else operator.index(preferred)
        except TypeError:
            index = -1
        if not 0 <= index < len(self.mask):
            raise ValueError(f"preferred must be an action index in [0, {len(self.mask)}), "
                             f"got {preferred!r}")
        if self.mask[index]:
            return index
        allowed = self.allowed
        if not allowed:
            return self.fallback
        return max(allowed, key=lambda a: self.safety[a])


MASK_FIELDS = tuple(k for k, f in Mask.__dataclass_fields__.items()
                    if f.default is dataclasses.MISSING)
"""What every mask answer holds (`vouched` only from services that say it)."""
COLUMN_KINDS = {"mask": "iub", "safety": "iuf", "all_blocked": "b", "fallback": "iu",
                "state_value": "iuf", "out_of_domain": "b"}
"""The columns of a masks answer, one row per state, and the numpy kinds their values may
have (JSON integers, numbers, booleans)."""
MASKS_COLUMNS = tuple(COLUMN_KINDS)
PER_ACTION = ("mask", "safety")
"""The columns with a row of one value per action (the others: one value per state)."""


def _answer(doc: Any, fields: Sequence[str], what: str) -> Mapping[str, Any]:
    """`doc` if it is an object with every one of `fields`; ServiceError otherwise (a proxy
    or another service answering 2xx: nothing is read as an answer that is not one)."""
    missing = [k for k in fields if k not in doc] if isinstance(doc, Mapping) else fields
    if missing:
        raise ServiceError(200, f"the answer is not {what}: it lacks {', '.join(missing)}")
    return doc


def _mask(doc: Any) -> Mask:
    doc = _answer(doc, MASK_FIELDS, "a mask answer")
    _consistent({key: _column([doc[key]], key, "a mask answer") for key in MASKS_COLUMNS}, 1,
                "a mask answer")
    return Mask(**{k: doc[k] for k in Mask.__dataclass_fields__ if k in doc})


def _masks(doc: Any, n: int) -> dict[str, Any]:
    """A masks answer for `n` states with its columns as numpy arrays (one row per state)."""
    doc = dict(_answer(doc, (*MASKS_COLUMNS, "count"), "a masks answer"))
    if doc["count"] != n:
        raise ServiceError(200, f"the answer is not a masks answer for the {n} states asked: "
                                f"its count is {doc['count']!r}")
    for key in MASKS_COLUMNS:
        doc[key] = _column(doc[key], key, "a masks answer")
    _consistent(doc, n, "a masks answer")
    return doc


def _column(values: Any, key: str, what: str) -> np.ndarray:
    try:
        return np.asarray(values)
    except ValueError:  # ragged rows
        raise ServiceError(200, f"the answer is not {what}: {key} holds rows of unequal "
                                "length") from None


def _consistent(columns: Mapping[str, np.ndarray], n: int, what: str) -> None:
    """ServiceError unless the columns are `n` rows of one mask answer that agrees with
    itself: masks of 0 and 1 as wide as the safety values, all_blocked exactly where no
    action is allowed, nothing allowed out of domain, a fallback that is an action. A proxy
    or a broken service answering 2xx with anything else (a row short, an action too many,
    "all_blocked": false over a mask of zeros, which a masked policy would read as "take
    any") is no answer."""
    def refuse(why: str) -> None:
        raise ServiceError(200, f"the answer is not {what}: {why}")

    for key, kinds in COLUMN_KINDS.items():
        col, rows = columns[key], key in PER_ACTION
        if col.dtype.kind not in kinds or col.ndim != (2 if rows else 1) or len(col) != n:
            refuse(f"{key} holds no {'row' if rows else 'value'} of the right type per state")
    mask, width = columns["mask"], columns["mask"].shape[1]
    if columns["safety"].shape[1] != width or width == 0:
        refuse(f"mask has {width} actions per state, safety {columns['safety'].shape[1]}")
    if not np.isin(mask, (0, 1)).all():
        refuse("mask holds values other than 0 and 1")
    allowed = mask.astype(bool)
    if (columns["all_blocked"] != ~allowed.any(axis=1)).any():
        refuse("all_blocked disagrees with the mask")
    if (allowed.any(axis=1) & columns["out_of_domain"]).any():
        refuse("a state out of domain has an action allowed")
    fallback = columns["fallback"]
    if ((fallback < 0) | (fallback >= width)).any():
        refuse(f"a fallback is no action (of {width})")


def _decoded(status: int, data: bytes) -> Any:
    """An answer's JSON; ServiceError for any other status than 2xx (with the problem's
    detail, or the body's text where it is not JSON: a proxy's page, uvicorn's own 500)
    and for a 2xx whose body is not JSON (nothing is read as an answer that is not one)."""
    try:
        doc = orjson.loads(data) if data else None
    except orjson.JSONDecodeError:
        text = data[:300].decode(errors="replace")
        raise ServiceError(status, text if status >= 300 else
                           f"the answer is not JSON: {text!r}") from None
    if doc is None:
        raise ServiceError(status, "the answer is empty")
    if not 200 <= status < 300:
        raise ServiceError(status, doc.get("detail", doc) if isinstance(doc, dict) else doc,
                           _errors(doc), _problem_rows(doc), _bearer_error(doc))
    return doc


def _bearer_error(doc: Any) -> str | None:
    """A problem document's `bearer_error` (RFC 6750's code of a token refused), or None
    where it has none that is a string."""
    code = doc.get("bearer_error") if isinstance(doc, dict) else None
    return code if isinstance(code, str) else None


def _problem_rows(doc: Any) -> list[int] | None:
    """A problem document's `refused_rows` (every row of a batch it refuses), or None where
    it has none, or none that is a list of integers."""
    rows = doc.get("refused_rows") if isinstance(doc, dict) else None
    return rows if isinstance(rows, list) and all(type(r) is int for r in rows) else None


def _errors(doc: Any) -> list[dict[str, Any]] | None:
    """A problem document's list of errors (a 422's), or None where it has none."""
    errors = doc.get("errors") if isinstance(doc, dict) else None
    return errors if isinstance(errors, list) and all(isinstance(e, dict) for e in errors) \
        else None


def _ack(doc: Any) -> Ack:
    doc = _answer(doc, [k for k, f in Ack.model_fields.items() if f.is_required()],
                  "an acknowledgement")
    return Ack.model_validate({k: doc[k] for k in Ack.model_fields if k in doc})


READ_CHUNK = 1 << 16
"""Bytes read from an answer's body at a time."""


class _DeadlineReader(io.RawIOBase):
    """A connection's socket read against the call's deadline: each read may wait only what
    is left of the call, and none starts past it. An answer's status line, headers and body
    all come through it, so a service that trickles any of them out cannot hold a call past
    its timeout (a socket timeout alone bounds each read, not their sum)."""

    def __init__(self, sock: Any, socket_file: Any, deadline: float, timeout: float) -> None:
        super().__init__()
        self._sock, self._deadline, self._timeout = sock, deadline, timeout
        # Holds the socket open while the answer is read (http.client closes a connection
        # whose answer says it will close at once, and the socket lives on while a file of
        # it is open), and is closed with this reader.
        self._socket_file = socket_file

    def readable(self) -> bool:
        return True

    def close(self) -> None:
        if not self.closed:
            self._socket_file.close()
        super().close()

    def readinto(self, buffer: Any) -> int:
        left = self._deadline - time.monotonic()
        if left <= 0:
            raise ServiceTimeout(f"no whole answer within the client's timeout of "
                                 f"{self._timeout:g} s")
        self._sock.settimeout(left)
        return int(self._sock.recv_into(buffer))


class _DeadlineResponse(http.client.HTTPResponse):
    """An HTTPResponse whose reads go through `_DeadlineReader` (`_exchange` sets the
    deadline on the connection's `response_class` for each call)."""

    def __init__(self, sock: Any, *args: Any, deadline: float, timeout: float,
                 **kwargs: Any) -> None:
        super().__init__(sock, *args, **kwargs)
        self.fp = io.BufferedReader(_DeadlineReader(sock, self.fp, deadline, timeout))


def _early_answer(conn: http.client.HTTPConnection) -> http.client.HTTPResponse | None:
    """The answer a service sent on `conn` before a request's write failed, if one is
    there to read; None where the connection never came up or holds no answer."""
    if conn.sock is None:
        return None
    try:
        return conn.getresponse()
    except (OSError, http.client.HTTPException):
        return None


@contextlib.contextmanager
def _turn(lock: threading.Lock, deadline: float, timeout: float, where: str
          ) -> Iterator[None]:
    """A client's one connection, to one call at a time: a call from another thread waits
    for its turn, within its own timeout (which bounds the whole call). Calls that shared
    it at once broke each other: one's request went out while the other's answer was
    still to be read, and the connection was closed under both."""
    if not lock.acquire(timeout=max(0.0, deadline - time.monotonic())):
        raise ServiceTimeout(f"no answer from {where} within the client's timeout of "
                             f"{timeout:g} s (the call waited for another thread's: the "
                             "client takes one call at a time; one client per thread "
                             "calls in parallel)")
    try:
        yield
    finally:
        lock.release()


class SafetyClient:
    """Synchronous client on one keep-alive connection. Safe to share between threads:
    their calls take turns on the connection (for calls in parallel, one client each)."""

    def __init__(self, base_url: str = DEFAULT_URL, token: str | None = None,
                 timeout: float = 10.0, retries: int = 3, backoff_s: float = 0.2) -> None:
        url = urllib.parse.urlsplit(base_url)
        if url.scheme not in ("http", "https"):
            raise ValueError(f"base_url must be http(s)://host:port, got {base_url!r}")
        self.base_url = base_url.rstrip("/")
        self._https = url.scheme == "https"
        self._host = url.hostname or DEFAULT_HOST
        self._port = url.port or (443 if self._https else 80)
        self._prefix = url.path.rstrip("/")
        _auth_headers(token)  # a blank token is refused here, not at the first call
        self.token = token
        self.timeout = _checked_timeout(timeout)
        self.retries, self.backoff_s = _checked_retries(retries, backoff_s)
        self._conn: http.client.HTTPConnection | None = None
        self._used = 0.0
        self._lock = threading.Lock()

    def __enter__(self) -> SafetyClient:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def close(self) -> None:
        # Taken before it is closed: a close from another thread at the same time (or a
        # call's own stale-connection close) finds None, never a connection half gone.
        conn, self._conn = self._conn, None
        if conn is not None:
            conn.close()

    def _connection(self) -> http.client.HTTPConnection:
        if self._conn is not None and time.monotonic() - self._used > KEEPALIVE_IDLE_S:
            self.close()  # the service may have closed it: a fresh one, not a failed write
        if self._conn is None:
            cls = http.client.HTTPSConnection if self._https else http.client.HTTPConnection
            self._conn = cls(self._host, self._port, timeout=self.timeout)
        return self._conn

    def request(self, method: str, path: str, body: bytes | None = None,
                content_type: str = "application/json", retry: bool = True,
                retry_not_now: bool = False) -> Any:
        """One call; returns the decoded JSON, raises ServiceError for an error status,
        ServiceUnreachable where no answer came and ServiceTimeout past `timeout`.

        Connection errors are retried (`retries`, unless `retry` is False) within
        `timeout`, which bounds the whole call; a timeout is not retried. With
        `retry_not_now` an answer in `NOT_NOW` is retried too (`_not_now_pause`)."""
        headers = {"Accept": "application/json", **_auth_headers(self.token)}
        if body is not None:
            headers["Content-Type"] = content_type
        deadline = time.monotonic() + self.timeout
        with _turn(self._lock, deadline, self.timeout, self.base_url):
            return self._request(method, path, body, headers, deadline, retry,
                                 retry and retry_not_now)

    def _request(self, method: str, path: str, body: bytes | None, headers: dict[str, str],
                 deadline: float, retry: bool, retry_not_now: bool) -> Any:
        """`request` on its turn of the connection."""
        attempts = 1 + (self.retries if retry else 0)
        for attempt in range(attempts):
            try:
                status, data, retry_after = self._exchange(method, path, body, headers,
                                                           deadline)
            except ServiceTimeout:
                self.close()
                raise
            except TimeoutError as e:  # a connect or a write that did not finish in time
                self.close()
                raise ServiceTimeout(f"no answer from {self.base_url} within the client's "
                                     f"timeout of {self.timeout:g} s ({e or 'timed out'})"
                                     ) from e
            except (OSError, http.client.HTTPException) as e:
                self.close()
                pause = _retry_pause(self.backoff_s, attempt, attempts, time.monotonic(),
                                     deadline)
                if pause is None:
                    raise _unreachable(self.base_url, attempt, e) from e
                time.sleep(pause)
                continue
            pause = _not_now_pause(status, retry_after, self.backoff_s, attempt, attempts,
                                   time.monotonic(), deadline) if retry_not_now else None
            if pause is not None:
                time.sleep(pause)
                continue
            return _decoded_try(status, data, attempt)
        raise AssertionError("unreachable")  # pragma: no cover

    @staticmethod
    def _read(resp: http.client.HTTPResponse) -> bytes:
        """The answer's body, in chunks (each read against the call's deadline:
        `_DeadlineReader`)."""
        chunks = []
        while True:
            chunk = resp.read1(READ_CHUNK)
            if not chunk:
                if resp.length:  # the service hung up before its Content-Length was sent
                    raise http.client.IncompleteRead(b"".join(chunks), resp.length)
                resp.close()  # read in full: the connection may take the next request
                return b"".join(chunks)
            chunks.append(chunk)

    def _exchange(self, method: str, path: str, body: bytes | None, headers: dict[str, str],
                  deadline: float) -> tuple[int, bytes, str | None]:
        """Send one request and read its answer, within `deadline` (time.monotonic): its
        status, body and Retry-After header."""
        left = deadline - time.monotonic()
        if left <= 0:
            raise ServiceTimeout(f"no answer within the client's timeout of "
                                 f"{self.timeout:g} s")
        conn = self._connection()
        conn.timeout = left
        conn.response_class = functools.partial(  # type: ignore[assignment]
            _DeadlineResponse, deadline=deadline, timeout=self.timeout)
        if conn.sock is not None:
            conn.sock.settimeout(left)
        try:
            conn.request(method, self._prefix + path, body=body, headers=headers)
        except TimeoutError:
            raise
        except OSError:
            # The service may answer before it has read the whole body and close (a 413
            # for a body over its limit): its answer is there to read all the same.
            early = _early_answer(conn)
            if early is None:
                raise
            resp = early
        else:
            resp = conn.getresponse()
        data = self._read(resp)
        self._used = time.monotonic()
        if resp.will_close:
            self.close()
        return resp.status, data, resp.getheader("Retry-After")

    def _post(self, path: str, doc: Any, retry: bool = True, retry_not_now: bool = False
              ) -> Any:
        return self.request("POST", path, _encoded(doc), retry=retry,
                            retry_not_now=retry_not_now)

    # -- queries
    def mask(self, state: Sequence[float], location: str, threshold: float | None = None
             ) -> Mask:
        return _mask(self._post("/v1/mask", _query(threshold, state=state,
                                                   location=location)))

    def masks(self, states: Any, location: str | Sequence[str],
              threshold: float | None = None) -> dict[str, Any]:
        """Column-wise answer; mask/safety/... as numpy arrays."""
        return _masks(self._post("/v1/masks", _query(threshold, states=states,
                                                     location=location)), len(states))

    # -- transitions
    def post_transitions(self, transitions: Iterable[Mapping[str, Any]],
                         batch_id: str | None = None, ndjson: bool = False) -> Ack:
        """Commit a batch; retried under the same batch id on connection errors and on a
        "not now" (`NOT_NOW`). Whatever it raises carries that id (`e.batch_id`) and the
        transitions (`e.transitions`), and a note says whether they may have been stored
        (then send them again under that id) or not (`_posting`)."""
        batch_id, items = _batch(transitions, batch_id)
        with _posting(batch_id, items, ndjson):
            if ndjson:
                body = b"".join(_encoded(t) + b"\n" for t in items)
                path = "/v1/transitions?" + urllib.parse.urlencode({"batch_id": batch_id})
                return _ack(self.request("POST", path, body, "application/x-ndjson",
                                         retry_not_now=True))
            return _ack(self._post("/v1/transitions", {"batch_id": batch_id,
                                                       "transitions": items},
                                   retry_not_now=True))

    # -- model, learner, operations
    def model(self) -> dict[str, Any]:
        return self.request("GET", "/v1/model")

    def learner(self) -> dict[str, Any]:
        return self.request("GET", "/v1/learner")

    def control_learner(self, enabled: bool | None = None,
                        updates_per_transition: float | None = None,
                        publish_every: int | None = None) -> dict[str, Any]:
        doc = {k: v for k, v in {"enabled": enabled,
                                 "updates_per_transition": updates_per_transition,
                                 "publish_every": publish_every}.items() if v is not None}
        return self._post("/v1/learner", doc)

    def write_checkpoint(self, name: str | None = None, overwrite: bool = False
                         ) -> dict[str, Any]:
        return self._post("/v1/checkpoints", {"name": name, "overwrite": overwrite},
                          retry=False)

    def reload(self, name: str | None = None) -> dict[str, Any]:
        """Load a checkpoint by name (data dir's checkpoints/, or 'bundled:default')."""
        return self._post("/v1/model/reload", {"name": name}, retry=False)

    def forget(self, first_seq: int, last_seq: int, reason: str) -> dict[str, Any]:
        """Forget logged transitions first_seq..last_seq (an ack's `seqs`): quarantined for
        every model, and the learner relearns from its base without them."""
        return self._post("/v1/transitions/forget", {"first_seq": first_seq,
                                                     "last_seq": last_seq, "reason": reason},
                          retry=False)

    def ready(self) -> bool:
        """Whether the service says it is ready (`/health/ready`: 200 and status "ready")."""
        try:
            doc = self.request("GET", "/health/ready", retry=False)
        except (OSError, http.client.HTTPException, ServiceError):
            return False
        return _says_ready(doc)

    def stream(self) -> StreamClient:
        """A WebSocket session on /v1/stream with the same token."""
        scheme = "wss" if self._https else "ws"
        host = f"[{self._host}]" if ":" in self._host else self._host  # an IPv6 address
        return StreamClient(f"{scheme}://{host}:{self._port}{self._prefix}/v1/stream",
                            self.token, self.timeout, self.retries, self.backoff_s)


CLOSE_TIMEOUT_S = 1.0
"""The longest a stream's closing handshake waits for the service (or the call's timeout)."""


_MESSAGE_TOO_BIG = 1009
"""The WebSocket close code (RFC 6455) of a peer that refuses a message for its size."""


def _closed_for_size(e: Any) -> bool:
    """Whether the service closed the stream (websockets' ConnectionClosed `e`) because the
    message just sent was over its frame limit: uvicorn closes with 1009 before the app
    reads any of it, so nothing of it was taken (a 413, not an outage to send it again
    through). The service's close must come first: where this client closed with 1009 on
    a reply too large for it, the service only echoes the code."""
    rcvd = getattr(e, "rcvd", None)
    return (rcvd is not None and rcvd.code == _MESSAGE_TOO_BIG
            and getattr(e, "rcvd_then_sent", None) is not False)


def _stream_refused(url: str, status: int, body: bytes | None) -> ServiceError:
    """What a refused stream handshake raises: the status, and the problem's detail where
    the answer has one (the service answers a handshake as it answers an HTTP route: a
    401 for a read token, a 503 while it stops), so that a "not now" is told from a token
    refused. A bare 401 or 403 (a proxy's, an older service's) gets the likeliest cause."""
    if body:
        try:
            _decoded(status, bytes(body))
        except ServiceError as said:
            return ServiceError(status, f"the stream at {url} was refused: {said.detail}",
                                said.errors, bearer_error=said.bearer_error)
    guess = " (a read token may be needed: pass token=)" if status in (401, 403) else ""
    return ServiceError(status, f"the stream at {url} was refused{guess}")


class StreamClient:
    """Request/response over WS /v1/stream (synchronous; threads that share it take turns).

    A call that times out, or finds the stream closed (the service restarted, a message
    over its frame limit), raises, and the next call opens the stream afresh: a reply of
    the old connection cannot be taken for one of the new (it went with it). A batch is
    sent again under its id, as the HTTP clients send it (`retries`, `backoff_s`, within
    the call's timeout: `_resend_pause`): where the stream was lost with it unanswered (a
    restart, a network cut; over a stream opened afresh, and stored once, its id says the
    service took it already) and where the service answers "not now" (`NOT_NOW`: a 503 of
    a log that could not commit). A message the service closed the stream on for its size
    (1009: over `WS_FRAME_FACTOR` times its MAX_BODY_BYTES, `_closed_for_size`) raises the
    413 it is, as HTTP's body limit does, so that a sink splits the batch instead of
    sending it again. A mask query is sent again only where it never left (the stream
    found closed at its send): after that its answer would come late, for a state gone by,
    and a controller does better to hear the failure now and fail closed."""

    def __init__(self, url: str, token: str | None = None, timeout: float = 10.0,
                 retries: int = 3, backoff_s: float = 0.2) -> None:
        from websockets.exceptions import ConnectionClosed

        self.url, self.timeout = url, _checked_timeout(timeout)
        self.retries, self.backoff_s = _checked_retries(retries, backoff_s)
        self._headers = _auth_headers(token) or None
        self._closed = ConnectionClosed
        self._next_id = 0
        self._broken: str | None = None
        """Why the connection can take no more calls (None: it can)."""
        self._connection: Any = None
        self._shut = False
        """`close()` was called: no call opens the stream again."""
        self._lock = threading.Lock()
        self._open()

    def _open(self, timeout: float | None = None) -> None:
        """Open the stream within `timeout` (None: the client's)."""
        from websockets.exceptions import InvalidHandshake, InvalidStatus
        from websockets.sync.client import connect

        url, timeout = self.url, self.timeout if timeout is None else timeout
        self._refuse_if_shut()  # a call that waited for its turn while close() ran
        try:
            # Entered by hand: newer websockets releases want connect() as a context manager.
            # A closing handshake waits at most CLOSE_TIMEOUT_S (a hung peer would hold the
            # next call for websockets' default 10 s while the stream is opened afresh).
            # No cap of its own on a reply's size (websockets' default is 1 MiB): the service
            # bounds its answers (MAX_BATCH states), as the HTTP client trusts it to; a masks
            # answer within that bound (many actions, out of domain with its reasons) can be
            # larger, and closed the stream (1009) at every ask that HTTP answered.
            connection = connect(url, additional_headers=self._headers, open_timeout=timeout,
                                 close_timeout=min(timeout, CLOSE_TIMEOUT_S), max_size=None)
            self._ws = connection.__enter__()
        except InvalidStatus as e:
            raise _stream_refused(url, e.response.status_code, e.response.body) from e
        except TimeoutError as e:
            raise ServiceTimeout(f"the stream at {url} did not open within {timeout:g} s"
                                 ) from e
        except (OSError, InvalidHandshake) as e:
            raise ServiceUnreachable(f"the stream at {url} did not open: "
                                     f"{type(e).__name__}: {e}") from e
        self._connection, self._broken = connection, None
        if self._shut:  # close() ran while it opened: it found nothing to close
            self._drop()
            self._refuse_if_shut()

    def _refuse_if_shut(self) -> None:
        if self._shut:
            raise RuntimeError(f"the stream to {self.url} was closed (close())")

    def __enter__(self) -> StreamClient:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def close(self) -> None:
        """Close the stream for good: a call after it raises (a broken stream is opened
        afresh by the next call, a closed one is not)."""
        self._shut = True
        self._drop()

    def _drop(self) -> None:
        if self._connection is not None:
            connection, self._connection = self._connection, None
            with contextlib.suppress(self._closed, OSError):  # already gone: nothing to do
                connection.__exit__(None, None, None)

    def call(self, kind: str, doc: Mapping[str, Any], resend: bool = False
             ) -> dict[str, Any]:
        """Send one message and wait for the reply with its id (ServiceUnreachable where
        the stream is closed, ServiceTimeout past `timeout`, for the whole call: opening the
        stream again, sending and the reply; the next call opens it again). With `resend`
        the message is sent again, within the timeout, where the stream was lost before
        its reply or the reply is in `NOT_NOW` (`_resend_pause`, the HTTP clients' rules):
        only for one that is stored once however often it comes (a batch under its id).
        An error raised after such a try says so (`e.tried_before`, as `_decoded_try`):
        that try may have been taken."""
        if "id" in doc or "type" in doc:
            raise ValueError("a message's id and type are the stream client's own")
        self._refuse_if_shut()
        deadline = time.monotonic() + self.timeout
        attempts = 1 + (self.retries if resend else 0)
        for attempt in range(attempts):
            try:
                # A turn per try: the pause between them leaves the stream to other threads.
                with _turn(self._lock, deadline, self.timeout, f"the stream at {self.url}"):
                    return self._call(kind, doc, deadline)
            except ServiceError as e:
                pause = _resend_pause(e, self.backoff_s, attempt, attempts, time.monotonic(),
                                      deadline) if resend else None
                if pause is None:
                    e.tried_before = attempt > 0  # type: ignore[attr-defined]
                    raise
            time.sleep(pause)
        raise AssertionError("unreachable")  # pragma: no cover

    def _call(self, kind: str, doc: Mapping[str, Any], deadline: float) -> dict[str, Any]:
        """`call` on its turn of the stream."""

        def left() -> float:
            remaining = deadline - time.monotonic()
            if remaining <= 0:
                raise TimeoutError
            return remaining

        message = ""
        try:
            if self._broken is not None or self._connection is None:
                self._drop()
                self._open(left())  # raises where the service is still not there
            self._next_id += 1
            mid = self._next_id
            message = _encoded({"type": kind, "id": mid, **doc}).decode()
            try:
                self._ws.send(message)
            except self._closed as e:  # gone before this message left (a restart while idle):
                if _closed_for_size(e):  # not gone: closed on this message, the 413 below
                    raise
                self._drop()  # sent nowhere, so it goes once on a fresh stream
                self._open(left())
                self._ws.send(message)
            while True:
                reply = self._reply(self._ws.recv(timeout=left()), mid)
                # One call at a time, and a call that timed out breaks its connection: a
                # reply with another id answers nothing asked here (a peer's own), and is
                # not kept (a peer sending only such replies would fill memory).
                if reply.get("id") == mid:
                    break
        except ServiceError:  # the stream would not open again (a ServiceTimeout too)
            raise
        except TimeoutError as e:
            self._broken = "timed out"  # its reply may still come: not on this connection
            raise ServiceTimeout(f"no reply on the stream at {self.url} within "
                                 f"{self.timeout:g} s") from e
        except self._closed as e:
            self._broken = "closed"
            if _closed_for_size(e):
                raise ServiceError(413, f"the service closed the stream at {self.url} on a "
                                        f"message of {len(message.encode())} bytes, over its "
                                        f"frame limit ({e.rcvd.reason}; {WS_FRAME_FACTOR} "
                                        "times the setting SAFETY_ESTIMATOR_MAX_BODY_BYTES): "
                                        "nothing of it was read; send less at a time") from e
            raise ServiceUnreachable(f"the stream at {self.url} is closed: {e}") from e
        if reply.get("type") == "error":
            raise ServiceError(int(reply["status"]), reply.get("detail", reply), _errors(reply),
                               _problem_rows(reply), _bearer_error(reply))
        return reply

    @staticmethod
    def _reply(raw: str | bytes, mid: int) -> dict[str, Any]:
        try:
            reply = orjson.loads(raw)
        except orjson.JSONDecodeError:
            reply = None
        if not isinstance(reply, dict):
            raise ServiceError(200, f"the stream's reply is not a JSON object: {raw[:200]!r}")
        if reply.get("id") is None and reply.get("type") == "error":
            # The server could not read this message's id (too large, not JSON); with
            # one call in flight the error can only be this call's.
            reply["id"] = mid
        return reply

    def mask(self, state: Sequence[float], location: str, threshold: float | None = None
             ) -> Mask:
        return _mask(self.call("mask", _query(threshold, state=state, location=location)))

    def masks(self, states: Any, location: str | Sequence[str],
              threshold: float | None = None) -> dict[str, Any]:
        """Column-wise answer; mask/safety/... as numpy arrays (as `SafetyClient.masks`)."""
        return _masks(self.call("masks", _query(threshold, states=states,
                                                location=location)), len(states))

    def post_transitions(self, transitions: Iterable[Mapping[str, Any]],
                         batch_id: str | None = None) -> Ack:
        """Commit a batch; sent again under its batch id where the stream was lost before
        its ack (over a stream opened afresh) and on a "not now" (`NOT_NOW`), as
        `SafetyClient.post_transitions` sends it again (`_resend_pause`). Whatever it
        raises carries its batch id and its transitions, as there (`_posting`)."""
        batch_id, items = _batch(transitions, batch_id)
        with _posting(batch_id, items):
            return _ack(self.call("transitions", {"batch_id": batch_id, "transitions": items},
                                  resend=True))
