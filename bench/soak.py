"""Soak: 32 clients for 60 s against a real server, mixing mask queries and transition posts.

Starts `python -m service` on a free loopback port (its own data dir, a write
token, learning on), runs N client threads, each with its own keep-alive
connection, that send in turn `POST /v1/mask` (single states, some of them
out of the domain), `POST /v1/masks` (batches of 64) and `POST
/v1/transitions` (batches of 50 with a batch id), for the given time. It
counts every answer that is not the expected 200 (and every connection
error) as an error, records each request's latency, and samples the
server's resident memory: after a warm-up and at the end.

    python bench/soak.py                      # 32 clients, 60 s, writes docs/SOAK.md
    python bench/soak.py --clients 8 --seconds 10 --out /tmp/soak.md

Exit status 1 if there was any error or RSS grew by 10% or more.
"""

from __future__ import annotations

import argparse
import http.client
import json
import platform
import sys
import tempfile
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from service.testing import ServerProcess, make_checkpoint, pendulum_transitions, wire_transitions  # noqa: E402

TOKEN = "soak-secret"


@dataclass
class Tally:
    latencies: dict[str, list[float]] = field(default_factory=dict)
    errors: dict[str, int] = field(default_factory=dict)
    examples: list[str] = field(default_factory=list)
    lock: threading.Lock = field(default_factory=threading.Lock)

    def add(self, kind: str, seconds: float, error: str | None) -> None:
        with self.lock:
            self.latencies.setdefault(kind, []).append(seconds)
            if error is not None:
                self.errors[kind] = self.errors.get(kind, 0) + 1
                if len(self.examples) < 10:
                    self.examples.append(f"{kind}: {error}")


def rss_kib(pid: int) -> int:
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1])
    raise RuntimeError("no VmRSS")


def bodies(worker: int) -> dict[str, list[bytes]]:
    rng = np.random.default_rng(worker)
    wired = wire_transitions(pendulum_transitions(50 * 40, seed=worker))
    batches = [wired[50 * b:50 * b + 50] for b in range(40)]
    masks = [json.dumps({"states": np.c_[rng.uniform(-0.3, 0.3, 64),
                                         rng.uniform(-2, 2, 64)].tolist(),
                         "location": "Upright"}).encode() for _ in range(20)]
    singles = [json.dumps({"state": [float(rng.uniform(-0.3, 0.3)), float(rng.uniform(-2, 2))],
                           "location": "Upright"}).encode() for _ in range(50)]
    singles += [json.dumps({"state": [100.0, 0.0], "location": "Upright"}).encode()]
    return {"mask": singles, "masks": masks,
            "transitions": [json.dumps(b).encode() for b in batches]}


def client(port: int, worker: int, until: float, tally: Tally) -> None:
    data = bodies(worker)
    conn = http.client.HTTPConnection("127.0.0.1", port, timeout=30)
    headers = {"Content-Type": "application/json", "Authorization": f"Bearer {TOKEN}"}
    i = 0
    while time.monotonic() < until:
        kind = ("mask", "mask", "mask", "masks", "transitions")[i % 5]
        choices = data[kind]
        body = choices[i % len(choices)]
        path = {"mask": "/v1/mask", "masks": "/v1/masks", "transitions": "/v1/transitions"}[kind]
        if kind == "transitions":
            path += f"?batch_id=w{worker}-{i}"
        start = time.perf_counter()
        error = None
        try:
            conn.request("POST", path, body=body, headers=headers)
            resp = conn.getresponse()
            payload = resp.read()
            if resp.status != 200:
                error = f"HTTP {resp.status}: {payload[:200]!r}"
        except (OSError, http.client.HTTPException) as e:
            error = f"{type(e).__name__}: {e}"
            conn.close()
            conn = http.client.HTTPConnection("127.0.0.1", port, timeout=30)
        tally.add(kind, time.perf_counter() - start, error)
        i += 1
    conn.close()


def run(clients: int, seconds: float, warmup: float) -> dict[str, object]:
    with tempfile.TemporaryDirectory() as tmp:
        root = Path(tmp)
        ck = root / "base.safetensors"
        make_checkpoint(ck, vouched=True)  # serves its threshold, as a deployment does
        server = ServerProcess(ck, root / "data", env={
            "SAFETY_ESTIMATOR_WRITE_TOKEN": TOKEN, "SAFETY_ESTIMATOR_LOG_LEVEL": "WARNING"})
        with server:
            assert server.proc is not None
            pid = server.proc.pid
            tally = Tally()
            warm_tally = Tally()
            warm_until = time.monotonic() + warmup
            threads = [threading.Thread(target=client, args=(server.port, w, warm_until,
                                                             warm_tally))
                       for w in range(clients)]
            for t in threads:
                t.start()
            for t in threads:
                t.join()
            rss_start = rss_kib(pid)
            until = time.monotonic() + seconds
            threads = [threading.Thread(target=client, args=(server.port, 100 + w, until, tally))
                       for w in range(clients)]
            started = time.monotonic()
            for t in threads:
                t.start()
            for t in threads:
                t.join()
            elapsed = time.monotonic() - started
            rss_end = rss_kib(pid)
            log_text = server.log()
    all_lat = np.array([x for v in tally.latencies.values() for x in v])
    per_kind = {k: {"requests": len(v), "errors": tally.errors.get(k, 0),
                    "p50_ms": float(np.percentile(v, 50) * 1e3),
                    "p99_ms": float(np.percentile(v, 99) * 1e3)}
                for k, v in sorted(tally.latencies.items())}
    return {
        "clients": clients, "seconds": round(elapsed, 1), "warmup_s": warmup,
        "requests": int(all_lat.size), "errors": sum(tally.errors.values()),
        "error_examples": tally.examples, "warmup_errors": sum(warm_tally.errors.values()),
        "p99_ms": float(np.percentile(all_lat, 99) * 1e3),
        "p50_ms": float(np.percentile(all_lat, 50) * 1e3),
        "per_kind": per_kind, "rss_start_mib": rss_start / 1024, "rss_end_mib": rss_end / 1024,
        "rss_growth": (rss_end - rss_start) / rss_start,
        "server_tracebacks": log_text.count("Traceback"),
    }


def write_doc(result: dict[str, object], out: Path, command: str) -> None:
    per_kind = result["per_kind"]
    assert isinstance(per_kind, dict)
    rows = "\n".join(f"| {k} | {v['requests']} | {v['errors']} | {v['p50_ms']:.1f} | "
                     f"{v['p99_ms']:.1f} |" for k, v in per_kind.items())
    text = f"""# Soak: {result['clients']} clients, {result['seconds']} s

Generated by `{command}` on the project's machine
({platform.machine()}, {platform.python_version()}), server and clients on the same machine.
Every client keeps one connection and sends, in turn, three single mask queries
(one state in 51 is out of the domain: all blocked, still a 200), one batch of
64 states and one batch of 50 transitions with a batch id; the server learns
online meanwhile (default settings, a write token). RSS is the server's
resident memory after a {result['warmup_s']} s warm-up and at the end.

| figure | value |
| --- | --- |
| requests | {result['requests']} |
| errors (not 200, or a connection error) | {result['errors']} |
| p50 latency | {result['p50_ms']:.1f} ms |
| p99 latency | {result['p99_ms']:.1f} ms |
| server RSS after warm-up -> end | {result['rss_start_mib']:.1f} -> \
{result['rss_end_mib']:.1f} MiB |
| RSS growth | {100 * float(result['rss_growth']):.2f}% (target < 10%) |
| tracebacks in the server log | {result['server_tracebacks']} |

| request | count | errors | p50 ms | p99 ms |
| --- | --- | --- | --- | --- |
{rows}
"""
    if result["error_examples"]:
        text += "\nFirst errors:\n\n" + "\n".join(f"- `{e}`" for e in
                                                 result["error_examples"]) + "\n"  # type: ignore[union-attr]
    out.write_text(text)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--clients", type=int, default=32)
    parser.add_argument("--seconds", type=float, default=60.0)
    parser.add_argument("--warmup", type=float, default=5.0)
    parser.add_argument("--out", type=Path, default=ROOT / "docs" / "SOAK.md")
    args = parser.parse_args(argv)
    result = run(args.clients, args.seconds, args.warmup)
    command = "python bench/soak.py" + ("" if args.clients == 32 and args.seconds == 60 else
                                        f" --clients {args.clients} --seconds {args.seconds:g}")
    write_doc(result, args.out, command)
    print(json.dumps({k: v for k, v in result.items() if k != "per_kind"}, indent=1))
    ok = result["errors"] == 0 and float(result["rss_growth"]) < 0.10  # type: ignore[arg-type]
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
