"""Transitions on their way to the service, for a control loop that must never wait for it.

`Outbox` is the one rule by which a client that queues transitions (`SafetyMask`,
`SafetyMaskVector`, examples/controller_loop.py) cuts them into batches and posts them:

* every batch gets an id when it is cut, and keeps it however often it is posted again:
  the service acknowledges a batch id once, so a retry after a lost answer stores it once;
* batches are posted oldest first; a failure that posting again may mend (no connection,
  a 5xx, a 503 while the service starts, a refused write token: 401, 403, or a 400 of
  a malformed Authorization header, `token_refused`) keeps that batch first and those after it,
  to be posted again at the next try;
* a batch refused for its size alone (`too_large`) is split in two under new ids (nothing
  of it was stored), and later batches are cut no larger;
* a batch refused for some of its rows (a 422 naming them, `still_postable`) loses those
  alone, and the rest goes again under the batch's id;
* a batch refused whole for what it holds (`REFUSED`) is dropped: it would be refused
  again;
* at most `MAX_UNSENT` batches wait; beyond them the oldest is dropped, so an outage
  costs memory up to a bound, not without one. `dropped` counts what was given up.

It posts through a *sink*, anything with ``post_transitions(transitions, batch_id=...)``
(`service.client.SafetyClient`, `service.aclient.AsyncSafetyClient` is not one: its call is
a coroutine).
"""

from __future__ import annotations

import logging
import uuid
from collections import deque
from collections.abc import Callable, Sequence
from typing import Any, Literal, Protocol, get_args

log = logging.getLogger(__name__)

REFUSED = frozenset({400, 409, 413, 415, 422})
"""Statuses after which posting the same batch again cannot help: the service refused what
it holds. Any other failure (a connection, a 5xx, a 503 while the service starts) is
retried, and so is a refused write token (401, 403: the client's, not the batch's fault):
its batches are kept, bounded as in an outage, until the token is put right, and `flush`
raises the refusal, so that a wrong token cannot lose every transition in silence."""
WRITE_REFUSED = frozenset({401, 403})
"""Statuses of a write the sink's token may not make (`service.client` names each to its
caller): no token or one the service does not know (401), one that may read but not write
or a service that takes no writes (403). Sending the batch again cannot help until the
token (or the service's setting) is put right, so its batches are kept, not dropped."""


def batch_refused(e: BaseException) -> bool:
    """Whether `e` refuses the batch for what it holds (a status in `REFUSED`): posting it
    again cannot help. Not an auth refusal, which names its RFC 6750 code (`bearer_error`
    of `service.client.ServiceError`), even as a 400 (`invalid_request`: a malformed
    Authorization header, two of them where a proxy adds its own beside the client's, or
    `Bearer` with no token): the request's token is at fault, not the batch, which is kept
    as for a refused token."""
    return getattr(e, "status", None) in REFUSED and getattr(e, "bearer_error", None) is None


def token_refused(e: BaseException) -> bool:
    """Whether `e` refuses the sink's token (`WRITE_REFUSED`, or any refusal that names an
    RFC 6750 code): the same token is refused at every try."""
    return (getattr(e, "status", None) in WRITE_REFUSED
            or getattr(e, "bearer_error", None) is not None)


TokenRefusal = Literal["insufficient_scope", "invalid_token", "invalid_request", "writes_off"]
"""Why a write's token was refused (`token_refusal`), each mended another way."""


def token_refusal(e: BaseException) -> TokenRefusal | None:
    """Why `e` refuses the sink's token, None where it does not (`token_refused`): the read
    token, which may not write (403 `insufficient_scope`: pass the write token); none, or
    none of the service's (a 401, with or without `invalid_token`: pass the right one); a
    malformed Authorization header (400 `invalid_request`: two of them, a proxy's beside
    the client's, or `Bearer` with no token, which the clients do not send); a 403
    without a code, a service that takes no writes (one started without a write token) or
    a proxy's refusal, which no token of the client mends. Every client that says what to
    do about a refused token says it by this."""
    if not token_refused(e):
        return None
    code = getattr(e, "bearer_error", None)
    if code in _CODES:
        return code  # type: ignore[no-any-return]
    return "invalid_token" if getattr(e, "status", None) == 401 else "writes_off"


_CODES = frozenset(get_args(TokenRefusal)) - {"writes_off"}
"""The RFC 6750 codes a refusal names, each a `TokenRefusal` of its own (the service's
`service.schemas.BearerError`, which trainer/ does not import)."""


MAX_UNSENT = 64
"""Batches kept to post again while the service cannot be reached; beyond them the oldest
is dropped (and counted), so an outage costs memory up to a bound, not without one."""

Batch = list[dict[str, Any]]
"""Transitions as the service's JSON takes them (`trainer.transitions.wire_record`)."""


class TransitionSink(Protocol):
    """Where transitions go (e.g. `service.client.SafetyClient`).

    An exception with a `status` in `REFUSED` (`service.client.ServiceError`: the service
    refused the batch's content; not an auth refusal, `batch_refused`) drops the batch;
    where it names the rows refused (`refused_rows`, indexes into the batch), those rows
    alone. Any other exception keeps the batch, to be posted again under its id.
    """

    def post_transitions(self, transitions: Sequence[dict[str, Any]],
                         batch_id: str | None = None) -> Any:
        ...


def checked_batch_size(batch_size: object) -> int:
    """`batch_size` where it is an integer >= 1; ValueError naming it otherwise."""
    if isinstance(batch_size, bool) or not isinstance(batch_size, int) or batch_size < 1:
        raise ValueError(f"batch_size must be an integer >= 1, got {batch_size!r}")
    return batch_size


def random_batch_id() -> str:
    return f"safetymask-{uuid.uuid4().hex}"


def too_large(e: BaseException) -> bool:
    """Whether the service refused a request for its size alone: a 413 (its body over the
    limit), or a 422 whose errors (`service.client.ServiceError.errors`) are all of the
    request itself being too long (`too_long` at the body or its list of transitions or
    states: the service's MAX_TRANSITIONS_PER_BATCH or MAX_BATCH), not of an item in it."""
    status, errors = getattr(e, "status", None), getattr(e, "errors", None)
    if status == 413:
        return True
    if status != 422 or not isinstance(errors, list) or not errors:
        return False
    return all(isinstance(d, dict) and d.get("type") == "too_long"
               and len(d.get("loc") or ()) <= 2 for d in errors)


def still_postable(e: BaseException, batch: Batch) -> Batch | None:
    """The transitions of `batch` to post again, under its id, after its post raised `e`:
    all of them unless the service refused the batch (`REFUSED`); of a 422 that refuses
    some rows for what they hold (`e.refused_rows`, which `service.client` sets, indexes
    into `batch`), the others; None where nothing of it is worth posting again (refused
    whole, or every row refused)."""
    if not batch_refused(e):
        return batch
    rows = getattr(e, "refused_rows", None)
    if not rows:
        return None
    named = set(rows)
    kept = [t for i, t in enumerate(batch) if i not in named]
    return kept or None


class Outbox:
    """Transitions not yet taken by `sink`, and the rule by which they are posted (the
    module's docstring). `name` is how a caller reaches it, for the note of `flush`'s
    failure (``tracker``: `SafetyMask.tracker`)."""

    def __init__(self, sink: TransitionSink, batch_size: int,
                 new_id: Callable[[], str] = random_batch_id,
                 on_taken: Callable[[Any], None] | None = None, name: str = "outbox") -> None:
        self.sink, self.batch_size, self.new_id = sink, checked_batch_size(batch_size), new_id
        self.on_taken = on_taken
        """Called with what the sink returned for each batch it took (its acknowledgement)."""
        self.name = name
        self.pending: Batch = []
        """Transitions not yet in a batch."""
        self.unsent: deque[tuple[str, Batch]] = deque()
        """Batches (id, transitions) of at most `batch_size`, oldest first, not yet taken."""
        self.dropped = 0
        """Transitions given up: refused by the service, or beyond `MAX_UNSENT` batches (a
        caller adds those it does not send at all)."""
        self.error: Exception | None = None
        """Why the last try left batches unsent: a failure posting again may mend, never a
        refusal (its batch is dropped, not kept); None once they went."""
        self._row_refusals: list[Exception] = []
        """Refusals of some rows of a batch (`still_postable`) not yet said."""

    def add(self, transitions: Sequence[dict[str, Any]]) -> bool:
        """Queue transitions; whether a batch is now full (time for `try_post`)."""
        self.pending += transitions
        return len(self.pending) >= self.batch_size

    def cut(self, full_only: bool) -> None:
        """Cut the pending transitions into batches with ids (only full ones, or all)."""
        while len(self.pending) >= (self.batch_size if full_only else 1):
            batch, self.pending = self.pending[:self.batch_size], self.pending[self.batch_size:]
            self.unsent.append((self.new_id(), batch))

    def post(self) -> None:
        """Post the unsent batches in order; raise on the first failure, which stays first
        (posted again under its id) unless refused (the module's docstring); what waits
        then is bounded (`_bounded`)."""
        while self.unsent:
            batch_id, batch = self.unsent[0]
            try:
                taken = self.sink.post_transitions(batch, batch_id=batch_id)
            except Exception as e:
                if len(batch) > 1 and too_large(e):
                    # Refused whole for its size (nothing of it was stored): its halves go
                    # under new ids, and later batches are cut no larger, so a batch_size
                    # above the service's limit costs no transition.
                    half = len(batch) // 2
                    self.unsent.popleft()
                    self.unsent.extendleft([(self.new_id(), batch[half:]),
                                            (self.new_id(), batch[:half])])
                    if half < self.batch_size:
                        log.warning("the service refused a batch of %d transitions for its "
                                    "size (%s): batches are cut to %d from now on",
                                    len(batch), e, half)
                        self.batch_size = half
                    continue
                kept = still_postable(e, batch)
                if kept is not None and len(kept) < len(batch):
                    # Refused for some rows alone (a service whose domain is narrower than
                    # the client's, a reload meanwhile): the others go again under the
                    # batch's id (nothing of it was stored; and were an earlier try's lost
                    # answer a commit, the id refuses them as another batch, 409, where a
                    # new id would store them twice).
                    self.unsent[0] = (batch_id, kept)
                    self.dropped += len(batch) - len(kept)
                    self._row_refusals.append(e)
                    log.warning("the service refused %d of a batch's %d transitions (%s): "
                                "they are dropped, the other %d posted again; %d dropped "
                                "in all", len(batch) - len(kept), len(batch), e, len(kept),
                                self.dropped)
                    continue
                if batch_refused(e):
                    self.unsent.popleft()  # posting it again cannot help
                    self.dropped += len(batch)
                    log.warning("the service refused a batch of %d transitions (%s): it is "
                                "dropped; %d dropped in all", len(batch), e, self.dropped)
                self._bounded()
                raise
            self.unsent.popleft()
            if self.on_taken is not None:
                self.on_taken(taken)

    def _bounded(self) -> None:
        """At most `MAX_UNSENT` batches wait: beyond them the oldest go (counted in
        `dropped`). Applied where a post leaves batches unsent (`post`), so that a try and
        a flush keep the same bound (a flush cuts the short batch a try leaves pending)."""
        while len(self.unsent) > MAX_UNSENT:
            self.dropped += len(self.unsent.popleft()[1])

    def try_post(self) -> Exception | None:
        """One try, as a control step makes it when a batch is full: cut the full batches,
        post what waits; never raises. Returns what to say: the failure that left batches
        unsent (`error`; the oldest beyond `MAX_UNSENT` dropped), or the last refusal of
        some rows of a batch that otherwise went, or None."""
        self.cut(full_only=True)
        try:
            self.post()
        except Exception as e:  # the control loop goes on; the caller says why
            if batch_refused(e):  # dropped, and said at its drop
                if not self.unsent:
                    self.error = None
            elif token_refused(e):
                self.error = e
                # Not "failed, will retry": the same token is refused at every try.
                # The refusal says why (`e`), once; what is said here is what became of
                # the batches.
                mend = ("the service takes writes" if token_refusal(e) == "writes_off"
                        else "the token is put right")
                log.warning("transitions refused (%s); %d batch(es) kept until %s, %d "
                            "transitions dropped so far", e, len(self.unsent), mend,
                            self.dropped)
            else:
                self.error = e
                log.warning("posting transitions failed (%s: %s); %d batch(es) kept to post "
                            "again, %d transitions dropped so far", type(e).__name__, e,
                            len(self.unsent), self.dropped)
            return e
        self.error = None
        said = self._row_refusals[-1] if self._row_refusals else None
        self._row_refusals.clear()
        return said

    def flush(self) -> None:
        """Post every transition not yet taken: a refused batch is dropped and the rest
        still posted; another failure stops there (the rest stays unsent, for a later
        `flush`). Raises the first failure, if any, at the end (a refusal of some rows
        too), saying what is kept."""
        self.cut(full_only=False)
        self._row_refusals.clear()  # those of earlier tries were said by them
        first: Exception | None = None
        stopped: Exception | None = None
        while self.unsent:
            try:
                self.post()
            except Exception as e:
                first = first or e
                if not batch_refused(e):
                    stopped = e  # not a refusal of that batch: it and the rest stay unsent
                    break
        if first is None and self._row_refusals:  # rows given up: said, as a batch refused
            first = self._row_refusals[0]
        self._row_refusals.clear()
        # What left batches unsent is the failure that stopped the flush, not a refusal
        # before it (that batch was dropped): a caller names it with its remedy.
        self.error = stopped
        if first is not None:
            kept = sum(len(batch) for _, batch in self.unsent)
            if kept:
                why = "" if stopped is None or stopped is first else (
                    f", left unsent by {type(stopped).__name__}: {stopped}")
                first.add_note(f"{kept} transitions not taken are kept in {self.name}.unsent "
                               f"({len(self.unsent)} batches{why}): {self.name}.flush() "
                               "posts them")
            raise first
