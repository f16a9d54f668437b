"""Split one batched run over worker processes, one per core.

Inside a process, all members are one batched computation (trainer/loop.py).
A 2-core machine runs two such batches side by side: the members are dealt
round-robin over the workers (so each holds a mix of variants and seeds),
each worker is a fresh Python process (`worker_main`) with a single
torch thread, and results come back as files (JSON for records, safetensors
for weights and replay cores): no pickle crosses the process boundary.

Worker w uses generator seed `cfg.seed + w`; a run is reproducible for the
same configuration, member list and number of workers.
"""

from __future__ import annotations

import contextlib
import gc
import json
import os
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

from trainer.checkpoint import ReplayCore
from trainer.envs.pendulum import PendulumParams
from trainer.loop import EpisodeRecord, Layers, Member, TrainConfig, TrainResult, train
from trainer.registry import System, load_system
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
    }
    (folder / "records.json").write_text(json.dumps(doc))


def load_result(folder: Path, spec: SystemSpec | None = None) -> TrainResult:
    """A worker's result; `spec` is its system's (None: the pendulum)."""
    doc = json.loads((folder / "records.json").read_text())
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
    )


def merge_results(parts: Sequence[TrainResult], order: Sequence[Sequence[int]],
                  wall_s: float) -> TrainResult:
    """Reassemble worker results; order[w] lists the global member index of worker w's members."""
    n = sum(len(o) for o in order)
    members: list[Member | None] = [None] * n
    final: list[Layers | None] = [None] * n
    cores: list[ReplayCore | None] = [None] * n
    ctrls: list[Layers | None] = [None] * n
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
        records += [replace(r, member=idx[r.member]) for r in part.records]
        snapshots.update({(idx[k], ep): v for (k, ep), v in part.snapshots.items()})
    records.sort(key=lambda r: (r.member, r.episode))
    return TrainResult(
        config=parts[0].config, members=members, spec=parts[0].spec,  # type: ignore[arg-type]
        records=records, snapshots=snapshots, final_layers=final,  # type: ignore[arg-type]
        replay_cores=cores, controller_layers=ctrls,  # type: ignore[arg-type]
        trained_ranges=ranges, steps=max(p.steps for p in parts), wall_s=wall_s,
        updates=max(p.updates for p in parts),
    )


def train_parallel(
    cfg: TrainConfig,
    members: Sequence[Member],
    snapshot_episodes: Sequence[int] = (),
    workers: int | None = None,
    progress: Callable[[int, int], None] | None = None,
    system: System | None = None,
) -> TrainResult:
    """`train` with the members spread over `workers` processes (default: one per core).

    `system` (None: the pendulum) must come from `load_system`, so that each worker
    can load it again by its `ref`.
    """
    members = list(members)
    workers = max(1, min(workers or os.cpu_count() or 1, len(members)))
    if system is not None and system.ref is None:
        raise ValueError("train_parallel needs a system loaded by name or path")
    if workers == 1:
        return train(cfg, members, snapshot_episodes, progress, system=system)
    order = [list(range(w, len(members), workers)) for w in range(workers)]
    t0 = time.perf_counter()
    with tempfile.TemporaryDirectory(prefix="safety-estimator-") as tmp:
        procs: list[subprocess.Popen[bytes]] = []
        failed: list[int] = []
        try:  # from the first start: an interrupt while the others start stops it too
            for w, idx in enumerate(order):
                folder = Path(tmp) / f"w{w}"
                folder.mkdir()
                job = {
                    "config": replace(cfg, seed=cfg.seed + w).to_json(),
                    "members": [asdict(members[k]) for k in idx],
                    "snapshot_episodes": list(snapshot_episodes),
                    "system": None if system is None else system.ref,
                }
                (folder / "job.json").write_text(json.dumps(job))
                env = dict(os.environ, OMP_NUM_THREADS="1", MKL_NUM_THREADS="1")
                with open(folder / "stderr.txt", "wb") as err:  # a file: a full pipe would block
                    procs.append(subprocess.Popen(
                        [sys.executable, "-c", _WORKER_MAIN, str(folder)], env=env,
                        stdout=subprocess.DEVNULL, stderr=err,
                    ))
            # Until all are done, or one failed: the others' work is then of no use.
            while None in (codes := [p.poll() for p in procs]) and not any(codes):
                # Back as soon as the first running worker ends, or after half a second
                # to look at the others (one that failed stops the rest).
                with contextlib.suppress(subprocess.TimeoutExpired):
                    procs[codes.index(None)].wait(timeout=0.5)
                if progress is not None:
                    done = [_progress_of(Path(tmp) / f"w{w}") for w in range(workers)]
                    progress(min(done), cfg.episodes)
            failed = [w for w, p in enumerate(procs) if p.returncode]
        finally:  # also on an interrupt: no worker goes on training for nobody
            for p in procs:
                if p.poll() is None:
                    p.terminate()
            for p in procs:
                p.wait()
        for w in failed:
            told = Path(tmp) / f"w{w}" / USER_ERROR
            problem = told.read_text(errors="replace") if told.is_file() else None
            err = (Path(tmp) / f"w{w}" / "stderr.txt").read_text(errors="replace")[-4000:]
            raise WorkerFailed(f"training worker {w} failed (exit {procs[w].returncode}):\n"
                               f"{err}", problem)
        parts = [load_result(Path(tmp) / f"w{w}",
                             None if system is None else system.spec) for w in range(workers)]
    result = merge_results(parts, order, time.perf_counter() - t0)
    result.config = cfg
    return result


USER_ERROR = "error.txt"
"""Where a worker writes its ValueError (a user's env or system that failed): the parent's
`WorkerFailed.problem`."""


class WorkerFailed(RuntimeError):
    """A training worker failed; its stderr is in the message. `problem`: its ValueError's
    text where it raised one (the env, the system: what the user can mend), for a command
    to say in one line as `train` in one process does; None for anything else."""

    def __init__(self, message: str, problem: str | None = None) -> None:
        super().__init__(message)
        self.problem = problem


def _progress_of(folder: Path) -> int:
    try:
        return int((folder / "progress").read_text() or 0)
    except (OSError, ValueError):
        return 0


def _worker(folder: Path) -> None:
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

    try:
        system = load_system(job["system"]) if job.get("system") else None
        result = train(config_from_json(job["config"]), [Member(**m) for m in job["members"]],
                       job["snapshot_episodes"], report, system=system)
    except ValueError as e:  # the env or system failed (`env_errors`): the parent says it
        (folder / USER_ERROR).write_text(str(e))
        raise
    save_result(result, folder)


_WORKER_MAIN = "import gc; gc.disable(); from trainer.parallel import worker_main; worker_main()"
"""A worker's command line (`python -c` this, then its folder): the collector is off while
torch and the trainer are imported (`worker_main`)."""


def worker_main() -> None:
    """A training worker's process: `_worker` on the folder given as its one argument.

    `train_parallel` starts it with the cyclic collector off (`_WORKER_MAIN`): importing
    torch and the trainer sets off full collections of a growing heap that find next to
    nothing. It is on again for the training. At the end the heap is frozen: the parent
    waits for this process to end before it reads its files, and an interpreter's exit
    collects the whole heap, which with torch imported is most of a second. Frozen, the
    heap is only freed."""
    gc.enable()
    try:
        _worker(Path(sys.argv[1]))
    finally:
        gc.freeze()


if __name__ == "__main__":  # `python -m trainer.parallel FOLDER` runs one worker by hand
    worker_main()
