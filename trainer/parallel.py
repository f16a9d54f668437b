"""Split one batched run over worker processes, one per core.

Inside a process, all members are one batched computation (trainer/loop.py).
A 2-core machine runs two such batches side by side: the members are dealt
round-robin over the workers (so each holds a mix of variants and seeds),
each worker is a fresh Python process (`worker_main`) with a single
torch thread, and results come back as files (JSON for records, safetensors
for weights and replay cores): no pickle crosses the process boundary.

Every worker runs the run's own configuration: a member's draws come from its
own generator, seeded by (`cfg.seed`, its seed) (`trainer.rng`), so a member
trains bit for bit as it does alone or in one process, whatever the number of
workers and however the members are dealt.
"""

from __future__ import annotations

import contextlib
import gc
import json
import os
import signal
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable, Sequence
from dataclasses import asdict, replace
from pathlib import Path
from typing import Any

import numpy as np
from safetensors.numpy import load_file, save_file

from trainer.checkpoint import ReplayCore, write_whole
from trainer.envs.pendulum import PendulumParams
from trainer.loop import EpisodeRecord, Layers, Member, TrainConfig, TrainResult, train
from trainer.registry import System, load_system
from trainer.stopping import TERMINATED, Stopping, exit_status
from trainer.system import SystemSpec, pendulum_spec
from trainer.transitions import NAMES, Transitions


def config_from_json(doc: dict[str, Any]) -> TrainConfig:
    doc = dict(doc)
    doc["pendulum"] = PendulumParams(**doc["pendulum"])
    for key in ("dqn_hidden", "est_hidden"):
        doc[key] = tuple(doc[key])
    return TrainConfig(**doc)


def _layers_to(prefix: str, layers: Layers, out: dict[str, np.ndarray]) -> None:
    for i, (w, b) in enumerate(layers):
        out[f"{prefix}.{i}.w"] = np.ascontiguousarray(w)
        out[f"{prefix}.{i}.b"] = np.ascontiguousarray(b)


def _layers_from(prefix: str, tensors: dict[str, np.ndarray]) -> Layers:
    layers = []
    i = 0
    while f"{prefix}.{i}.w" in tensors:
        layers.append((tensors[f"{prefix}.{i}.w"], tensors[f"{prefix}.{i}.b"]))
        i += 1
    return layers


def save_result(result: TrainResult, folder: Path) -> None:
    """Write a TrainResult as records.json + arrays.safetensors."""
    tensors: dict[str, np.ndarray] = {}
    for (k, ep), layers in result.snapshots.items():
        _layers_to(f"snap.{k}.{ep}", layers, tensors)
    for k, layers in enumerate(result.final_layers):
        _layers_to(f"final.{k}", layers, tensors)
    for k, layers in enumerate(result.controller_layers):
        _layers_to(f"ctrl.{k}", layers, tensors)
    tensors["trained_ranges"] = np.ascontiguousarray(result.trained_ranges)
    for k, core in enumerate(result.replay_cores):
        for group, items in (("safe", core.safe), ("unsafe", core.unsafe)):
            for f, a in items.stored().columns().items():
                tensors[f"core.{k}.{group}.{f}"] = a
    save_file(tensors, str(folder / "arrays.safetensors"))
    doc = {
        "config": result.config.to_json(),
        "members": [asdict(m) for m in result.members],
        "records": [asdict(r) for r in result.records],
        "snapshots": sorted([k, ep] for k, ep in result.snapshots),
        "steps": result.steps, "wall_s": result.wall_s, "updates": result.updates,
        "partial_steps": result.partial_steps, "stopped": result.stopped,
    }
    # Last, and whole or not at all: a folder with records.json holds a whole result (a
    # worker killed while it saved leaves none, `train_parallel`).
    write_whole(folder / RESULT, json.dumps(doc).encode())


def load_result(folder: Path, spec: SystemSpec | None = None) -> TrainResult:
    """A worker's result; `spec` is its system's (None: the pendulum)."""
    doc = json.loads((folder / RESULT).read_text())
    tensors = load_file(str(folder / "arrays.safetensors"))
    members = [Member(**m) for m in doc["members"]]
    cores = [
        ReplayCore(**{
            g: Transitions.from_columns({f: tensors[f"core.{k}.{g}.{f}"] for f in NAMES})
            for g in ("safe", "unsafe")
        })
        for k in range(len(members))
    ]
    return TrainResult(
        config=config_from_json(doc["config"]),
        members=members,
        spec=spec or pendulum_spec(),
        records=[EpisodeRecord(**r) for r in doc["records"]],
        snapshots={(k, ep): _layers_from(f"snap.{k}.{ep}", tensors) for k, ep in doc["snapshots"]},
        final_layers=[_layers_from(f"final.{k}", tensors) for k in range(len(members))],
        replay_cores=cores,
        controller_layers=[_layers_from(f"ctrl.{k}", tensors) for k in range(len(members))],
        trained_ranges=tensors["trained_ranges"],
        steps=doc["steps"], wall_s=doc["wall_s"], updates=doc["updates"],
        partial_steps=doc["partial_steps"], stopped=doc["stopped"],
    )


def merge_results(parts: Sequence[TrainResult], order: Sequence[Sequence[int]],
                  wall_s: float) -> TrainResult:
    """Reassemble worker results; order[w] lists the global member index of worker w's members."""
    n = sum(len(o) for o in order)
    members: list[Member | None] = [None] * n
    final: list[Layers | None] = [None] * n
    cores: list[ReplayCore | None] = [None] * n
    ctrls: list[Layers | None] = [None] * n
    partial = [0] * n
    ranges = np.zeros((n, *parts[0].trained_ranges.shape[1:]))
    records: list[EpisodeRecord] = []
    snapshots: dict[tuple[int, int], Layers] = {}
    for part, idx in zip(parts, order, strict=True):
        for local, k in enumerate(idx):
            members[k] = part.members[local]
            final[k] = part.final_layers[local]
            cores[k] = part.replay_cores[local]
            ctrls[k] = part.controller_layers[local]
            ranges[k] = part.trained_ranges[local]
            partial[k] = part.partial_steps[local]
        records += [replace(r, member=idx[r.member]) for r in part.records]
        snapshots.update({(idx[k], ep): v for (k, ep), v in part.snapshots.items()})
    records.sort(key=lambda r: (r.member, r.episode))
    return TrainResult(
        config=parts[0].config, members=members, spec=parts[0].spec,  # type: ignore[arg-type]
        records=records, snapshots=snapshots, final_layers=final,  # type: ignore[arg-type]
        replay_cores=cores, controller_layers=ctrls,  # type: ignore[arg-type]
        trained_ranges=ranges, steps=max(p.steps for p in parts), wall_s=wall_s,
        updates=max(p.updates for p in parts), partial_steps=partial,
        stopped=any(p.stopped for p in parts),
    )


def train_parallel(
    cfg: TrainConfig,
    members: Sequence[Member],
    snapshot_episodes: Sequence[int] = (),
    workers: int | None = None,
    progress: Callable[[int, int], None] | None = None,
    system: System | None = None,
    stop: Callable[[], bool] | None = None,
) -> TrainResult:
    """`train` with the members spread over `workers` processes (default: one per core).

    `system` (None: the pendulum) must come from `load_system`, so that each worker
    can load it again by its `ref`.
    `stop`: asked twice a second; once True, every worker is asked to stop between two
    steps (SIGTERM, which a worker takes so), and what they learned comes back as a
    result with `stopped` set, as `train`'s does. A worker stopped so by anyone else (a
    batch system's SIGTERM to every process of the job) stops the others too: its members
    cannot finish. A worker that ends without a result during a stop loses its members
    alone (the result holds the others, in their order); with none left, WorkerFailed.
    An exception here (a second Ctrl-C: `trainer.stopping.Stopping`) kills the workers at
    once.
    """
    members = list(members)
    workers = max(1, min(workers or os.cpu_count() or 1, len(members)))
    if system is not None and system.ref is None:
        raise ValueError("train_parallel needs a system loaded by name or path")
    if workers == 1:
        return train(cfg, members, snapshot_episodes, progress, system=system, stop=stop)
    order = [list(range(w, len(members), workers)) for w in range(workers)]
    t0 = time.perf_counter()
    with tempfile.TemporaryDirectory(prefix="safety-estimator-") as tmp:
        folders = [Path(tmp) / f"w{w}" for w in range(workers)]
        procs: list[subprocess.Popen[bytes]] = []
        asked: set[int] = set()
        killed: set[int] = set()
        stopping = False
        try:  # from the first start: an interrupt while the others start stops it too
            for w, idx in enumerate(order):
                folders[w].mkdir()
                job = {
                    "config": cfg.to_json(),
                    "members": [asdict(members[k]) for k in idx],
                    "snapshot_episodes": list(snapshot_episodes),
                    "system": None if system is None else system.ref,
                }
                (folders[w] / "job.json").write_text(json.dumps(job))
                env = dict(os.environ, OMP_NUM_THREADS="1", MKL_NUM_THREADS="1")
                # Its stderr to a file: a full pipe would block it.
                with open(folders[w] / "stderr.txt", "wb") as err:
                    procs.append(subprocess.Popen(
                        [sys.executable, "-c", _WORKER_MAIN, str(folders[w])], env=env,
                        stdout=subprocess.DEVNULL, stderr=err,
                    ))
            # Until all are done, or one failed: the others' work is then of no use.
            while None in (codes := [p.poll() for p in procs]):
                stopping = stopping or (stop is not None and stop()) or TERMINATED in codes
                if any(codes) and not stopping:
                    break
                if stopping:
                    for w, p in enumerate(procs):
                        # Once it takes SIGTERM as a stop (READY); before, in its imports,
                        # SIGTERM would end it with nothing saved: it is asked a moment later.
                        if w not in asked and codes[w] is None and (folders[w] / READY).exists():
                            p.terminate()
                            asked.add(w)
                # Back as soon as the first running worker ends, or after half a second
                # to look at the others (one that failed stops the rest).
                with contextlib.suppress(subprocess.TimeoutExpired):
                    procs[codes.index(None)].wait(timeout=0.5)
                if progress is not None:
                    done = [_progress_of(f) for f in folders]
                    progress(min(done), cfg.episodes)
        finally:  # also on an interrupt (a second Ctrl-C): no worker goes on training for
            # nobody. Killed: a SIGTERM would ask it to stop between two steps and save.
            for w, p in enumerate(procs):
                if p.poll() is None:
                    p.kill()
                    killed.add(w)
            for p in procs:
                p.wait()
        stopping = stopping or TERMINATED in (p.returncode for p in procs)
        kept = [w for w in range(workers) if (folders[w] / RESULT).is_file()
                and (procs[w].returncode == 0 or stopping)]
        failed = [w for w in range(workers) if w not in kept]
        # During a stop, each worker without a result is said with how it failed: the
        # stop is what the user asked for, the failures are what it could not keep.
        lost = [f"worker {w} ({_how_it_failed(folders[w], procs[w].returncode)})"
                for w in failed] if stopping else []
        if failed and (not stopping or not kept):
            w = next((w for w in failed if w not in killed), failed[0])  # the one that failed
            told = folders[w] / USER_ERROR
            problem = told.read_text(errors="replace") if told.is_file() else None
            err = (folders[w] / "stderr.txt").read_text(errors="replace")[-4000:]
            raise WorkerFailed(f"training worker {w} failed (exit {procs[w].returncode}):\n"
                               f"{err}", problem, lost if stopping else None)
        parts = [load_result(folders[w], None if system is None else system.spec)
                 for w in kept]
    # The members of the workers that left a result, in the order they were given.
    rank = {k: i for i, k in enumerate(sorted(k for w in kept for k in order[w]))}
    result = merge_results(parts, [[rank[k] for k in order[w]] for w in kept],
                           time.perf_counter() - t0)
    result.config = cfg
    result.stopped = result.stopped or len(kept) < workers
    result.lost = lost
    return result


RESULT = "records.json"
"""A worker's result file, written last (`save_result`): a folder holds a result with it."""
READY = "ready"
"""Made by a worker once it takes SIGTERM as a request to stop between two steps."""


USER_ERROR = "error.txt"
"""Where a worker writes its ValueError (a user's env or system that failed): the parent's
`WorkerFailed.problem`."""


class WorkerFailed(RuntimeError):
    """A training worker failed; its stderr is in the message. `problem`: its ValueError's
    text where it raised one (the env, the system: what the user can mend), for a command
    to say in one line as `train` in one process does; None for anything else. `lost`:
    where it came during a stop, every worker as `TrainResult.lost` says it (none left a
    result); None otherwise."""

    def __init__(self, message: str, problem: str | None = None,
                 lost: list[str] | None = None) -> None:
        super().__init__(message)
        self.problem = problem
        self.lost = lost


def _how_it_failed(folder: Path, code: int) -> str:
    """How a worker that left no result ended, in a few words: its ValueError (the env, a
    hook: `USER_ERROR`), the signal that killed it, or its exit status and the last line
    of its stderr (an exception's name and text)."""
    told = folder / USER_ERROR
    if told.is_file():
        return told.read_text(errors="replace").strip()
    if code < 0:
        return f"killed by {signal.Signals(-code).name}"
    last = next((line.strip() for line in reversed(
        (folder / "stderr.txt").read_text(errors="replace").splitlines()) if line.strip()), "")
    return f"exit {code}" + (f": {last[:300]}" if last else "")


def _progress_of(folder: Path) -> int:
    try:
        return int((folder / "progress").read_text() or 0)
    except (OSError, ValueError):
        return 0


def _worker(folder: Path, asked_early: Sequence[int] = ()) -> None:
    import torch

    torch.set_num_threads(1)
    job = json.loads((folder / "job.json").read_text())
    parent = os.getppid()

    def report(done: int, total: int) -> None:
        # A parent killed outright (SIGKILL, or SIGTERM where nothing handles it) cannot
        # stop its workers: each stops by itself once it finds itself orphaned.
        if os.getppid() != parent:
            raise SystemExit("the process that started this training worker is gone")
        (folder / "progress").write_text(str(done))

    # SIGTERM (the parent's request, or a batch system's to the whole job) stops the
    # training between two steps, and its result is saved as far as it got; a second one
    # is the same request (the parent kills outright, `train_parallel`). Through the save:
    # a SIGTERM then must not cut the files.
    with Stopping(None, (signal.SIGTERM,), again_at_once=False) as stopping:
        if asked_early:  # one that came during the imports (`_WORKER_MAIN`) is kept
            stopping.signal = signal.SIGTERM
        (folder / READY).touch()
        try:
            system = load_system(job["system"]) if job.get("system") else None
            result = train(config_from_json(job["config"]),
                           [Member(**m) for m in job["members"]], job["snapshot_episodes"],
                           report, system=system, stop=stopping.requested)
        except ValueError as e:  # the env or system failed (`env_errors`): the parent says it
            (folder / USER_ERROR).write_text(str(e))
            raise
        save_result(result, folder)
    if result.stopped:  # told apart from a finished worker by its exit status, as a command
        raise SystemExit(exit_status(signal.SIGTERM))


_WORKER_MAIN = ("import signal; signal.signal(signal.SIGINT, signal.SIG_IGN); "
                "early = []; signal.signal(signal.SIGTERM, lambda s, f: early.append(s)); "
                "import gc; gc.disable(); from trainer.parallel import worker_main; "
                "worker_main(early)")
"""A worker's command line (`python -c` this, then its folder). SIGINT is ignored from the
first line, imports included: a terminal's Ctrl-C reaches every process of its foreground
job, and the parent, which asks its workers to stop (SIGTERM) or kills them, decides what
it does to them. A SIGTERM is noted from the first line too (`early`, the stop `_worker`
then starts with): `timeout` and batch systems send theirs to every process of the job,
and one during the seconds of the imports ended the worker with nothing saved. The
collector is off while torch and the trainer are imported (`worker_main`)."""


def worker_main(asked_early: Sequence[int] = ()) -> None:
    """A training worker's process: `_worker` on the folder given as its one argument
    (`asked_early`: the SIGTERMs `_WORKER_MAIN` noted before `_worker` took them).

    `train_parallel` starts it with the cyclic collector off (`_WORKER_MAIN`): importing
    torch and the trainer sets off full collections of a growing heap that find next to
    nothing. It is on again for the training. At the end the heap is frozen: the parent
    waits for this process to end before it reads its files, and an interpreter's exit
    collects the whole heap, which with torch imported is most of a second. Frozen, the
    heap is only freed."""
    gc.enable()
    try:
        _worker(Path(sys.argv[1]), asked_early)
    finally:
        gc.freeze()


if __name__ == "__main__":  # `python -m trainer.parallel FOLDER` runs one worker by hand
    worker_main()
