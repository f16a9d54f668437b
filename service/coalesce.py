"""Single-state mask queries answered together: one forward pass per turn of the event loop.

A control loop asks `POST /v1/mask` (or the WebSocket's "mask") about one
state at a time, and for one state the answer is mostly numpy's cost per
call: the domain check, the layers and the answer rule cost about as much for
one state as for sixteen. So the single-state queries that reach the event
loop in one turn are answered by one pass: the first yields once to the loop, the
others of that turn join it while it waits, and the first then runs the pass
and hands each its row. No query waits for another to arrive: the pass runs
as soon as the loop has run the request tasks already scheduled.

The yield is an extra turn of the loop, which a lone client pays for nothing
(and while the learner thread holds the GIL, a turn can take milliseconds). So
the first query of a turn yields only while the last pass had company: after
a pass of one query (`QUIET_AFTER`) it answers at once, and a second query in
the same turn brings the yield back.

What a query is answered does not depend on the queries beside it: the
forward pass is batch-invariant (`trainer.nets.ROW_BLOCK`), and each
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

QUIET_AFTER = 1
"""Passes in a row of one query each after which the first query of a turn stops
yielding for company (a lone control loop then pays nothing); a second query in
one turn brings the yield back. One: under load a pass has company, and every extra
turn of the loop is a chance for the learner thread to take the GIL
(docs/DESIGN_NOTES.md)."""


class MaskCoalescer:
    """Answers single-state mask queries, those of one loop turn in one forward pass."""

    def __init__(self, snapshot: Callable[[], Snapshot], refuse: bool, max_batch: int) -> None:
        self._snapshot = snapshot
        self._refuse = refuse
        self._max_batch = max_batch
        """The most queries one pass answers (the /v1/masks limit, MAX_BATCH)."""
        self._pending: list[Pending] = []
        self._lone_passes = QUIET_AFTER
        """Passes in a row that answered one query (a lone client starts quiet)."""
        self._answered_this_turn = False
        self.passes = 0
        """Forward passes run so far."""
        self.queries = 0
        """Queries those passes answered or refused (queries / passes: the coalescing)."""

    async def answer(self, query: MaskInput) -> dict[str, Any]:
        """The MaskResult fields for one checked single-state query, or BadInput (the
        state refused as out of domain, by the setting)."""
        loop = asyncio.get_running_loop()
        future: asyncio.Future[dict[str, Any]] = loop.create_future()
        self._pending.append((query, future))
        if len(self._pending) > 1:  # the first query of this turn answers this one too
            return await future
        if self._answered_this_turn:  # another query came in this same turn: company
            self._lone_passes = 0
        if self._lone_passes < QUIET_AFTER:
            # Recent passes had company: one yield lets the requests the loop has already
            # taken in join, then this request runs the pass for all of them.
            try:
                await asyncio.sleep(0)
            except BaseException:  # its client left (cancelled): the others get the pass
                self._run()
                future.exception()  # read, so that an error nobody waits for is not reported
                raise
        self._run()
        if not self._answered_this_turn:
            self._answered_this_turn = True
            loop.call_soon(self._turn_over)  # runs after the tasks this turn has ready
        return future.result()

    def _turn_over(self) -> None:
        self._answered_this_turn = False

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
                self._lone_passes = self._lone_passes + 1 if len(chunk) == 1 else 0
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
