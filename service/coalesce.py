"""Single-state mask queries answered together: one forward pass per turn of the event loop.

A control loop asks `POST /v1/mask` (or the WebSocket's "mask") about one
state at a time, and for one state the answer is mostly numpy's cost per
call: the domain check, the layers and the answer rule cost about as much for
one state as for sixteen. So the single-state queries that reach the event
loop in one turn are answered by one pass: the first yields once to the loop, the
others of that turn join it while it waits, and the first then runs the pass
and hands each its row. No query waits for another to arrive: the pass runs
as soon as the loop has run the request tasks already scheduled, so a lone
query pays one yield.

What a query is answered does not depend on the queries beside it: the
forward pass is batch-invariant (`trainer.estimator.ROW_BLOCK`), and each
snapshot's engine checks that on this machine (`QueryEngine.batch_invariant`);
where it does not hold, every query gets a pass of its own. The snapshot is
the one current when the pass runs. All of this runs on the event loop's
thread: one coalescer serves one loop, as one service does.
"""

from __future__ import annotations

import asyncio
from collections.abc import Callable
from typing import Any

from service.model_store import Snapshot
from service.queries import mask_payloads
from service.validation import BadInput, MaskInput

Pending = tuple[MaskInput, "asyncio.Future[dict[str, Any]]"]


class MaskCoalescer:
    """Answers single-state mask queries, those of one loop turn in one forward pass."""

    def __init__(self, snapshot: Callable[[], Snapshot], refuse: bool, max_batch: int) -> None:
        self._snapshot = snapshot
        self._refuse = refuse
        self._max_batch = max_batch
        """The most queries one pass answers (the /v1/masks limit, MAX_BATCH)."""
        self._pending: list[Pending] = []
        self.passes = 0
        """Forward passes run so far."""
        self.queries = 0
        """Queries those passes answered or refused (queries / passes: the coalescing)."""

    async def answer(self, query: MaskInput) -> dict[str, Any]:
        """The MaskResult fields for one checked single-state query, or BadInput (the
        state refused as out of domain, by the setting)."""
        future: asyncio.Future[dict[str, Any]] = asyncio.get_running_loop().create_future()
        self._pending.append((query, future))
        if len(self._pending) > 1:  # the first query of this turn answers this one too
            return await future
        # The first: one yield lets the requests the loop has already taken in join,
        # then this request runs the pass for all of them (a lone query pays one turn).
        try:
            await asyncio.sleep(0)
        except BaseException:  # its client left (cancelled): the others still get the pass
            self._run()
            future.exception()  # read, so that an error nobody waits for is not reported
            raise
        self._run()
        return future.result()

    def _run(self) -> None:
        # A request cancelled while it waited (its client left) needs no answer.
        pending = [(q, f) for q, f in self._pending if not f.done()]
        self._pending = []
        try:
            if not pending:
                return
            snap = self._snapshot()
            step = self._max_batch if snap.engine.batch_invariant else 1
            for i in range(0, len(pending), step):
                chunk = pending[i:i + step]
                answers = mask_payloads(snap, [q for q, _ in chunk], self._refuse)
                self.passes += 1
                self.queries += len(chunk)
                for (_, future), answer in zip(chunk, answers, strict=True):
                    if isinstance(answer, BadInput):
                        future.set_exception(answer)
                    else:
                        future.set_result(answer)
        except Exception as e:  # no model (503), or a bug: every waiting request hears it
            for _, future in pending:
                if not future.done():
                    future.set_exception(e)
        finally:  # anything else (an interrupt): no request is left waiting for ever
            for _, future in pending:
                if not future.done():
                    future.cancel()
