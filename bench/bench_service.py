"""The service under HTTP load: four ratios, each against a floor on the same server.

The server runs in its own process (`python -m service` through
`service.testing.ServerProcess`: a temporary data dir, a write token, the
bundled default checkpoint, every other setting at its default) on a free
loopback port. Load comes from another process: `wrk` (HTTP/1.1 keep-alive,
one thread, the same Lua request function for every route, cycling through
pre-built varied bodies where there are bodies) when it
is installed, else this script's own asyncio client (raw HTTP/1.1 over
keep-alive connections, uvloop when importable; `--client-procs` spreads it
over several processes). Each figure alternates the measured route with its
floor in `--rounds` rounds, so machine noise hits both sides alike.

1. `POST /v1/mask` (single, varied states) vs `GET /health/live`, requests/s.
   Target: >= 0.8 of the floor.
2. `POST /v1/masks` with 1024 states per request: states/s. Target:
   >= 1,000,000 states/s; also the ratio to a bare numpy forward pass on 1024
   states in this process of what the server serves (a checkpoint the server
   writes of its current version, `POST /v1/checkpoints`). Figures 1 and 2 run
   on the bundled checkpoint as loaded, one network per state in every tree, so
   before/after tables compare the same work. Row 2c measures the same once the
   learner has published: where a version serves under a tighten-only floor,
   two networks per state, and the floor is then those two.
3. p50/p99 latency of `POST /v1/mask` at a fixed request rate (open loop:
   latency counts from the scheduled send time) while transitions are posted
   at a steady rate from another process and the learner trains (checked
   through `GET /v1/learner`), vs the same with the learner idle. Target:
   p99 <= 1.5x idle. Always the Python client (wrk 4 cannot pace requests).
4. Transitions/s acknowledged by `POST /v1/transitions` (JSON arrays of 1000,
   several connections), vs posting the same bodies to a trivial route
   (`POST /health/live`: 405 without reading the body; the bytes still cross
   the socket and the HTTP parser) and vs `GET /health/live`. Target:
   >= 50,000 transitions/s.

    python bench/bench_service.py                  # full run, writes docs/BENCH_SERVICE.md
    python bench/bench_service.py --quick --no-write
    python bench/bench_service.py --client python --client-procs 2

Every load loop is bounded in time and in count; traffic goes to 127.0.0.1 only.
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import datetime as dt
import json
import os
import platform
import shlex
import shutil
import subprocess
import sys
import tempfile
import time
import urllib.error
import urllib.request
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parent.parent
DOC = ROOT / "docs" / "BENCH_SERVICE.md"
TOKEN = "bench-write-token"
HOST = "127.0.0.1"
MAX_REQUESTS = 5_000_000
"""Hard cap on requests per client run, whatever the duration."""
CLK_TCK = os.sysconf("SC_CLK_TCK")

# --------------------------------------------------------------------------------------
# Load generator (child process): stdlib + optional uvloop only, no numpy/torch import.
# --------------------------------------------------------------------------------------


def _request_bytes(method: str, path: str, body: bytes | None, headers: dict[str, str]
                   ) -> bytes:
    lines = [f"{method} {path} HTTP/1.1", f"Host: {HOST}", *(f"{k}: {v}" for k, v in
                                                             headers.items())]
    if body is not None:
        lines.append(f"Content-Length: {len(body)}")
    return ("\r\n".join(lines) + "\r\n\r\n").encode() + (body or b"")


async def _exchange(reader: asyncio.StreamReader, writer: asyncio.StreamWriter,
                    request: bytes) -> int:
    """Send one request, read one response (Content-Length framed); the status."""
    writer.write(request)
    head = await reader.readuntil(b"\r\n\r\n")
    status = int(head[9:12])
    low = head.lower()
    i = low.find(b"\r\ncontent-length:")
    if i < 0:
        raise RuntimeError("response without Content-Length")
    j = low.index(b"\r\n", i + 2)
    await reader.readexactly(int(low[i + 17:j]))
    if b"\r\nconnection: close" in low:
        raise RuntimeError(f"server closed the connection (status {status})")
    return status


def _load_requests(spec: dict[str, Any]) -> list[bytes]:
    headers = dict(spec.get("headers", {}))
    if spec.get("bodies"):
        bodies = [line for line in Path(spec["bodies"]).read_bytes().split(b"\n") if line]
        headers.setdefault("Content-Type", "application/json")
        return [_request_bytes(spec["method"], spec["path"], b, headers) for b in bodies]
    return [_request_bytes(spec["method"], spec["path"], None, headers)]


async def _closed_loop(spec: dict[str, Any]) -> dict[str, Any]:
    """`connections` connections, each sending its next request as soon as one is answered."""
    requests = _load_requests(spec)
    statuses: dict[int, int] = {}
    lat: list[float] = []
    errors = 0
    limit = min(int(spec.get("max_requests", MAX_REQUESTS)), MAX_REQUESTS)
    t0 = time.perf_counter()
    deadline = t0 + float(spec["duration"])

    async def worker(k: int) -> None:
        nonlocal errors
        reader, writer = await asyncio.open_connection(HOST, spec["port"], limit=1 << 22)
        i = k
        try:
            while time.perf_counter() < deadline and len(lat) < limit:
                start = time.perf_counter()
                status = await _exchange(reader, writer, requests[i % len(requests)])
                lat.append(time.perf_counter() - start)
                statuses[status] = statuses.get(status, 0) + 1
                i += 1
        except (OSError, RuntimeError, asyncio.IncompleteReadError):
            errors += 1
        finally:
            writer.close()

    tasks = [asyncio.create_task(worker(k)) for k in range(int(spec["connections"]))]
    await asyncio.wait(tasks, timeout=float(spec["duration"]) + 30.0)
    wall = time.perf_counter() - t0
    for t in tasks:
        t.cancel()
    return {"requests": len(lat), "wall_s": wall, "statuses": statuses, "errors": errors,
            "latencies_ms": [round(x * 1e3, 4) for x in lat] if spec.get("keep_latencies")
            else None, **_percentiles(lat)}


async def _paced(spec: dict[str, Any]) -> dict[str, Any]:
    """Open loop: request k is due at t0 + k / rate; latency counts from that moment."""
    requests = _load_requests(spec)
    rate, duration = float(spec["rate"]), float(spec["duration"])
    n = min(int(rate * duration), MAX_REQUESTS)
    pool: asyncio.Queue[tuple[asyncio.StreamReader, asyncio.StreamWriter]] = asyncio.Queue()
    for _ in range(int(spec["connections"])):
        pool.put_nowait(await asyncio.open_connection(HOST, spec["port"], limit=1 << 22))
    statuses: dict[int, int] = {}
    lat: list[float] = []
    service_lat: list[float] = []
    errors = 0

    async def one(due: float, request: bytes) -> None:
        nonlocal errors
        conn = await pool.get()
        sent = time.perf_counter()
        try:
            status = await _exchange(conn[0], conn[1], request)
        except (OSError, RuntimeError, asyncio.IncompleteReadError):
            errors += 1
            conn[1].close()
            pool.put_nowait(await asyncio.open_connection(HOST, spec["port"], limit=1 << 22))
            return
        done = time.perf_counter()
        lat.append(done - due)
        service_lat.append(done - sent)
        statuses[status] = statuses.get(status, 0) + 1
        pool.put_nowait(conn)

    tasks = []
    late: list[float] = []  # how late the dispatcher itself was: client-side stalls
    t0 = time.perf_counter() + 0.02
    for k in range(n):
        due = t0 + k / rate
        delay = due - time.perf_counter()
        if delay > 0:
            await asyncio.sleep(delay)
        late.append(time.perf_counter() - due)
        tasks.append(asyncio.create_task(one(due, requests[k % len(requests)])))
    if tasks:
        await asyncio.wait(tasks, timeout=30.0)
    wall = time.perf_counter() - t0
    while not pool.empty():
        pool.get_nowait()[1].close()
    return {"requests": len(lat), "wall_s": wall, "statuses": statuses, "errors": errors,
            "scheduled": n, "latencies_ms": [round(x * 1e3, 4) for x in lat],
            "service_latencies_ms": [round(x * 1e3, 4) for x in service_lat],
            "service_p50_ms": _pct(service_lat, 50), "service_p99_ms": _pct(service_lat, 99),
            "dispatch_late_p99_ms": _pct(late, 99), "dispatch_late_max_ms": _pct(late, 100),
            **_percentiles(lat)}


def _pct(xs: list[float], q: float) -> float | None:
    if not xs:
        return None
    s = sorted(xs)
    return s[min(len(s) - 1, int(round(q / 100 * (len(s) - 1))))] * 1e3


def _percentiles(xs: list[float]) -> dict[str, float | None]:
    return {"p50_ms": _pct(xs, 50), "p99_ms": _pct(xs, 99)}


def client_main(spec_json: str) -> None:
    spec = json.loads(spec_json)
    with contextlib.suppress(ImportError):
        import uvloop

        uvloop.install()
    run = _paced if spec["mode"] == "paced" else _closed_loop
    result = asyncio.run(run(spec))
    print(json.dumps(result))


# --------------------------------------------------------------------------------------
# Orchestrator: server, measurements, report.
# --------------------------------------------------------------------------------------


def _proc_cpu_s(pid: int) -> float:
    """utime + stime of a process (all its threads), seconds."""
    with open(f"/proc/{pid}/stat") as f:
        fields = f.read().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / CLK_TCK


def _thread_cpu_s(pid: int) -> dict[int, float]:
    """utime + stime per thread id of a process, seconds."""
    out: dict[int, float] = {}
    for tid in os.listdir(f"/proc/{pid}/task"):
        with contextlib.suppress(OSError), open(f"/proc/{pid}/task/{tid}/stat") as f:
            fields = f.read().rsplit(")", 1)[1].split()
            out[int(tid)] = (int(fields[11]) + int(fields[12])) / CLK_TCK
    return out


def thread_names(pid: int) -> dict[int, str]:
    """Python thread names by thread id, from `py-spy dump` when installed, else by order.

    Python 3.11 does not name its OS threads; without py-spy the main thread is the one
    whose id is the pid and the others are numbered in the order they were started.
    """
    tids = sorted(_thread_cpu_s(pid))
    names = {t: ("MainThread" if t == pid else f"thread-{k}") for k, t in enumerate(tids)}
    spy = shutil.which("py-spy")
    if spy:
        with contextlib.suppress(OSError, subprocess.SubprocessError):
            out = subprocess.run([spy, "dump", "-p", str(pid)], capture_output=True, text=True,
                                 timeout=20).stdout
            for line in out.splitlines():
                parts = line.split(maxsplit=2)
                if len(parts) == 3 and parts[0] == "Thread" and '"' in parts[2]:
                    tid = int(parts[1], 16) if parts[1].startswith("0x") else int(parts[1])
                    names[tid] = parts[2].split('"')[1]
    return names


def thread_cores(before: dict[int, float], after: dict[int, float], names: dict[int, str],
                 wall: float) -> dict[str, float]:
    out: dict[str, float] = {}
    for tid, cpu in after.items():
        name = names.get(tid, f"tid-{tid}")
        out[name] = out.get(name, 0.0) + (cpu - before.get(tid, 0.0)) / wall
    return {k: v for k, v in sorted(out.items(), key=lambda kv: -kv[1]) if v >= 0.005}


def _machine_ticks() -> tuple[int, int, int]:
    """(total, busy, steal) jiffies over all CPUs from /proc/stat."""
    with open("/proc/stat") as f:
        parts = [int(x) for x in f.readline().split()[1:]]
    total = sum(parts[:8])
    idle = parts[3] + parts[4]
    return total, total - idle, parts[7] if len(parts) > 7 else 0


@dataclass
class Segment:
    """One timed load run against one route."""

    name: str
    route: str
    client: str
    connections: int
    requests: int
    wall_s: float
    rate: float
    p50_ms: float | None
    p99_ms: float | None
    errors: int
    bad_status: int
    server_cores: float
    client_cores: float
    client_procs: int
    machine_busy: float
    machine_steal: float
    threads: dict[str, float] = field(default_factory=dict)

    @property
    def server_us_per_req(self) -> float:
        return self.server_cores * self.wall_s / max(self.requests, 1) * 1e6

    @property
    def client_bound(self) -> bool:
        return self.client_cores >= 0.9 * self.client_procs


class Bench:
    def __init__(self, args: argparse.Namespace, url: str, port: int, server_pid: int,
                 workdir: Path) -> None:
        self.args = args
        self.url, self.port, self.server_pid = url, port, server_pid
        self.workdir = workdir
        self.wrk = shutil.which("wrk") if args.client in ("auto", "wrk") else None
        if args.client == "wrk" and self.wrk is None:
            raise SystemExit("--client wrk: wrk is not installed (apt-get install -y wrk)")
        self.segments: list[Segment] = []
        self.names = thread_names(server_pid)

    # -- running clients
    def _spawn(self, cmd: list[str]) -> subprocess.Popen[bytes]:
        out = tempfile.TemporaryFile(dir=self.workdir)  # noqa: SIM115 (closed in _reap)
        p = subprocess.Popen(cmd, stdout=out, stderr=subprocess.STDOUT, cwd=ROOT)
        p._bench_out = out  # type: ignore[attr-defined]
        return p

    @staticmethod
    def _reap(p: subprocess.Popen[bytes], timeout: float) -> tuple[str, float]:
        """Wait (bounded) and return (output, CPU seconds of the child)."""
        deadline = time.monotonic() + timeout
        while True:
            pid, status, usage = os.wait4(p.pid, os.WNOHANG)
            if pid:
                p.returncode = os.waitstatus_to_exitcode(status)
                break
            if time.monotonic() > deadline:
                p.kill()
                pid, status, usage = os.wait4(p.pid, 0)
                p.returncode = -9
                break
            time.sleep(0.02)
        out = p._bench_out  # type: ignore[attr-defined]
        out.seek(0)
        text = out.read().decode(errors="replace")
        out.close()
        if p.returncode != 0:
            raise RuntimeError(f"load generator failed ({p.returncode}):\n{text[-3000:]}")
        return text, usage.ru_utime + usage.ru_stime

    def _python_cmd(self, spec: dict[str, Any]) -> list[str]:
        return [sys.executable, str(Path(__file__).resolve()), "_client", json.dumps(spec)]

    def _wrk_cmd(self, route: str, method: str, bodies: Path | None, connections: int,
                 duration: float, headers: dict[str, str]) -> list[str]:
        lua = ["local bodies = {}"]
        hdrs = dict(headers)
        if bodies is not None:
            hdrs.setdefault("Content-Type", "application/json")
            lua += [f"for line in io.lines({json.dumps(str(bodies))}) do",
                    "  if #line > 0 then bodies[#bodies + 1] = line end",
                    "end"]
        lua.append(f'wrk.method = "{method}"')
        lua += [f"wrk.headers[{json.dumps(k)}] = {json.dumps(v)}" for k, v in hdrs.items()]
        # Every route, floors included, builds its requests through the same Lua function.
        # wrk's static request path (no `request` function) loads the server differently:
        # measured here, POST /v1/mask against a static GET /health/live gave 0.62-0.92,
        # against a scripted one 0.83-1.28, same server. "The same load" is the same client.
        if bodies is not None:
            lua += ["local i = 0",
                    "request = function()",
                    "  i = i % #bodies + 1",
                    "  return wrk.format(nil, nil, nil, bodies[i])",
                    "end"]
        else:
            lua += ["request = function()",
                    "  return wrk.format(nil, nil, nil, nil)",
                    "end"]
        lua += [
            "done = function(summary, latency, requests)",
            "  local e = summary.errors",
            "  io.write(string.format('BENCHJSON {\"requests\":%d,\"duration_us\":%d,"
            "\"connect\":%d,\"read\":%d,\"write\":%d,\"status\":%d,\"timeout\":%d,"
            "\"p50_us\":%.1f,\"p99_us\":%.1f}\\n', summary.requests, summary.duration,"
            " e.connect, e.read, e.write, e.status, e.timeout, latency:percentile(50),"
            " latency:percentile(99)))",
            "end",
        ]
        script = self.workdir / f"wrk-{len(self.segments)}-{route.strip('/').replace('/', '_')}.lua"
        script.write_text("\n".join(lua) + "\n")
        assert self.wrk is not None
        return [self.wrk, "-t1", f"-c{connections}", f"-d{max(1, round(duration))}s",
                "--timeout", "10s", "-s", str(script), self.url + route]

    def closed(self, name: str, route: str, method: str = "GET", bodies: Path | None = None,
               connections: int = 16, duration: float = 2.0, headers: dict[str, str] | None
               = None, expect_status: int = 200, record: bool = True) -> Segment:
        """Closed-loop load on one route: as many requests as `connections` allow."""
        headers = headers or {}
        procs = 1
        s0, m0, th0 = _proc_cpu_s(self.server_pid), _machine_ticks(), _thread_cpu_s(
            self.server_pid)
        t0 = time.perf_counter()
        if self.wrk is not None:
            p = self._spawn(self._wrk_cmd(route, method, bodies, connections, duration,
                                          headers))
            text, cpu = self._reap(p, duration + 60)
            wall = time.perf_counter() - t0
            line = next((x for x in text.splitlines() if x.startswith("BENCHJSON ")), None)
            if line is None:
                raise RuntimeError(f"wrk printed no summary:\n{text[-3000:]}")
            r = json.loads(line[len("BENCHJSON "):])
            run_wall = r["duration_us"] / 1e6
            errors = r["connect"] + r["read"] + r["write"] + r["timeout"]
            # wrk counts statuses > 399 as errors: expected only for the 405 floor.
            bad = r["status"] if expect_status < 400 else r["requests"] - r["status"]
            p50, p99, client = r["p50_us"] / 1e3, r["p99_us"] / 1e3, "wrk -t1"
            n = r["requests"]
        else:
            procs = max(1, self.args.client_procs)
            per = [connections // procs + (1 if k < connections % procs else 0)
                   for k in range(procs)]
            specs = [{"mode": "closed", "port": self.port, "method": method, "path": route,
                      "bodies": str(bodies) if bodies else None, "headers": headers,
                      "connections": c, "duration": duration, "keep_latencies": True}
                     for c in per if c > 0]
            ps = [self._spawn(self._python_cmd(s)) for s in specs]
            outs = [self._reap(p, duration + 90) for p in ps]
            wall = time.perf_counter() - t0
            cpu = sum(c for _, c in outs)
            rs = [json.loads(o.strip().splitlines()[-1]) for o, _ in outs]
            n = sum(r["requests"] for r in rs)
            run_wall = max(r["wall_s"] for r in rs)
            errors = sum(r["errors"] for r in rs)
            bad = sum(v for r in rs for k, v in r["statuses"].items() if int(k) != expect_status)
            lats = sorted(x for r in rs for x in r["latencies_ms"])
            p50 = lats[len(lats) // 2] if lats else None
            p99 = lats[min(len(lats) - 1, int(0.99 * len(lats)))] if lats else None
            client = f"python x{len(specs)}"
            procs = len(specs)
        s1, m1, th1 = _proc_cpu_s(self.server_pid), _machine_ticks(), _thread_cpu_s(
            self.server_pid)
        seg = Segment(name, route, client, connections, n, run_wall, n / run_wall, p50, p99,
                      errors, bad, (s1 - s0) / wall, cpu / wall, procs,
                      (m1[1] - m0[1]) / max(m1[0] - m0[0], 1) * (os.cpu_count() or 1),
                      (m1[2] - m0[2]) / max(m1[0] - m0[0], 1) * (os.cpu_count() or 1),
                      thread_cores(th0, th1, self.names, wall))
        if record:
            self.segments.append(seg)
            print(f"  {name:<28} {seg.rate:>10.1f} req/s  p50 {p50 or 0:7.2f} ms  "
                  f"p99 {p99 or 0:7.2f} ms  server {seg.server_cores:4.2f} cores  "
                  f"client {seg.client_cores:4.2f} cores  err {errors}/{bad}  "
                  f"[{_threads(seg.threads)}]", flush=True)
        return seg

    def paced_client(self, route: str, bodies: Path, rate: float, duration: float,
                     connections: int, headers: dict[str, str] | None = None
                     ) -> subprocess.Popen[bytes]:
        spec = {"mode": "paced", "port": self.port, "method": "POST", "path": route,
                "bodies": str(bodies), "headers": headers or {}, "rate": rate,
                "duration": duration, "connections": connections}
        return self._spawn(self._python_cmd(spec))

    # -- service helpers
    def get(self, path: str) -> dict[str, Any]:
        with urllib.request.urlopen(self.url + path, timeout=10) as r:
            return json.loads(r.read())

    def post(self, path: str, body: bytes, token: bool = False) -> tuple[int, dict[str, Any]]:
        req = urllib.request.Request(self.url + path, data=body, method="POST",
                                     headers={"Content-Type": "application/json"})
        if token:
            req.add_header("Authorization", f"Bearer {TOKEN}")
        try:
            with urllib.request.urlopen(req, timeout=30) as r:
                return r.status, json.loads(r.read())
        except urllib.error.HTTPError as e:
            return e.code, json.loads(e.read() or b"{}")

    def wait_learner_idle(self, timeout: float) -> tuple[bool, float]:
        """Until the learner has taken in every logged row and owes no update.

        `pending_updates` alone reads 0 in the moment between a commit and the
        learner's next look, which once left it paying 1000 updates through
        the whole of figure 1.
        """
        t0 = time.monotonic()
        while time.monotonic() - t0 < timeout:
            st = self.get("/v1/learner")
            if st["pending_updates"] == 0 and st["learner_seq"] >= st["last_seq"]:
                return True, time.monotonic() - t0
            time.sleep(0.2)
        return False, time.monotonic() - t0


# -- request bodies --------------------------------------------------------------------


def write_bodies(workdir: Path) -> dict[str, Path]:
    import numpy as np
    import orjson

    from service.testing import pendulum_transitions
    from trainer.system import pendulum_spec

    rng = np.random.default_rng(20240611)
    out: dict[str, Path] = {}

    def states(n: int) -> np.ndarray:
        # States a controller at "Upright" can be in: |theta| < 0.35 (the monitor's guard
        # makes anything beyond it Fallen, so the service answers it out of domain, which
        # is a different, slower path: reasons per state).
        return np.stack([rng.uniform(-0.34, 0.34, n), rng.uniform(-2.0, 2.0, n)], 1).round(6)

    mask = [orjson.dumps({"state": s.tolist(), "location": "Upright"}) for s in states(2000)]
    out["mask"] = workdir / "mask.ndjson"
    out["mask"].write_bytes(b"\n".join(mask) + b"\n")
    masks = [orjson.dumps({"states": states(1024).tolist(), "location": "Upright"})
             for _ in range(16)]
    out["masks"] = workdir / "masks.ndjson"
    out["masks"].write_bytes(b"\n".join(masks) + b"\n")

    locations = pendulum_spec().monitor.locations

    def transitions(n: int, seed: int) -> bytes:
        t = pendulum_transitions(n, seed=seed)
        # A Transitions record (or, in trees before it, a dict of the same columns): the
        # script also measures older commits for before/after tables.
        t = t.columns() if hasattr(t, "columns") else t
        s = t["states"].astype(np.float64).round(6).tolist()
        s2 = t["next_states"].astype(np.float64).round(6).tolist()
        return orjson.dumps([
            {"state": s[i], "location": locations[int(t["locations"][i])],
             "action": int(t["actions"][i]), "next_state": s2[i],
             "next_location": locations[int(t["next_locations"][i])]} for i in range(n)])

    out["transitions"] = workdir / "transitions1000.ndjson"
    out["transitions"].write_bytes(b"\n".join(transitions(1000, k) for k in range(8)) + b"\n")
    out["transitions_small"] = workdir / "transitions100.ndjson"
    out["transitions_small"].write_bytes(
        b"\n".join(transitions(100, 100 + k) for k in range(16)) + b"\n")
    return out


def first_body(path: Path) -> bytes:
    with path.open("rb") as f:
        return f.readline().rstrip(b"\n")


# -- in-process figures ----------------------------------------------------------------


def _time_per_call(fn: Any, min_s: float) -> float:
    fn()
    n, t0 = 0, time.perf_counter()
    while True:
        fn()
        n += 1
        el = time.perf_counter() - t0
        if el >= min_s:
            return el / n


class NumpyFloor:
    """A figure-2 floor: `estimator.safety_values(states, "Upright")` on 1024 states.

    Timed like the HTTP runs (calls over a wall-clock window, mean not best), in windows
    that alternate with them, so both see the same machine.
    """

    def __init__(self, bodies: dict[str, Path], estimator: Any) -> None:
        import numpy as np
        import orjson

        self.est = estimator
        self.states = np.asarray(orjson.loads(first_body(bodies["masks"]))["states"],
                                 dtype=np.float64)
        self.calls, self.seconds = 0, 0.0
        self.per_round: list[float] = []

    def run(self, seconds: float, record: bool = True) -> float:
        est, st = self.est, self.states
        n, t0 = 0, time.perf_counter()
        while time.perf_counter() - t0 < seconds and n < MAX_REQUESTS:
            est.safety_values(st, "Upright")
            n += 1
        el = time.perf_counter() - t0
        if record:
            self.calls += n
            self.seconds += el
            self.per_round.append(n * st.shape[0] / el)
        return n * st.shape[0] / el

    def result(self) -> dict[str, Any]:
        per = self.seconds / max(self.calls, 1)
        return {"states_per_s": self.states.shape[0] / per, "us_per_batch": per * 1e6,
                "per_round": self.per_round}


def in_process_costs(bodies: dict[str, Path], min_s: float) -> list[tuple[str, float]]:
    """Server-side work per request, timed in this process (one thread): where time goes."""
    import numpy as np

    from service.engine import QueryEngine
    from service.queries import dumps
    from service.settings import Settings
    from service.validation import Validator
    from trainer import load_estimator

    est = load_estimator()
    limits = Settings.model_fields  # the service's defaults, as `serve` starts it
    v = Validator(est.spec, limits["max_batch"].default,
                  limits["max_transitions_per_batch"].default)
    eng = QueryEngine(est)
    b1, bm, bt = (first_body(bodies[k]) for k in ("mask", "masks", "transitions"))
    q1, qm = v.mask(b1), v.masks(bm)
    if hasattr(eng, "rows"):  # single queries answered n at a time (service.coalesce)
        p1 = eng.rows(q1.states, q1.locations, [-0.8])[0]
        q16 = (np.repeat(q1.states, 16, axis=0), q1.locations, [-0.8] * 16)
        answers = [("mask: QueryEngine.rows, one query",
                    lambda: eng.rows(q1.states, q1.locations, [-0.8])),
                   ("mask: QueryEngine.rows, 16 queries in one pass (per pass)",
                    lambda: eng.rows(*q16))]
    else:  # a tree from before the coalescing
        p1 = eng.one(q1.states, q1.locations, -0.8)
        answers = [("mask: QueryEngine.one", lambda: eng.one(q1.states, q1.locations, -0.8))]
    pm = eng.many(qm.states, qm.locations, -0.8)
    rows = [
        ("mask: Validator.mask (orjson + checks)", lambda: v.mask(b1)),
        *answers,
        ("mask: orjson dumps of the answer", lambda: dumps(p1)),
        ("masks 1024: Validator.masks (orjson + np.array)", lambda: v.masks(bm)),
        ("masks 1024: QueryEngine.many", lambda: eng.many(qm.states, qm.locations, -0.8)),
        ("masks 1024: orjson dumps of the answer", lambda: dumps(pm)),
        ("transitions 1000: Validator.transitions_json", lambda: v.transitions_json(bt, None)),
    ]
    if hasattr(est, "forward_checked"):  # the parts of the answer that issues 8 and 10 added
        bare = est.with_margin(0.0)
        domain = est.spec.domain
        for label, q in (("mask", q1), ("masks 1024", qm)):
            x = q.states.astype(np.float32)
            rows += [
                (f"{label}: of which the state-domain check", lambda q=q: domain.outside(
                    q.states, q.locations)),
                (f"{label}: of which the forward pass, served margin {est.margin:g} "
                 f"({1 + 2 * est.spec.n_state} rows per state)",
                 lambda q=q, x=x: est.forward_checked(x, q.locations)),
                (f"{label}: the same forward pass at margin 0 (1 row per state)",
                 lambda q=q, x=x: bare.forward_checked(x, q.locations)),
            ]
    return [(label, _time_per_call(fn, min_s) * 1e6) for label, fn in rows]


def learner_update_cost(min_s: float) -> float:
    """Microseconds per online update (batch 64), torch with one thread, in this process."""
    import torch

    from trainer.checkpoint import default_checkpoint_path, load_checkpoint
    from trainer.online import OnlineConfig, OnlineEstimator

    torch.set_num_threads(1)
    oe = OnlineEstimator(load_checkpoint(default_checkpoint_path()), OnlineConfig())
    return _time_per_call(lambda: oe.update(16), min_s) / 16 * 1e6


# -- the four figures ------------------------------------------------------------------


def alternate(b: Bench, pairs: list[tuple[str, dict[str, Any]]], rounds: int,
              duration: float, warmup: float, after_warmup: Any = None
              ) -> dict[str, list[Segment]]:
    """Run each (name, closed-loop kwargs) once per round, in turn; warm each up first.

    A `pause_learner: True` entry runs with the learner paused (and resumes it after).
    """

    def run(name: str, kw: dict[str, Any], **more: Any) -> Segment:
        kw = dict(kw)
        pause = kw.pop("pause_learner", False)
        if pause:
            b.post("/v1/learner", b'{"enabled": false}', token=True)
        try:
            return b.closed(name, **kw, **more)
        finally:
            if pause:
                b.post("/v1/learner", b'{"enabled": true}', token=True)

    for name, kw in pairs:
        if warmup > 0:
            run(name + " (warm-up)", kw, duration=warmup, record=False)
    if after_warmup is not None:
        after_warmup()
    out: dict[str, list[Segment]] = {name: [] for name, _ in pairs}
    for r in range(rounds):
        for name, kw in (pairs if r % 2 == 0 else pairs[::-1]):
            out[name].append(run(f"{name} [{r + 1}/{rounds}]", kw, duration=duration / rounds))
    return out


PAUSED = "POST /v1/transitions (1000), learner paused"


def pooled_rate(segs: list[Segment]) -> float:
    return sum(s.requests for s in segs) / sum(s.wall_s for s in segs)


def figure_mask(b: Bench, bodies: dict[str, Path], a: argparse.Namespace) -> dict[str, Any]:
    print("1. POST /v1/mask vs GET /health/live", flush=True)
    segs = alternate(b, [
        ("GET /health/live", {"route": "/health/live", "connections": a.connections}),
        ("POST /v1/mask", {"route": "/v1/mask", "method": "POST", "bodies": bodies["mask"],
                           "connections": a.connections}),
    ], a.rounds, a.duration, a.warmup)
    live, mask = segs["GET /health/live"], segs["POST /v1/mask"]
    per_round = [m.rate / f.rate for m, f in zip(mask, live, strict=True)]
    cpu_live = sum(s.server_us_per_req * s.requests for s in live) / sum(s.requests for s in live)
    cpu_mask = sum(s.server_us_per_req * s.requests for s in mask) / sum(s.requests for s in mask)
    return {"measured": pooled_rate(mask), "floor": pooled_rate(live),
            "per_round": per_round, "server_us_live": cpu_live, "server_us_mask": cpu_mask,
            "segments": live + mask}


def served_estimator(b: Bench) -> tuple[Any, str]:
    """What the server serves now, as an in-process estimator, and how it was obtained:
    a checkpoint of its current version (the file keeps the tighten-only floor where
    the version has one), or the bundled checkpoint where the server cannot write one."""
    from trainer import load_estimator
    from trainer.checkpoint import load_checkpoint
    from trainer.estimator import Estimator

    st, ans = b.post("/v1/checkpoints", json.dumps({"name": "bench-served",
                                                     "overwrite": True}).encode(), token=True)
    if st != 201:
        return load_estimator(), f"the bundled checkpoint (POST /v1/checkpoints answered {st})"
    est = load_checkpoint(b.workdir / "data" / ans["path"]).estimator()
    if getattr(est, "floor", None) is not None and b.get("/v1/model").get("floor") is None:
        # The version serves its network alone; the file keeps the base as the floor of
        # whatever is learned from it (at version 1 the network is the base itself).
        est = Estimator(est.spec, est.layers, est.activation, est.threshold, est.margin)
    nets, below = 1, getattr(est, "floor", None)  # trees before floors have no attribute
    while below is not None:
        nets, below = nets + 1, below.floor
    return est, f"version {ans['model_version']}, {nets} network(s) per state"


def figure_masks(b: Bench, bodies: dict[str, Path], a: argparse.Namespace,
                 rounds: int | None = None, when: str = "") -> dict[str, Any]:
    print(f"2. POST /v1/masks, 1024 states per request vs numpy in this process{when}",
          flush=True)
    served, what = served_estimator(b)
    print(f"  served: {what}", flush=True)
    floor = NumpyFloor(bodies, served)
    kw = {"route": "/v1/masks", "method": "POST", "bodies": bodies["masks"],
          "connections": a.batch_connections}
    if a.warmup > 0:
        floor.run(a.warmup, record=False)
        b.closed("POST /v1/masks (warm-up)", duration=a.warmup, record=False, **kw)
    segs = []
    rounds = rounds or a.rounds
    window = a.duration / a.rounds
    for r in range(rounds):
        if r % 2:
            segs.append(b.closed(f"POST /v1/masks (1024){when} [{r + 1}/{rounds}]",
                                 duration=window, **kw))
        rate = floor.run(min(window, 2.0))
        print(f"  numpy safety_values (1024) [{r + 1}/{rounds}]  {rate:,.0f} states/s",
              flush=True)
        if not r % 2:
            segs.append(b.closed(f"POST /v1/masks (1024){when} [{r + 1}/{rounds}]",
                                 duration=window, **kw))
    rate = pooled_rate(segs) * 1024
    us = sum(s.server_us_per_req * s.requests for s in segs) / sum(s.requests for s in segs)
    fl = floor.result()
    return {"measured": rate, "floor": fl["states_per_s"], "numpy": fl, "served": what,
            "server_us_per_batch": us, "segments": segs}


def figure_latency(b: Bench, bodies: dict[str, Path], a: argparse.Namespace
                   ) -> dict[str, Any]:
    import numpy as np

    rate = a.latency_rate
    post_rate = a.post_rate / 100.0  # batches of 100 transitions per second
    print(f"3. POST /v1/mask latency at {rate:.0f} q/s: idle vs learning "
          f"({a.post_rate:.0f} transitions/s posted in batches of 100)", flush=True)
    dur = a.latency_duration
    auth = {"Authorization": f"Bearer {TOKEN}"}
    results: dict[str, list[dict[str, Any]]] = {"idle": [], "learning": [], "ingest, paused": []}
    plan = [c for _ in range(a.rounds_latency) for c in ("idle", "learning")] + (
        ["ingest, paused"] if a.paused_check else [])
    if a.warmup > 0:
        b._reap(b.paced_client("/v1/mask", bodies["mask"], rate, a.warmup, 8), a.warmup + 60)
    for cond in plan:
        drained, waited = b.wait_learner_idle(a.drain_timeout)
        if cond == "ingest, paused":
            b.post("/v1/learner", b'{"enabled": false}', token=True)
        before = b.get("/v1/learner")
        s0, m0, t0 = _proc_cpu_s(b.server_pid), _machine_ticks(), time.perf_counter()
        th0 = _thread_cpu_s(b.server_pid)
        poster = None
        if cond != "idle":
            poster = b.paced_client("/v1/transitions", bodies["transitions_small"], post_rate,
                                    dur + 1.0, 2, auth)
            time.sleep(0.5)  # the learner has work before the first timed query
        q = b.paced_client("/v1/mask", bodies["mask"], rate, dur, 8)
        q_text, q_cpu = b._reap(q, dur + 60)
        mid = b.get("/v1/learner")
        wall = time.perf_counter() - t0
        s1, m1, th1 = _proc_cpu_s(b.server_pid), _machine_ticks(), _thread_cpu_s(b.server_pid)
        post = None
        if poster is not None:
            p_text, _ = b._reap(poster, dur + 60)
            post = json.loads(p_text.strip().splitlines()[-1])
        after = b.get("/v1/learner")
        if cond == "ingest, paused":
            b.post("/v1/learner", b'{"enabled": true}', token=True)
        r = json.loads(q_text.strip().splitlines()[-1])
        ncpu = os.cpu_count() or 1
        r.update(cond=cond, drained_before=drained, drain_wait_s=waited,
                 updates=mid["updates"] - before["updates"],
                 updates_per_s=(mid["updates"] - before["updates"]) / wall,
                 pending_end=mid["pending_updates"],
                 model_versions=mid["model_version"] - before["model_version"],
                 logged=after["transitions_logged"] - before["transitions_logged"],
                 posted_ok=(post or {}).get("statuses", {}).get("200", 0) * 100,
                 post_errors=(post or {}).get("errors", 0),
                 server_cores=(s1 - s0) / wall, client_cores=q_cpu / wall,
                 threads=thread_cores(th0, th1, b.names, wall),
                 machine_busy=(m1[1] - m0[1]) / max(m1[0] - m0[0], 1) * ncpu,
                 machine_steal=(m1[2] - m0[2]) / max(m1[0] - m0[0], 1) * ncpu)
        results[cond].append(r)
        print(f"  {cond:<16} p50 {r['p50_ms']:6.2f} ms  p99 {r['p99_ms']:6.2f} ms  "
              f"({r['requests']}/{r['scheduled']} answered, {r['errors']} errors)  "
              f"updates/s {r['updates_per_s']:6.0f}  logged {r['logged']}  "
              f"server {r['server_cores']:.2f} cores [{_threads(r['threads'])}]", flush=True)

    def pooled(cond: str) -> dict[str, Any]:
        rs = results[cond]
        if not rs:
            return {}
        lats = np.concatenate([np.asarray(r["latencies_ms"], dtype=float) for r in rs])
        serv = np.concatenate([np.asarray(r["service_latencies_ms"], dtype=float) for r in rs])
        return {"p50_ms": float(np.percentile(lats, 50)), "p99_ms": float(np.percentile(lats, 99)),
                "service_p50_ms": float(np.percentile(serv, 50)),
                "service_p99_ms": float(np.percentile(serv, 99)),
                "late_p99_ms": max(r["dispatch_late_p99_ms"] for r in rs),
                "late_max_ms": max(r["dispatch_late_max_ms"] for r in rs),
                "n": int(lats.size), "scheduled": sum(r["scheduled"] for r in rs),
                "errors": sum(r["errors"] for r in rs),
                "updates_per_s": float(np.mean([r["updates_per_s"] for r in rs])),
                "server_cores": float(np.mean([r["server_cores"] for r in rs])),
                "client_cores": float(np.mean([r["client_cores"] for r in rs])),
                "machine_busy": float(np.mean([r["machine_busy"] for r in rs])),
                "machine_steal": float(np.mean([r["machine_steal"] for r in rs])),
                "logged": sum(r["logged"] for r in rs),
                "model_versions": sum(r["model_versions"] for r in rs),
                "pending_end": max(r["pending_end"] for r in rs),
                "drained": all(r["drained_before"] for r in rs),
                "threads": {k: sum(r["threads"].get(k, 0.0) for r in rs) / len(rs)
                            for k in rs[0]["threads"]}}

    out = {cond: pooled(cond) for cond in results}
    for rs in results.values():
        for r in rs:
            r.pop("latencies_ms", None)
            r.pop("service_latencies_ms", None)
    out["rate"], out["post_rate"], out["runs"] = rate, a.post_rate, results
    return out


def figure_transitions(b: Bench, bodies: dict[str, Path], a: argparse.Namespace
                       ) -> dict[str, Any]:
    print("4. POST /v1/transitions, JSON arrays of 1000", flush=True)
    start: list[dict[str, Any]] = []
    auth = {"Authorization": f"Bearer {TOKEN}"}
    post = {"route": "/v1/transitions", "method": "POST", "bodies": bodies["transitions"],
            "headers": auth, "connections": a.post_connections}
    paused = [(PAUSED, {**post, "pause_learner": True})] if a.paused_check else []
    segs = alternate(b, [
        ("POST /v1/transitions (1000)", post),
        *paused,
        ("POST /health/live (same body)", {"route": "/health/live", "method": "POST",
                                           "bodies": bodies["transitions"],
                                           "connections": a.post_connections,
                                           "expect_status": 405}),
        ("GET /health/live", {"route": "/health/live", "connections": a.post_connections}),
    ], a.rounds, a.duration, a.warmup, after_warmup=lambda: start.append(b.get("/v1/learner")))
    before, after = start[0], b.get("/v1/learner")
    tr = segs["POST /v1/transitions (1000)"]
    us = sum(s.server_us_per_req * s.requests for s in tr) / sum(s.requests for s in tr)
    pz = segs.get(PAUSED, [])
    return {"measured": pooled_rate(tr) * 1000,
            "batch_rate": pooled_rate(tr),
            "floor_post": pooled_rate(segs["POST /health/live (same body)"]),
            "floor_live": pooled_rate(segs["GET /health/live"]),
            "logged": after["transitions_logged"] - before["transitions_logged"],
            "counted": sum(s.requests for s in tr + pz) * 1000,
            "paused_rate": pooled_rate(pz) * 1000 if pz else None,
            "paused_us_per_batch": sum(s.server_us_per_req * s.requests for s in pz)
            / sum(s.requests for s in pz) if pz else None,
            "learner_updates": after["updates"] - before["updates"],
            "server_us_per_batch": us,
            "segments": [s for v in segs.values() for s in v]}


# -- report ----------------------------------------------------------------------------


def load_now() -> str:
    """Load average and CPU pressure (share of time some task waited for a CPU)."""
    with open("/proc/loadavg") as f:
        text = "load average " + " ".join(f.read().split()[:3])
    with contextlib.suppress(OSError, IndexError), open("/proc/pressure/cpu") as f:
        some = dict(kv.split("=") for kv in f.readline().split()[1:4])
        text += f", CPU pressure (some) avg10 {some['avg10']}% avg60 {some['avg60']}%"
    return text


def machine_info() -> dict[str, str]:
    import numpy as np
    import torch

    model = "unknown"
    with contextlib.suppress(OSError), open("/proc/cpuinfo") as f:
        for line in f:
            if line.startswith("model name"):
                model = line.split(":", 1)[1].strip()
                break
    cpu_max = "n/a"
    with contextlib.suppress(OSError), open("/sys/fs/cgroup/cpu.max") as f:
        cpu_max = f.read().strip()
    load = load_now()
    wrk = shutil.which("wrk")
    wrk_v = "absent"
    if wrk:
        wrk_v = subprocess.run([wrk, "--version"], capture_output=True, text=True
                               ).stdout.splitlines()[0].split("[")[0].strip() or "present"
    uv = "absent"
    with contextlib.suppress(ImportError):
        import uvloop

        uv = uvloop.__version__
    return {"nproc": str(os.cpu_count()), "cpu": model, "cgroup cpu.max": cpu_max,
            "load at start": load, "python": platform.python_version(),
            "torch": torch.__version__, "numpy": np.__version__, "wrk": wrk_v,
            "uvloop (Python client)": uv, "kernel": platform.release()}


SHORT = {"MainThread": "main", "transition-log-writer": "writer", "online-learner": "learner",
         "AnyIO worker thread": "anyio"}


def _threads(th: dict[str, float]) -> str:
    return ", ".join(f"{SHORT.get(k, k)} {v:.2f}" for k, v in th.items()) or "-"


def _fmt(x: float | None, unit: str = "") -> str:
    if x is None:
        return "n/a"
    if abs(x) >= 1e5:
        s = f"{x:,.0f}"
    elif abs(x) >= 100:
        s = f"{x:.0f}"
    else:
        s = f"{x:.2f}"
    return s + unit


def summary_rows(res: dict[str, Any]) -> list[list[str]]:
    f1, f2, f3, f4 = res["mask"], res["masks"], res["latency"], res["transitions"]
    r1 = f1["measured"] / f1["floor"]
    r2 = f2["measured"] / f2["floor"]
    f2c = res.get("masks_learned", f2)
    idle, learn = f3["idle"], f3["learning"]
    r3 = learn["p99_ms"] / idle["p99_ms"]
    r3b = learn["p50_ms"] / idle["p50_ms"]
    r3c = learn["service_p99_ms"] / idle["service_p99_ms"]
    r4 = f4["batch_rate"] / f4["floor_post"]
    r4b = f4["batch_rate"] / f4["floor_live"]
    yes = {True: "yes", False: "**no**"}
    return [
        ["1. `POST /v1/mask` req/s vs `GET /health/live` req/s", _fmt(f1["measured"], " q/s"),
         _fmt(f1["floor"], " r/s"), f"{r1:.2f}", ">= 0.8", yes[r1 >= 0.8]],
        ["2. `POST /v1/masks` states/s (1024/request) vs numpy forward of what is served "
         "(1024) in-process",
         _fmt(f2["measured"], " states/s"), _fmt(f2["floor"], " states/s"), f"{r2:.3f}",
         ">= 1,000,000 states/s", yes[f2["measured"] >= 1e6]],
        ["2c. the same after learning, vs the numpy forward of what is served then",
         _fmt(f2c["measured"], " states/s"), _fmt(f2c["floor"], " states/s"),
         f"{f2c['measured'] / f2c['floor']:.3f}", "(info)", ""],
        [f"3. `POST /v1/mask` p99 at {f3['rate']:.0f} q/s, learner training vs idle",
         _fmt(learn["p99_ms"], " ms"), _fmt(idle["p99_ms"], " ms"), f"{r3:.2f}",
         "<= 1.5", yes[r3 <= 1.5]],
        ["3b. same, p50", _fmt(learn["p50_ms"], " ms"), _fmt(idle["p50_ms"], " ms"),
         f"{r3b:.2f}", "(info)", ""],
        ["3c. same, p99 from the send (client dispatch stalls left out)",
         _fmt(learn["service_p99_ms"], " ms"), _fmt(idle["service_p99_ms"], " ms"),
         f"{r3c:.2f}", "(info)", ""],
        ["4. `POST /v1/transitions` transitions/s (1000/request) vs same-size "
         "`POST /health/live` (405) req/s", _fmt(f4["measured"], " tr/s"),
         _fmt(f4["floor_post"], " r/s"), f"{r4:.2f} (req/req)", ">= 50,000 tr/s",
         yes[f4["measured"] >= 5e4]],
        ["4b. same batches/s vs `GET /health/live` req/s", _fmt(f4["batch_rate"], " r/s"),
         _fmt(f4["floor_live"], " r/s"), f"{r4b:.3f}", "(info)", ""],
    ]


def _table(header: list[str], rows: list[list[str]]) -> str:
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    lines += ["| " + " | ".join(r) + " |" for r in rows]
    return "\n".join(lines)


def print_summary(res: dict[str, Any]) -> None:
    rows = summary_rows(res)
    widths = [max(len(r[i]) for r in rows) for i in range(6)]
    print()
    for r in rows:
        print("  ".join(c.ljust(w) for c, w in zip(r, widths, strict=True)))


def _headline(res: dict[str, Any]) -> list[tuple[str, float, float]]:
    """(figure, measured, ratio to its floor) of figures 1-4, from a result or its --json."""
    f1, f2, f3, f4 = res["mask"], res["masks"], res["latency"], res["transitions"]
    return [
        ("1. `POST /v1/mask` q/s (ratio: to `GET /health/live`)", f1["measured"],
         f1["measured"] / f1["floor"]),
        ("1'. server CPU per mask query, us (ratio: `GET /health/live` us / this)",
         f1["server_us_mask"], f1["server_us_live"] / f1["server_us_mask"]),
        ("2. `POST /v1/masks` states/s (ratio: to the numpy forward)", f2["measured"],
         f2["measured"] / f2["floor"]),
        ("2'. server CPU per 1024-state batch, us", f2["server_us_per_batch"],
         1024e6 / f2["server_us_per_batch"] / f2["floor"]),
        ("2c. `POST /v1/masks` states/s after learning (ratio: to the forward of what is "
         "served then)", res.get("masks_learned", f2)["measured"],
         res.get("masks_learned", f2)["measured"] / res.get("masks_learned", f2)["floor"]),
        ("3. mask p99 ms while learning (ratio: to idle)", f3["learning"]["p99_ms"],
         f3["learning"]["p99_ms"] / f3["idle"]["p99_ms"]),
        ("4. `POST /v1/transitions` transitions/s (ratio: batches/s to same-size 405)",
         f4["measured"], f4["batch_rate"] / f4["floor_post"]),
    ]


def render_before_after(before: dict[str, Any], after: dict[str, Any], note: str) -> str:
    rows = [[name, _fmt(b), f"{rb:.3f}", _fmt(a), f"{ra:.3f}", f"{a / b:.2f}", f"{ra / rb:.2f}"]
            for (name, b, rb), (_, a, ra) in zip(_headline(before), _headline(after),
                                                 strict=True)]
    return "\n".join([
        "## Before / after", "",
        f"Before: the run of {before['date']}; after: this run. {note}".strip(), "",
        _table(["figure", "before", "before ratio", "after", "after ratio",
                "after / before", "ratio after / before"], rows), ""])


def render(res: dict[str, Any], args: argparse.Namespace, command: str) -> str:
    m = res["machine"]
    f1, f2, f3, f4 = res["mask"], res["masks"], res["latency"], res["transitions"]
    f2c = res.get("masks_learned", {"segments": []})
    segs: list[Segment] = f1["segments"] + f2["segments"] + f2c["segments"] + f4["segments"]
    client_bound = [s for s in segs if s.client_bound]
    server_bound = [s for s in segs if s.server_cores >= 0.9]
    seg_rows = [[s.name, s.client, str(s.connections), f"{s.requests}", f"{s.wall_s:.1f}",
                 _fmt(s.rate), _fmt(s.p50_ms), _fmt(s.p99_ms), f"{s.errors}/{s.bad_status}",
                 f"{s.server_cores:.2f}", _fmt(s.server_us_per_req), f"{s.client_cores:.2f}",
                 f"{s.machine_busy:.2f}", f"{s.machine_steal:.2f}", _threads(s.threads)]
                for s in segs]
    lat_rows = []
    for cond in ("idle", "learning", "ingest, paused"):
        p = f3.get(cond) or {}
        if not p:
            continue
        lat_rows.append([cond, f"{p['n']}/{p['scheduled']}", str(p["errors"]),
                         _fmt(p["p50_ms"]), _fmt(p["p99_ms"]), _fmt(p["service_p99_ms"]),
                         f"{_fmt(p['late_p99_ms'])} / {_fmt(p['late_max_ms'])}",
                         _fmt(p["updates_per_s"]),
                         str(p["model_versions"]), str(p["logged"]), str(p["pending_end"]),
                         f"{p['server_cores']:.2f}", f"{p['client_cores']:.2f}",
                         f"{p['machine_busy']:.2f}", f"{p['machine_steal']:.2f}",
                         _threads(p["threads"])])
    cost_rows = [[label, _fmt(us)] for label, us in res["in_process"]]
    cost_rows.append(["learner: one online update (batch 64, torch, 1 thread)",
                      _fmt(res["learner_update_us"])])
    per_round = ", ".join(f"{x:.2f}" for x in f1["per_round"])
    norm_rows = [
        ["1. requests per server core-second", _fmt(1e6 / f1["server_us_mask"], " q/s"),
         _fmt(1e6 / f1["server_us_live"], " r/s"),
         f"{f1['server_us_live'] / f1['server_us_mask']:.2f}", ">= 0.8"],
        ["2. states per server core-second", _fmt(1024e6 / f2["server_us_per_batch"]),
         _fmt(f2["floor"]), f"{1024e6 / f2['server_us_per_batch'] / f2['floor']:.3f}",
         ">= 1,000,000"],
        ["4. transitions per server core-second (learner on: its CPU counts)",
         _fmt(1000e6 / f4["server_us_per_batch"]), "", "", ">= 50,000"],
    ]
    if f4.get("paused_us_per_batch"):
        norm_rows.append(["4. same with the learner paused",
                          _fmt(1000e6 / f4["paused_us_per_batch"]), "", "", ">= 50,000"])
    learn, idle3 = f3["learning"], f3["idle"]
    idle_late, idle_late_max = idle3["late_p99_ms"] or 0.0, idle3["late_max_ms"] or 0.0
    idle_p99 = idle3["p99_ms"]

    def mean_threads(group: list[Segment]) -> dict[str, float]:
        keys = {k for g in group for k in g.threads}
        avg = {k: sum(g.threads.get(k, 0.0) for g in group) / len(group) for k in keys}
        return dict(sorted(avg.items(), key=lambda kv: -kv[1]))

    tr_threads = mean_threads([x for x in f4["segments"] if x.name.startswith(
        "POST /v1/transitions (1000) [")])
    pz_threads = mean_threads([x for x in f4["segments"] if x.name.startswith(PAUSED)]) \
        if f4.get("paused_rate") else {}
    paused_txt = (f" ({f4['paused_us_per_batch']:.0f} us with the learner paused, "
                  f"{f4['paused_rate']:,.0f} transitions/s)" if f4.get("paused_us_per_batch")
                  else "")
    cpu_ratio = f1["server_us_live"] / f1["server_us_mask"]
    text = f"""# Service benchmark: HTTP throughput and latency against floors on the same server

Written by `bench/bench_service.py` on {res["date"]}. Command:

```sh
{command}
```

## Machine

| | |
|---|---|
""" + "\n".join(f"| {k} | {v} |" for k, v in m.items()) + f"""

Server: `python -m service` (uvicorn, one process, default settings: `LOG_SYNCHRONOUS=FULL`,
`COMPUTE_THREADS=1`, learning on, 1 update per transition), bundled default checkpoint, a
fresh data dir in a temporary directory on the root file system, a write token, a free
loopback port. Load: {"`wrk -t1` (one thread, keep-alive)" if f1["segments"][0].client
                      .startswith("wrk") else "the script's asyncio client"} for figures
1, 2 and 4, the script's asyncio client (open loop, paced) for figure 3. Each figure
alternates the route with its floor in {args.rounds} round(s) of {args.duration / args.rounds:.1f} s
after a {args.warmup:.1f} s warm-up of each.

## Results

""" + _table(["figure", "measured", "floor", "ratio", "target", "met?"],
             summary_rows(res)) + """

When the machine is oversubscribed the server gets less than a core and every rate above
shrinks with it. Server CPU per request is the figure that depends least on that (it still
grows with cache and hyper-thread interference); the same figures per core-second of
the server process (all its threads):

""" + _table(["figure", "measured", "floor", "ratio", "target (for wall rates)"],
             norm_rows) + f"""

Ratio per round, figure 1: {per_round}. Server CPU per request (from `/proc/PID/stat`,
all threads): `GET /health/live` {f1["server_us_live"]:.0f} us, `POST /v1/mask`
{f1["server_us_mask"]:.0f} us, so a CPU-normalised figure-1 ratio of {cpu_ratio:.2f};
`POST /v1/masks` (1024) {f2["server_us_per_batch"]:.0f} us per batch
({f2["server_us_per_batch"] / 1024 * 1e3:.0f} ns/state); `POST /v1/transitions` (1000)
{f4["server_us_per_batch"]:.0f} us per batch{paused_txt}. Numpy floor of figure 2 (what the
server served: {f2.get("served", "the bundled checkpoint")}):
{res["numpy_floor"]["us_per_batch"]:.0f} us per 1024 states (mean over windows that alternate
with the HTTP runs; per window: {", ".join(f"{x:,.0f}" for x in res["numpy_floor"]["per_round"])}
states/s). After learning (row 2c; what was served then: {f2c.get("served", "-")}), the floor is
the forward of that version: {f2c["numpy"]["us_per_batch"] if "numpy" in f2c else float("nan"):.0f}
us per 1024 states.

Figure 4 check: the log grew by {f4["logged"]:,} transitions while the load generator counted
{f4["counted"]:,} acknowledged (the log holds more by the requests still in flight when a run
stops, up to one batch per connection per run; they are not counted); the learner made
{f4["learner_updates"]:,} updates meanwhile.

### Load runs (figures 1, 2, 4)

Columns: errors = socket errors / unexpected statuses; server = CPU cores the server
process used (all threads); client = CPU cores of the load generator (its rusage);
machine busy / steal = cores of the whole machine busy / stolen by the hypervisor over the
run (other tenants included).

""" + _table(["run", "client", "conns", "requests", "s", "req/s", "p50 ms", "p99 ms",
              "errors", "server cores", "server us/req", "client cores", "machine busy",
              "steal", "server threads (cores)"], seg_rows) + f"""

### Latency runs (figure 3)

Mask queries at {f3["rate"]:.0f} q/s over 8 connections (latency from the scheduled send
time, so a stalled server is not hidden by a stalled client), pooled over
{args.rounds_latency} round(s) of {args.latency_duration:.1f} s per condition. "learning": another
process posts {f3["post_rate"]:.0f} transitions/s (batches of 100, 2 connections) and the
learner pays 1 update per transition. "ingest, paused": the same posting with the learner
paused (`POST /v1/learner {{"enabled": false}}`), which separates the cost of ingest on the
event loop from the learner thread's. Before each run the script waits (at most
{args.drain_timeout:.0f} s) until `pending_updates` is 0.

""" + _table(["condition", "answered/scheduled", "errors", "p50 ms", "p99 ms",
              "p99 from send ms", "client late p99 / max ms", "updates/s",
              "versions", "logged", "pending at end", "server cores", "client cores",
              "machine busy", "steal", "server threads (cores)"], lat_rows) + """

### In-process costs (this process, one thread)

The server-side work of one request without HTTP, timed with the bench's own bodies:

""" + _table(["step", "us per call"], cost_rows) + f"""

## Notes

* The load generator shares the {m["nproc"]} cores with the server (and with whatever else
  runs on this shared machine: see the load average and the machine-busy/steal columns),
  so absolute numbers are lower bounds of what the server does with its cores to itself.
  The ratios compare routes under the same conditions, alternating, which cancels part of
  that; when the machine is busy (CPU pressure above) repeated runs still move them a lot,
  so read the per-round ratios and the CPU-normalised table with them.
* The server is one uvicorn process: its event loop is one thread (the GIL), plus the
  log writer and learner threads. Runs where it used >= 0.9 cores are server-bound:
  {len(server_bound)} of {len(segs)}. A single-threaded load generator can use at most one
  core; runs where it used >= 0.9 of that are client-bound, and their rate says more about
  the client than the server: {", ".join(s.name for s in client_bound) or "none"}.
  For the Python client, `--client-procs N` spreads the connections over N processes.
* Figure 1's floor, `GET /health/live`, still goes through FastAPI's full request handler
  and the pydantic response model, while `/v1/mask` is the small mask app mounted ahead
  of the router (`service.routes.mask`; same metrics and body-limit middleware), so
  the floor is not an empty handler. The server-CPU-per-request ratio is the
  client-independent version of this figure.
* Figure 2 compares a request (orjson parse, numpy conversion and checks, the engine's
  forward pass plus mask/fallback/mean, orjson of the columns, HTTP) against the bare forward
  pass in this process: the ratio is the fraction of the server's time that is the model.
* Figure 3: in the "learning" condition the learner made {learn["updates_per_s"]:.0f}
  updates/s against {f3["post_rate"]:.0f} transitions/s owed
  ({"busy the whole run" if learn["pending_end"] > 0 else "it kept up, so it idled at times"}:
  {learn["pending_end"]} updates pending at the end of the last run), on its own thread
  ({_threads(learn["threads"])} cores). Latency there includes the learner thread's share
  of the GIL and of the cores, and the transition posts that the event loop parses (pydantic
  validation of each batch runs on the loop); "ingest, paused" keeps the posts and drops the
  learner. The "client late" column is how late the paced client itself sent (p99 / max):
  idle {idle_late:.1f} / {idle_late_max:.1f} ms against an idle p99 of {idle_p99:.1f} ms.
  Where the two are alike, the tail is the load generator being descheduled on the busy
  machine, not the server; the "p99 from send" row (3c) leaves the dispatch delay out and
  shows the server's side better, though a request waiting behind a stalled one still counts.
* Figure 4 uses the default `LOG_SYNCHRONOUS=FULL`: every group commit is fsynced on the
  root file system of this machine (a virtual disk), and the learner trains throughout
  (each transition owes an update, capped by `MAX_PENDING_UPDATES`). Server threads
  (cores) while posting: {_threads(tr_threads)}; with the learner paused:
  {_threads(pz_threads) if pz_threads else "not measured"}; together
  {sum(tr_threads.values()):.2f} cores. Python threads run one at a time (the GIL) outside
  SQLite's and numpy's C code, so ingest cannot use much more than one core however many
  there are: the event loop (HTTP, pydantic validation), the log writer (building and
  binding the rows of `executemany`) and the learner, which reads every committed row back
  from SQLite into its buffers even while paused, take turns. The floor runs of this figure
  share the server with the learner too, which pays the updates the posts left owed. The
  floor posts the same bodies to `POST /health/live`, which answers 405 without the app reading
  the body (uvicorn still receives and parses the bytes); `GET /health/live` is the second
  floor.
"""
    return text


# -- main ------------------------------------------------------------------------------


def parse_args(argv: list[str] | None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--quick", action="store_true", help="about 2 s per run, one round")
    p.add_argument("--duration", type=float, default=None,
                   help="seconds per route and figure, split over the rounds (default 12)")
    p.add_argument("--rounds", type=int, default=None,
                   help="alternations of route and floor (default 6; quick 1)")
    p.add_argument("--warmup", type=float, default=None, help="seconds (default 1; quick 0.5)")
    p.add_argument("--latency-duration", type=float, default=None,
                   help="seconds per figure-3 run (default 5; quick 2)")
    p.add_argument("--rounds-latency", type=int, default=None,
                   help="idle/learning pairs in figure 3 (default 3; quick 1)")
    p.add_argument("--latency-rate", type=float, default=500.0,
                   help="mask queries/s in figure 3 (open loop)")
    p.add_argument("--post-rate", type=float, default=2000.0,
                   help="transitions/s posted during figure 3 (batches of 100)")
    p.add_argument("--no-paused-check", dest="paused_check", action="store_false",
                   help="skip the learner-paused diagnostic runs (figures 3 and 4)")
    p.add_argument("--drain-timeout", type=float, default=30.0,
                   help="most seconds to wait for the learner to pay pending updates")
    p.add_argument("--connections", type=int, default=16, help="figure 1 connections")
    p.add_argument("--batch-connections", type=int, default=4, help="figure 2 connections")
    p.add_argument("--post-connections", type=int, default=8, help="figure 4 connections")
    p.add_argument("--client", choices=("auto", "wrk", "python"), default="auto",
                   help="load generator for figures 1, 2, 4 (auto: wrk if installed)")
    p.add_argument("--client-procs", type=int, default=1,
                   help="processes of the Python client (when wrk is not used)")
    p.add_argument("--no-write", dest="write", action="store_false",
                   help=f"print only, do not write {DOC.relative_to(ROOT)}")
    p.add_argument("--json", type=Path, default=None, help="also write raw results here")
    p.add_argument("--before", type=Path, default=None,
                   help="--json of an earlier run: the doc gets a before/after table")
    p.add_argument("--before-note", default="", help="a sentence for the before/after table")
    a = p.parse_args(argv)
    quick = a.quick
    # Six 2-second rounds: on this shared machine one round's ratio ranged 0.6-1.3.
    a.duration = a.duration or (2.0 if quick else 12.0)
    a.rounds = a.rounds or (1 if quick else 6)
    a.warmup = a.warmup if a.warmup is not None else (0.5 if quick else 1.0)
    a.latency_duration = a.latency_duration or (2.0 if quick else 5.0)
    a.rounds_latency = a.rounds_latency or (1 if quick else 3)
    if quick:
        a.drain_timeout = min(a.drain_timeout, 10.0)
    return a


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    command = ("python bench/bench_service.py " + shlex.join(argv if argv is not None
                                                              else sys.argv[1:])).strip()
    from service.threads import limit_compute_threads, set_env_defaults

    set_env_defaults()  # the numpy floor runs with one BLAS thread, as the server does
    limit_compute_threads(1)
    from service.testing import ServerProcess
    from trainer.checkpoint import default_checkpoint_path

    res: dict[str, Any] = {"date": dt.datetime.now().astimezone().isoformat(timespec="seconds"),
                           "machine": machine_info()}
    print("machine: " + ", ".join(f"{k} {v}" for k, v in res["machine"].items()), flush=True)
    with tempfile.TemporaryDirectory(prefix="bench-service-") as tmp:
        work = Path(tmp)
        bodies = write_bodies(work)
        costs_s = 0.2 if args.quick else 0.5
        res["in_process"] = in_process_costs(bodies, costs_s)
        res["learner_update_us"] = learner_update_cost(costs_s)
        server = ServerProcess(default_checkpoint_path(), work / "data",
                               env={"SAFETY_ESTIMATOR_WRITE_TOKEN": TOKEN},
                               log_path=work / "server.log")
        server.start()
        try:
            assert server.proc is not None
            b = Bench(args, server.url, server.port, server.proc.pid, work)
            print(f"server pid {server.proc.pid} at {server.url}; load generator: "
                  f"{'wrk' if b.wrk else 'python'}", flush=True)
            # Sanity: every route answers what the benchmark expects before it is timed.
            st, ans = b.post("/v1/mask", first_body(bodies["mask"]))
            assert st == 200 and "mask" in ans, (st, ans)
            st, ans = b.post("/v1/masks", first_body(bodies["masks"]))
            assert st == 200 and ans["count"] == 1024, (st, ans)
            # Figures 1 and 2 on the bundled checkpoint as loaded (one network: the same
            # work in every tree), then the learner's first versions (under a floor).
            res["mask"] = figure_mask(b, bodies, args)
            res["masks"] = figure_masks(b, bodies, args)
            res["numpy_floor"] = res["masks"]["numpy"]
            st, ans = b.post("/v1/transitions", first_body(bodies["transitions"]), token=True)
            assert st == 200 and ans["count"] == 1000, (st, ans)
            b.wait_learner_idle(args.drain_timeout)  # the 1000 updates this batch owes
            res["masks_learned"] = figure_masks(b, bodies, args, rounds=2,
                                                when=" (after learning)")
            res["latency"] = figure_latency(b, bodies, args)
            res["transitions"] = figure_transitions(b, bodies, args)
        except BaseException:
            print("server log (tail):\n" + server.log(), file=sys.stderr)
            raise
        finally:
            server.stop()
    res["machine"]["load at end"] = load_now()
    print_summary(res)
    if args.json:
        args.json.write_text(json.dumps(res, default=lambda o: asdict(o) if isinstance(
            o, Segment) else str(o), indent=1))
    if args.write:
        text = render(res, args, command)
        if args.before is not None:
            before = json.loads(args.before.read_text())
            text += "\n" + render_before_after(before, res, args.before_note)
        DOC.write_text(text)
        print(f"\nwrote {DOC.relative_to(ROOT)}")
    return 0


if __name__ == "__main__":
    if len(sys.argv) >= 3 and sys.argv[1] == "_client":
        client_main(sys.argv[2])
    else:
        sys.exit(main())
