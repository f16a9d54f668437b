"""Where a single-state mask query's time goes, in process: the stack against the answer.

Figure 1 of `bench/bench_service.py` compares `POST /v1/mask` with `GET
/health/live` on a real server. This script takes the same two requests apart
in one process, through the real app (`service.app.create_app` with its
lifespan, the bundled checkpoint, default settings except no heap freeze),
called as ASGI with the body already received:

* each route repeated back to back (warm caches: the tight-loop cost);
* the mask route with its answer replaced by the same answer's bytes (this
  process only): what the one middleware stack and the mask app cost alone;
* the mask route alternating with the live route, the mask's share being the
  pair's time less one live call: closer to a server, where every request
  runs the HTTP parser and the event loop between two answers;
* the answer of one query alone (`QueryEngine.rows`), repeated;
* the mask route with 16 requests in flight at once, whose queries share a forward
  pass (`service.coalesce`).

Each row is the median over `--rounds` rounds that alternate all rows.

    python bench/bench_mask_path.py            # writes docs/BENCH_MASK_PATH.md
"""

from __future__ import annotations

import argparse
import asyncio
import dataclasses
import datetime as dt
import os
import platform
import statistics
import sys
import tempfile
import time
from collections.abc import Awaitable, Callable
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parent.parent
DOC = ROOT / "docs" / "BENCH_MASK_PATH.md"
BODY = b'{"state": [0.1, 0.2], "location": "Upright"}'
TOGETHER = 16
"""Requests in flight at once in the coalesced row: figure 1's connections."""


def _scope(method: str, path: str, body: bytes) -> dict[str, Any]:
    return {"type": "http", "asgi": {"version": "3.0"}, "http_version": "1.1",
            "method": method, "scheme": "http", "path": path, "raw_path": path.encode(),
            "query_string": b"", "root_path": "", "client": ("127.0.0.1", 50000),
            "server": ("127.0.0.1", 8000),
            "headers": [(b"host", b"127.0.0.1:8000"), (b"content-type", b"application/json"),
                        (b"content-length", str(len(body)).encode())]}


def _caller(app: Any) -> Callable[[str, str, bytes], Awaitable[list[dict[str, Any]]]]:
    async def call(method: str, path: str, body: bytes) -> list[dict[str, Any]]:
        pending = [{"type": "http.request", "body": body, "more_body": False}]
        sent: list[dict[str, Any]] = []

        async def receive() -> dict[str, Any]:
            return pending.pop() if pending else {"type": "http.disconnect"}

        async def send(message: dict[str, Any]) -> None:
            sent.append(message)

        await app(_scope(method, path, body), receive, send)
        return sent
    return call


async def measure(rounds: int, calls: int) -> dict[str, Any]:
    import numpy as np

    import service.routes.mask as mask_routes
    from service.app import create_app
    from service.settings import Settings

    with tempfile.TemporaryDirectory(prefix="bench-mask-path-") as tmp:
        app = create_app(Settings(data_dir=Path(tmp) / "data", gc_freeze=False,
                                  learning_enabled=False))
        async with app.router.lifespan_context(app):
            call = _caller(app)
            live = ("GET", "/health/live", b"")
            mask = ("POST", "/v1/mask", BODY)
            sent = await call(*mask)
            assert sent[0]["status"] == 200, sent
            answer = sent[1]["body"]
            assert (await call(*live))[0]["status"] == 200
            real = mask_routes.ENDPOINTS["/v1/mask"]
            async def canned(svc: Any, body: bytes) -> tuple[bytes, int, int]:
                return answer, 1, 0

            constant = dataclasses.replace(real, answer=canned)
            engine = app.state.svc.snapshot().engine
            state = np.array([[0.1, 0.2]])

            async def repeated(req: tuple[str, str, bytes]) -> float:
                t0 = time.perf_counter()
                for _ in range(calls):
                    await call(*req)
                return (time.perf_counter() - t0) / calls

            async def stack_only() -> float:
                mask_routes.ENDPOINTS["/v1/mask"] = constant
                try:
                    return await repeated(mask)
                finally:
                    mask_routes.ENDPOINTS["/v1/mask"] = real

            async def after_live() -> float:
                t0 = time.perf_counter()
                for _ in range(calls):
                    await call(*live)
                    await call(*mask)
                return (time.perf_counter() - t0) / calls

            async def stack_after_live() -> float:
                mask_routes.ENDPOINTS["/v1/mask"] = constant
                try:
                    return await after_live()
                finally:
                    mask_routes.ENDPOINTS["/v1/mask"] = real

            def engine_one() -> float:
                t0 = time.perf_counter()
                for _ in range(calls):
                    engine.rows(state, 0, [0.9])
                return (time.perf_counter() - t0) / calls

            async def together() -> float:  # what a loaded server's loop turn takes in
                t0 = time.perf_counter()
                for _ in range(calls // TOGETHER):
                    await asyncio.gather(*(call(*mask) for _ in range(TOGETHER)))
                return (time.perf_counter() - t0) / (calls // TOGETHER * TOGETHER)

            rows: dict[str, list[float]] = {k: [] for k in (
                "live", "mask", "stack", "pair", "stack pair", "engine", "together")}
            await repeated(live)  # warm-up of every path
            await repeated(mask)
            for _ in range(rounds):
                rows["live"].append(await repeated(live))
                rows["mask"].append(await repeated(mask))
                rows["stack"].append(await stack_only())
                rows["pair"].append(await after_live())
                rows["stack pair"].append(await stack_after_live())
                rows["engine"].append(engine_one())
                rows["together"].append(await together())
    med = {k: statistics.median(v) * 1e6 for k, v in rows.items()}
    med["mask after live"] = med["pair"] - med["live"]
    med["stack after live"] = med["stack pair"] - med["live"]
    return {"us": med, "rounds": rounds, "calls": calls}


def render(res: dict[str, Any], command: str) -> str:
    us = res["us"]
    live = us["live"]
    rows = [
        ("`GET /health/live`, repeated (figure 1's floor)", us["live"]),
        ("`POST /v1/mask`, repeated", us["mask"]),
        ("`POST /v1/mask` with the answer replaced by its bytes: the stack and mask app "
         "alone", us["stack"]),
        ("`POST /v1/mask` right after a `GET /health/live` (the pair less one live call)",
         us["mask after live"]),
        ("the same with the answer replaced by its bytes", us["stack after live"]),
        ("the answer of one query alone, repeated (`QueryEngine.rows`: domain check, "
         "forward pass with the served margin, answer)", us["engine"]),
        (f"`POST /v1/mask`, {TOGETHER} requests at a time (one forward pass answers them), "
         "per request", us["together"]),
    ]
    table = "\n".join(f"| {name} | {v:.1f} | {live / v:.2f} |" for name, v in rows)
    answer_warm = us["mask"] - us["stack"]
    answer_cold = us["mask after live"] - us["stack after live"]
    return f"""# Mask path in process: the stack against the answer

Written by `bench/bench_mask_path.py` on {dt.datetime.now().astimezone():%Y-%m-%d %H:%M %z}
(Python {platform.python_version()}, {os.cpu_count()} cores; the machine is shared, so read
the ratios). Command:

```sh
{command}
```

The real app (`create_app`, its lifespan, the bundled checkpoint, learning off, no heap
freeze) called as ASGI with the body already received; medians over {res["rounds"]} rounds
of {res["calls"]} calls, the rows alternating within each round.

| request | us per call | live / this |
|---|---|---|
{table}

Reading:

- The middleware stack and the mask app alone cost {us["stack"]:.1f} us repeated and
  {us["stack after live"]:.1f} us after a live call, {live / us["stack"]:.1f}x and
  {live / us["stack after live"]:.1f}x less than the floor route's {live:.1f} us: the mask
  route's handling is not what figure 1 weighs.
- The answer (validation, the answer of one query, the response's bytes) costs about
  {answer_warm:.0f} us when the mask route repeats, and about {answer_cold:.0f} us when each
  query follows another route, as it does in a server between HTTP parsing and the event
  loop: numpy's per-call machinery runs from cold caches. Both include one turn of the
  loop: called back to back in one coroutine, the requests all come in one turn, so
  each waits a turn for company (`service.coalesce`), as under load in a server; a
  lone client in a server, one query per turn, is answered without it.
- With {TOGETHER} requests in flight, as in figure 1, the queries that reach the loop in
  one turn share one forward pass: {us["together"]:.1f} us per request,
  {live / us["together"]:.2f}x the floor's rate.
"""


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--rounds", type=int, default=5, help="rounds alternating every row")
    p.add_argument("--calls", type=int, default=3000, help="calls per row and round")
    p.add_argument("--no-write", dest="write", action="store_false", help="print only")
    args = p.parse_args(argv)
    from service.threads import limit_compute_threads, set_env_defaults

    set_env_defaults()  # one BLAS thread, as the server runs
    limit_compute_threads(1)
    res = asyncio.run(measure(args.rounds, args.calls))
    for k, v in res["us"].items():
        print(f"{k:18s} {v:8.1f} us")
    command = "python bench/bench_mask_path.py " + " ".join(argv if argv is not None
                                                            else sys.argv[1:])
    if args.write:
        DOC.write_text(render(res, command.strip()))
        print(f"wrote {DOC.relative_to(ROOT)}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
