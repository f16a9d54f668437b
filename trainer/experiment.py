"""The paper's experiment (section "Experimental Results") over many seeds, with statistics.

Three models, DQN, DQN + estimator with a single buffer and with the double
buffer, are trained for `seeds` seeds and 500 episodes each, all members as
one batched computation spread over one process per core
(`trainer.parallel.train_parallel`). The estimator of every member is
snapshotted every `eval_every` episodes and compared with the exact ground
truth (`trainer.groundtruth`), which the paper could only show as a picture
(Figure 2b).

The paper reports one run per model (186 / 149 / 121 violation episodes in
500); a single run cannot tell a real effect from seed luck, so everything
here is a distribution over seeds: mean, standard deviation, a 95% Student-t
interval, the worst seed, and paired differences. Pairing is real: member
seed s gets the same network initialisation and the same sequence of start
states in every variant (`trainer.loop`), so per-seed differences remove the
start-state luck that all three models share. So does the closed loop: member seed s
is calibrated, held out and reported on draws of its own (`CalibrationRule.for_member`),
the same in every variant and shared with no other seed, so that a model's seeds'
closed-loop episodes are independent trials.

Outputs (folder `out`, default `runs/experiment`):

* ``episodes.csv``: one row per member and episode (reward, violation, steps, ...);
* ``accuracy.csv``: IoU / precision / recall of every member's estimator at
  every evaluation episode (the dqn member's estimator only watches, it never
  masks);
* ``summary.json``: both configurations, per-model statistics, paired
  comparisons, the paper's numbers, timings, the threshold sweep;
* ``report.md`` and ``figures/*.png`` (none with ``--no-figures``); with
  ``--docs DIR`` also ``DIR/RESULTS.md`` and ``DIR/figures/``.

A run stopped by a signal in its training writes only ``members/``: every member
uncalibrated, as `train` saves a stopped training (`run_experiment`).

Definitions used throughout (also written into the report):

* violation episode: the episode ended by a fall (monitor output -1) before
  its step limit (the pendulum's 200 steps: with the paper's reward this is
  "reward < 200"; another system's own episode length);
* convergence episode: the smallest E >= 20 such that the mean reward of
  episodes E-19..E is >= the env's reward threshold (1-based; the pendulum's
  195), "not reached" otherwise;
* 95% CI of a mean: mean +- t(0.975, n-1) * sd / sqrt(n) across seeds; the
  relative reduction against DQN gets a paired delta-method t interval
  (`trainer.stats.reduction_ci`: each seed's values of both models together).
"""

from __future__ import annotations

import csv
import dataclasses
import io
import json
import logging
import os
import platform
import signal
import time
from collections.abc import Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np
import torch

from trainer.arguments import seed_problem
from trainer.calibration import DEFAULT_CANDIDATES, DEFAULT_MARGINS, CalibrationRule
from trainer.checkpoint import write_whole
from trainer.closed_loop import boundary_safety
from trainer.envs import ENV_ID
from trainer.envs.gym_vector import convergence_level
from trainer.estimator import Estimator, allowed, encode_inputs_torch, state_value
from trainer.evaluation import SAFE_LOCATION, exact_truth
from trainer.exact_truth import ExactTruth
from trainer.groundtruth import GroundTruth, blocked_accuracy, compute_ground_truth
from trainer.limits import threshold_problem
from trainer.loop import VARIANTS, Layers, Member, TrainConfig, TrainResult
from trainer.nets import member_forward
from trainer.parallel import WorkerFailed, train_parallel
from trainer.progress import progress_bar
from trainer.registry import System, is_the_pendulum, load_system
from trainer.report import (
    PAPER_START_SETS,
    plot_accuracy,
    plot_heatmap_grid,
    plot_rewards,
    plot_threshold_sweep,
    render_report,
    write_docs,
)
from trainer.shield_experiment import (
    closed_loop_final,
    deployed_shield,
    member_path,
    summarise_closed_loop,
)
from trainer.stats import convergence_episode, describe, episode_arrays, paired_comparison
from trainer.stopping import Stopping, Terminated
from trainer.system import SystemSpec

log = logging.getLogger(__name__)

PAPER: dict[str, Any] = {
    "source": "paper.txt, section 'Inverse Pendulum Results' (one run per model, 500 episodes)",
    "runs_per_model": 1,
    "episodes": 500,
    "violation_episodes": {"dqn": 186, "single": 149, "double": 121},
    "reduction_vs_dqn": {"single": 0.199, "double": 0.349},
    "convergence": "faster with the estimator (Figure 4; no number given)",
    "accuracy": "double buffer stable and close to Figure 2b, an under-approximation; "
                "single buffer poor, unstable, all safe by episode 460 (Figures 5-6; no number)",
}
ACCURACY_METRICS = ("iou", "precision", "recall")
SHIELD_METRICS = ("leak_rate", "over_blocking")
"""Grid figures of the closed loop at the training threshold (trainer.closed_loop)."""


DOCS_NEED_FIGURES = ("the docs copy (RESULTS.md) shows the run's figures: --docs needs a run "
                     "that drew them (no --no-figures)")


@dataclass(frozen=True)
class ExperimentConfig:
    """What the experiment runs and how it summarises it (training itself: TrainConfig)."""

    seeds: int = 10
    """Seeds per model; each is one member of the batched run."""
    first_seed: int = 0
    """Seeds are first_seed, first_seed + 1, ..."""
    episodes: int = 500
    """Episodes per member (the paper: 500); overrides TrainConfig.episodes."""
    variants: tuple[str, ...] = VARIANTS
    """Models to compare; statistics against DQN need "dqn" among them."""
    heatmap_episodes: tuple[int, ...] = (0, 20, 100, 260, 460)
    """Episodes of the Figure 5/6 heatmaps (estimator at the start of that episode)."""
    eval_every: int = 20
    """Accuracy against the ground truth every this many episodes (and at the end)."""
    observer_eval_every: int = 100
    """The same for the dqn member's estimator, which watches and never masks: it is a
    side result, not worth as much of the evaluation time (docs/DESIGN_NOTES.md)."""
    workers: int | None = None
    """Training processes (default: one per core)."""
    out: Path = Path("runs/experiment")
    """Results folder."""
    docs: Path | None = None
    """If set, also write RESULTS.md and figures/ there (the docs/ copy of the default run)."""
    threshold_sweep: bool = True
    """Train extra double-buffer members at several mask thresholds (timed separately)."""
    figures: bool = True
    """Draw the report's figures (matplotlib: the `plots` extra); off, the report and the
    CSVs are written without them (e.g. in the container, which has no such extra)."""
    sweep_thresholds: tuple[float, ...] = (-0.95, -0.9, -0.8, -0.6, -0.4, -0.2, 0.0)
    """Mask thresholds tau of the sweep (block when Q <= tau); TrainConfig's is added."""
    sweep_seeds: int = 4
    """Seeds per threshold in the sweep."""
    convergence_window: int = 20
    """Moving-average window of the convergence definition."""
    convergence_level: float | None = None
    """Reward level the moving average must reach. None: the level the env registered as
    its ``reward_threshold`` (Gymnasium's EnvSpec; the pendulum's is 195 of a 200-step
    maximum, our choice: the paper shows convergence in its Figure 4 but gives no level),
    for episodes of the length it registered; a run with other
    episode lengths, or of an env that declares none, finds no convergence episode unless
    it sets its own (`trainer.envs.gym_vector.convergence_level`)."""
    final_window: int = 50
    """Episodes at the end over which the final return is averaged."""
    learned_return: float = 190.0
    """DQN counts as having learned when its final return reaches this (else: void); the
    pendulum's scale, so another system's run makes no such verdict."""
    reward_smoothing: int = 10
    """Trailing moving average applied to each seed's rewards in the Figure 4 plot."""
    progress: bool = True
    """Show tqdm progress bars on stderr."""
    system: str | None = None
    """A bundled system's name or a system file (None: the paper's pendulum). Other systems
    get accuracy against their exact truth if they have one, no heatmaps, no sweep and no
    deployed-shield stage (that one needs the bundled pendulum checkpoint)."""
    closed_loop: bool = True
    """At the end, calibrate every masked member's estimator and roll it out in closed loop."""
    calibration_episodes: int = 300
    """Episodes per controller and start set in each member's calibration."""
    calibration_candidates: tuple[float, ...] = DEFAULT_CANDIDATES
    """Thresholds tau each member's calibration tries."""
    calibration_margins: tuple[float, ...] = DEFAULT_MARGINS
    """Margins each member's calibration tries (scaled state units)."""
    closed_loop_episodes: int = 1000
    """Episodes per controller and start set in each member's final closed-loop report."""
    deployed: bool = True
    """Run the deployed-shield experiment: fresh DQNs under a checkpoint's served mask."""
    deployed_checkpoint: Path | None = None
    """The shield of the deployed-shield experiment (None: the bundled default checkpoint)."""
    deployed_episodes: int | None = None
    """Episodes of each deployed-shield run (None: `episodes`, as its comparison with the main
    run's DQN needs; fewer only for smoke runs)."""

    def __post_init__(self) -> None:
        self.calibration_rule()  # a bad grid fails here, not after hours of training
        # As TrainConfig does: every field no run can use, named, before any work.
        problems = [seed_problem(self.first_seed, "first_seed"),
                    *(threshold_problem(tau, "a sweep threshold")
                      for tau in self.sweep_thresholds)]
        if problems[0] is None and isinstance(self.seeds, int) and self.seeds >= 1:
            # The last member's seed, and the closed-loop seeds it is judged on
            # (`CalibrationRule.for_member`), must be seeds too.
            last = self.first_seed + self.seeds - 1
            problems += [seed_problem(last, f"the last member's seed (first_seed + seeds - 1, "
                                            f"{last})"),
                         seed_problem(self.calibration_rule().for_member(last).holdout_seed,
                                      f"the closed-loop seeds of member seed {last} "
                                      "(CalibrationRule.for_member: 3s + 2 with the "
                                      "default rule)")]
        problems += [f"{name} must be a whole number >= {low}, got {value!r}"
                     for name, low, value in (
                         ("seeds", 1, self.seeds), ("episodes", 1, self.episodes),
                         ("sweep_seeds", 0, self.sweep_seeds),
                         # No episode would show no fall: a report of "0 falls in 0".
                         ("closed_loop_episodes", 1, self.closed_loop_episodes),
                         ("workers", 1, 1 if self.workers is None else self.workers),
                         ("deployed_episodes", 1,
                          1 if self.deployed_episodes is None else self.deployed_episodes))
                     if not (isinstance(value, int) and value >= low)]
        unknown = [v for v in self.variants if v not in VARIANTS]
        if not self.variants or unknown or len(set(self.variants)) < len(self.variants):
            problems.append(f"variants must be one or more of {', '.join(VARIANTS)}, each "
                            f"once, got {', '.join(self.variants) or 'none'}")
        if self.convergence_level is not None and not np.isfinite(self.convergence_level):
            problems.append(f"convergence_level must be a finite reward level, got "
                            f"{self.convergence_level}")
        if any(problems):
            raise ValueError("; ".join(p for p in problems if p))
        if self.docs is not None and not self.figures:
            raise ValueError(DOCS_NEED_FIGURES)

    def calibration_rule(self) -> CalibrationRule:
        """The rule every masked member's calibration applies."""
        return CalibrationRule(self.calibration_candidates, self.calibration_margins,
                               self.calibration_episodes)

    def eval_episodes(self) -> list[int]:
        """Snapshot episodes: every eval_every, the heatmap episodes and the last one."""
        eps = set(range(0, self.episodes + 1, max(1, self.eval_every)))
        eps |= {e for e in self.heatmap_episodes if 0 <= e <= self.episodes}
        eps.add(self.episodes)
        return sorted(eps)

    def eval_episodes_of(self, variant: str) -> list[int]:
        """Evaluation episodes of one variant (the dqn observer's are sparser)."""
        eps = self.eval_episodes()
        if variant != "dqn":
            return eps
        every = max(1, self.observer_eval_every)
        return [e for e in eps if e % every == 0 or e == self.episodes]

    def seed_list(self) -> list[int]:
        return list(range(self.first_seed, self.first_seed + self.seeds))

    def to_json(self) -> dict[str, Any]:
        doc = dataclasses.asdict(self)
        doc["out"] = str(self.out)
        doc["docs"] = None if self.docs is None else str(self.docs)
        doc["deployed_checkpoint"] = (None if self.deployed_checkpoint is None
                                      else str(self.deployed_checkpoint))
        return doc


STOP_NOTICE = ("the experiment's trainings stop after this step and their members are saved "
               "as they are, uncalibrated, with no statistics or report")
"""What the experiment says at the first signal in its training (`trainer.stopping.Stopping`)."""


@dataclass
class StoppedExperiment:
    """What `run_experiment` leaves when a signal stopped its training: its members, each
    saved as `train` saves a stopped training (`save_stopped_members`), and no
    statistics, tables or report, which compare every member over all its episodes."""

    config: ExperimentConfig
    signal: int
    """The signal that stopped it (a worker's SIGTERM where only a worker had one)."""
    kept: list[Path]
    """The member checkpoints written, in the run's member order."""
    finished: int
    """How many of them had finished their episodes (the others end in -stopped)."""
    members: int
    """How many members the run trains (more than `kept` where a worker left none)."""
    calibrated: int | None = None
    """None: the signal came in the training. A count: it came after (in the evaluation,
    the closed loop or the sweep), and that many members the closed loop had calibrated
    and written are kept as written; the others are saved uncalibrated."""
    lost: list[str] = field(default_factory=list)
    """The workers that ended without a result in the stop, with how each failed
    (`TrainResult.lost`): why `kept` holds fewer than `members`."""


@dataclass
class ExperimentResult:
    """What `run_experiment` leaves: the summary (also in summary.json) and where files went."""

    config: ExperimentConfig
    train_config: TrainConfig
    summary: dict[str, Any]
    out: Path
    files: list[Path] = field(default_factory=list)


# --------------------------------------------------------------------------
# Estimator evaluation, batched over snapshots
# --------------------------------------------------------------------------


def _grid_inputs(gt: GroundTruth, spec: SystemSpec) -> torch.Tensor:
    """Encoded (s, Upright) inputs of the ground-truth grid (the one encoding)."""
    states = torch.from_numpy(gt.region.states().astype(np.float32))
    locations = torch.full((states.shape[0],), spec.monitor.index(SAFE_LOCATION))
    return encode_inputs_torch(states, locations, torch.from_numpy(spec.scales().astype(
        np.float32)), spec.n_locations)


@torch.no_grad()
def safety_grids(
    layer_sets: Sequence[Layers], activation: str, gt: GroundTruth, spec: SystemSpec,
    chunk: int = 16,
) -> np.ndarray:
    """Q(s, Upright, a) on the ground-truth grid for many weight sets: (n, n_theta, n_omega, A).

    Equal to `trainer.evaluation.evaluate(...).safety` for each set (tested),
    but the forward passes are batched matmuls over stacked weights
    (`trainer.nets.member_forward`) instead of one numpy forward per snapshot,
    which the hundreds of snapshots of an experiment need (docs/DESIGN_NOTES.md).
    """
    x = _grid_inputs(gt, spec)
    out = []
    for start in range(0, len(layer_sets), chunk):
        group = layer_sets[start:start + chunk]
        stacked = [(torch.from_numpy(np.stack([np.asarray(g[i][0], np.float32) for g in group])),
                    torch.from_numpy(np.stack([np.asarray(g[i][1], np.float32) for g in group]))
                    .unsqueeze(1)) for i in range(len(group[0]))]
        out.append(member_forward(stacked, x.expand(len(group), *x.shape), activation,
                                  out_tanh=True).numpy())
    n_a = spec.n_actions
    return np.concatenate(out).reshape(len(layer_sets), *gt.blocked.shape[:2], n_a)


# --------------------------------------------------------------------------
# The run
# --------------------------------------------------------------------------


def _evaluate_snapshots(
    result: TrainResult, cfg: ExperimentConfig, gt: GroundTruth, threshold: float,
    keep_values_at: Sequence[int] = (),
) -> tuple[list[dict[str, Any]], dict[tuple[int, int], np.ndarray]]:
    """Accuracy rows of every member at its evaluation episodes, and mean_a Q where asked."""
    keys = [(k, e) for k, m in enumerate(result.members) for e in cfg.eval_episodes_of(m.variant)]
    keys = [key for key in keys if key in result.snapshots]
    grids = safety_grids([result.snapshots[key] for key in keys],
                         result.config.est_activation, gt, result.spec)
    rows: list[dict[str, Any]] = []
    values: dict[tuple[int, int], np.ndarray] = {}
    keep = set(keep_values_at)
    truth = exact_truth(gt)
    for (k, e), grid in zip(keys, grids, strict=True):
        rows.append(_accuracy_row(k, result.members[k], e, grid.reshape(truth.blocked.shape),
                                  truth, threshold))
        if e in keep:
            values[(k, e)] = state_value(grid)
    return rows, values


def _evaluate_snapshots_truth(
    result: TrainResult, cfg: ExperimentConfig, truth: ExactTruth | None, threshold: float,
) -> list[dict[str, Any]]:
    """Accuracy rows against a system's exact truth (none without one); one forward pass
    per snapshot through the answer path (`Estimator`)."""
    if truth is None:
        return []
    rows: list[dict[str, Any]] = []
    for k, m in enumerate(result.members):
        for e in cfg.eval_episodes_of(m.variant):
            if (k, e) not in result.snapshots:
                continue
            est = Estimator(result.spec, result.snapshots[(k, e)],
                            result.config.est_activation, threshold)
            values = est.safety_values(truth.states, truth.locations(est.spec.monitor))
            rows.append(_accuracy_row(k, m, e, values, truth, threshold))
    return rows


def _accuracy_row(k: int, m: Member, episode: int, safety: np.ndarray, truth: ExactTruth,
                  threshold: float) -> dict[str, Any]:
    """One accuracy.csv row: blocked-set accuracy, leak rate and over-blocking at tau."""
    acc = blocked_accuracy(~allowed(safety, threshold), truth.blocked)
    leak = boundary_safety(safety, truth, threshold)
    return {
        "member": k, "variant": m.variant, "seed": m.seed, "episode": episode,
        "threshold": threshold, "iou": acc.iou, "precision": acc.precision,
        "recall": acc.recall, "accuracy": acc.accuracy,
        "n_pred_blocked": acc.n_pred_blocked, "n_true_blocked": int(truth.blocked.sum()),
        "leak_rate": leak.leak_rate, "over_blocking": leak.over_blocking,
    }


def _write_csv(path: Path, rows: Sequence[dict[str, Any]]) -> Path:
    """`rows` as a CSV file (empty for no rows), written whole or not at all (`write_whole`):
    an interrupted run leaves no table cut off mid-row that reads as a shorter run."""
    text = io.StringIO(newline="")
    if rows:
        w = csv.DictWriter(text, fieldnames=list(rows[0]))
        w.writeheader()
        w.writerows(rows)
    write_whole(path, text.getvalue().encode())
    return path


def _machine() -> dict[str, Any]:
    load = os.getloadavg() if hasattr(os, "getloadavg") else None
    return {"cpu_count": os.cpu_count(), "platform": platform.platform(),
            "python": platform.python_version(), "torch": torch.__version__,
            "loadavg_1_5_15": list(load) if load else None}


def save_stopped_members(result: TrainResult, members_dir: Path, command: str,
                         keep_written: bool = False) -> list[Path]:
    """Every member of a training stopped by a signal as `train` saves a stopped training
    (`TrainResult.save_uncalibrated`: every action blocked until `calibrate` judges it),
    to where the experiment writes its members (`member_path`: one stopped partway ends
    in -stopped). Its provenance counts the episodes it finished and every step it took.
    `keep_written`: a member whose file is there already is kept as it is (the closed
    loop wrote it whole, calibrated, before the signal; a folder holding an earlier
    run's members is refused before any training, so it is this run's)."""
    members_dir.mkdir(parents=True, exist_ok=True)
    paths = []
    for k, m in enumerate(result.members):
        paths.append(member_path(members_dir, m, result.finished(k)))
        if not (keep_written and paths[-1].is_file()):
            result.save_uncalibrated(k, paths[-1], command)
    return paths


def run_experiment(
    cfg: ExperimentConfig | None = None, train_cfg: TrainConfig | None = None,
    command: str | None = None,
) -> ExperimentResult | StoppedExperiment:
    """Train, evaluate, summarise and write the results folder (and the docs copy if asked).

    The "default run" whose wall time the report states is everything up to
    and including the report of the main comparison (ground truth, training,
    evaluation, files); the threshold sweep runs afterwards and is timed on
    its own.

    The first Ctrl-C or SIGTERM in the main training stops it between two steps: its
    members are saved uncalibrated (`save_stopped_members`) and nothing else is written
    (`StoppedExperiment`); a second one stops at once. After the training a signal stops
    at once, keeping the trained members as well (those the closed loop wrote as they
    are, the others uncalibrated), and writes no summary or report either.
    """
    cfg = cfg or ExperimentConfig()
    train_cfg = replace(train_cfg or TrainConfig(), episodes=cfg.episodes)
    t_start = time.perf_counter()
    machine_before = _machine()
    system = None if cfg.system is None else load_system(cfg.system)  # first: a bad name
    if system is not None and is_the_pendulum(system.spec):
        system = None  # the pendulum runs on train_cfg.pendulum, with its grid truth
    # The summary records the level the run used, and where it comes from.
    level_source = "the run's own (--convergence-level)"
    if cfg.convergence_level is None:
        env_id = ENV_ID if system is None else system.env_id
        length = train_cfg.pendulum.max_steps if system is None else train_cfg.max_episode_steps
        level, level_source = (convergence_level(env_id, length)
                               if env_id else (None, "none: the system has no env to "
                                               "declare a reward_threshold, and the run set "
                                               "none (--convergence-level)"))
        cfg = replace(cfg, convergence_level=level)
    out = cfg.out  # after the system and its env: a bad one leaves no folder behind
    (out / "figures" if cfg.figures else out).mkdir(parents=True, exist_ok=True)
    gt = compute_ground_truth(params=train_cfg.pendulum) if system is None else None
    truth = system.truth() if system is not None else None
    t_gt = time.perf_counter() - t_start

    members = [Member(v, s) for v in cfg.variants for s in cfg.seed_list()]  # type: ignore[arg-type]
    eval_eps = cfg.eval_episodes()
    workers = max(1, min(cfg.workers or os.cpu_count() or 1, len(members)))
    log.info("experiment: %d variants x %d seeds x %d episodes (%d members), %d workers",
             len(cfg.variants), cfg.seeds, cfg.episodes, len(members), workers)
    # Installed before the bar shows, as `train` does; for the training only: later stages
    # check no stop, and a Ctrl-C there must not wait for their end.
    with Stopping(STOP_NOTICE) as stopping, progress_bar(
            cfg.episodes, f"experiment {len(members)} members", cfg.progress) as bar:
        try:
            result = train_parallel(train_cfg, members, eval_eps, workers, bar,
                                    system=system, stop=stopping.requested)
        except WorkerFailed as e:
            if e.lost is None:  # no stop: the failure is the run's
                raise
            # Every worker ended without a result during the stop: still the stop the
            # user asked for (its exit status), with what each worker's failure was.
            return StoppedExperiment(cfg, stopping.signal or signal.SIGTERM, [], 0,
                                     len(members), lost=e.lost)
    if result.stopped or stopping.signal is not None:  # a signal in the training's last
        # moments finds it finished: the user asked for a stop all the same.
        kept = save_stopped_members(result, out / "members",
                                    command or "safety-estimator experiment")
        return StoppedExperiment(cfg, stopping.signal or signal.SIGTERM, kept,
                                 sum(map(result.finished, range(len(kept)))), len(members),
                                 lost=result.lost)
    # After the training, a signal stops at once (`Stopping` is not installed), but what
    # was trained is kept: the members the closed loop had written stay as they are, the
    # others are saved uncalibrated, and no summary or report is written.
    try:
        t_train = result.wall_s

        t0 = time.perf_counter()
        rewards, violated, steps = episode_arrays(result, cfg.episodes)
        heat_eps = [e for e in cfg.heatmap_episodes if e <= cfg.episodes]
        if gt is not None:
            acc_rows, values = _evaluate_snapshots(result, cfg, gt, train_cfg.mask_threshold,
                                                   heat_eps)
        else:
            acc_rows, values = _evaluate_snapshots_truth(result, cfg, truth,
                                                         train_cfg.mask_threshold), {}
        t_eval = time.perf_counter() - t0

        summary = _summarise(cfg, train_cfg, result, rewards, violated, steps, acc_rows,
                             _system_definitions(train_cfg, system, truth), level_source,
                             pendulum=system is None)
        summary["paper"] = PAPER if system is None else None  # the paper ran the pendulum only
        summary["command"] = command
        summary["machine"] = machine_before

        t0 = time.perf_counter()
        files = [
            _write_csv(out / "episodes.csv", [dataclasses.asdict(r) | {"violated": int(r.violated)}
                                              for r in result.records]),
            _write_csv(out / "accuracy.csv", acc_rows),
        ]
        figures = (_main_figures(cfg, result, rewards, violated, acc_rows, values, gt,
                                 out / "figures") if cfg.figures else {})
        t_files = time.perf_counter() - t0
        default_wall = time.perf_counter() - t_start
        member_steps = int(steps.sum())
        summary["timing"] = {
            "default_run_wall_s": default_wall,
            "ground_truth_s": t_gt, "train_wall_s": t_train, "evaluation_s": t_eval,
            "files_and_figures_s": t_files,
            "member_env_steps": member_steps,
            "member_env_steps_per_s": member_steps / t_train if t_train else None,
            "batched_iterations": result.steps, "gradient_steps": result.updates,
            "workers": workers,
            "loadavg_after": _machine()["loadavg_1_5_15"],
        }
        log.info("default run: %.1f s (training %.1f s, %d member-steps, %.0f member-steps/s)",
                 default_wall, t_train, member_steps, member_steps / max(t_train, 1e-9))

        summary["closed_loop"] = None
        # Only masked members are calibrated and rolled out: a run of dqn alone has none.
        if cfg.closed_loop and any(m.variant != "dqn" for m in result.members):
            t0 = time.perf_counter()
            shield_rows = closed_loop_final(result, cfg, train_cfg, out / "members", command,
                                            system)
            files.append(_write_csv(out / "closed_loop.csv", shield_rows))
            summary["closed_loop"] = summarise_closed_loop(shield_rows, cfg)
            summary["closed_loop"]["wall_s"] = time.perf_counter() - t0
        summary["deployed"] = None
        if cfg.deployed and system is None:
            summary["deployed"] = deployed_shield(cfg, train_cfg, summary)

        if cfg.threshold_sweep and cfg.sweep_thresholds and cfg.sweep_seeds > 0 and gt is not None:
            summary["sweep"], sweep_fig = _threshold_sweep(cfg, train_cfg, gt, result, out)
            if sweep_fig is not None:
                figures["threshold_sweep"] = sweep_fig
        else:
            summary["sweep"] = None

        files += list(figures.values())
        # What was drawn, so that --render-only links these and no other file of the folder.
        summary["figures"] = {k: f"figures/{p.name}" for k, p in figures.items()}
        # Render from the JSON form, so that a later --render-only gives the same report.
        summary = _jsonable(summary)
        # Whole or not at all (`write_whole`): an interrupt leaves no empty summary that a
        # --render-only or a later run's refusal would take for a run.
        write_whole(out / "summary.json", json.dumps(summary, indent=2).encode())
        files.append(out / "summary.json")
        report = render_report(summary, summary["figures"])
        write_whole(out / "report.md", report.encode())
        files.append(out / "report.md")
        for stem, key in FIGURE_KEYS.items():  # an earlier run's figures this one did not draw
            if key not in summary["figures"]:
                (out / "figures" / f"{stem}.png").unlink(missing_ok=True)
        if cfg.docs is not None:
            files += write_docs(cfg.docs, summary, figures)
        return ExperimentResult(cfg, train_cfg, summary, out, files)
    except KeyboardInterrupt as e:  # Ctrl-C, and SIGTERM as the CLI raises it (Terminated)
        written = sum(member_path(out / "members", m).is_file() for m in result.members)
        kept = save_stopped_members(result, out / "members",
                                    command or "safety-estimator experiment",
                                    keep_written=True)
        return StoppedExperiment(cfg, signal.SIGTERM if isinstance(e, Terminated)
                                 else signal.SIGINT, kept, len(kept), len(members),
                                 calibrated=written)


def _system_definitions(train_cfg: TrainConfig, system: System | None,
                        truth: ExactTruth | None) -> dict[str, str]:
    """The definitions that depend on the system (None: the paper's pendulum): what ends a
    violation episode, what accuracy counts, and the closed loop's start sets."""
    if system is None:
        n = train_cfg.pendulum.max_steps
        return {
            "violation_episode": f"the episode ended by a fall (monitor output -1) before the "
                                 f"{n}-step limit, i.e. reward < {n}",
            "accuracy": "positive = blocked (state, action) pair on the 141 x 161 grid "
                        "|theta| < 0.35, |omega| <= 2 at location Upright; predicted blocked "
                        "when Q <= mask_threshold; truth: trainer.groundtruth (exact)",
            "start_sets": PAPER_START_SETS,
        }
    name = system.spec.name
    limit = (f"{train_cfg.max_episode_steps} steps, max_episode_steps"
             if train_cfg.max_episode_steps else "the env's own episode length")
    out = {"violation_episode": f"the episode ended by a fall (output -1 of {name}'s monitor) "
                                f"before its step limit ({limit})"}
    if truth is None:
        out["accuracy"] = f"none: {name} has no exact truth"
        out["start_sets"] = f"start = {name}'s start distribution (its env or rollouts hook)"
    else:
        out["accuracy"] = (f"positive = blocked (state, action) pair of {name}'s exact truth "
                           f"({len(truth.states)} states, its truth hook); predicted blocked "
                           "when Q <= mask_threshold")
        out["start_sets"] = (f"start = {name}'s start distribution (its env or rollouts "
                             "hook), region = viable states of its exact truth")
    return out


def _summarise(
    cfg: ExperimentConfig, train_cfg: TrainConfig, result: TrainResult, rewards: np.ndarray,
    violated: np.ndarray, steps: np.ndarray, acc_rows: Sequence[dict[str, Any]],
    system_definitions: dict[str, str], level_source: str, pendulum: bool,
) -> dict[str, Any]:
    """Per-variant statistics and paired comparisons (the numbers of every table);
    `system_definitions` from `_system_definitions`. Only the pendulum's run judges whether
    DQN learned: `learned_return` is a return of its 200-step episodes, and on another
    reward scale it would call every comparison void."""
    seeds = cfg.seed_list()
    # The final-return column's level: the pendulum's learned_return; another system's
    # convergence level (its own reward scale), or none.
    final_level = cfg.learned_return if pendulum else cfg.convergence_level
    window = min(cfg.final_window, cfg.episodes)  # a shorter run averages all its episodes
    idx = {(m.variant, m.seed): k for k, m in enumerate(result.members)}
    final_acc = {(r["variant"], r["seed"]): r for r in acc_rows if r["episode"] == cfg.episodes}
    per_variant: dict[str, Any] = {}
    viol_by_variant: dict[str, np.ndarray] = {}
    for v in cfg.variants:
        ks = [idx[(v, s)] for s in seeds]
        viol = violated[ks].sum(axis=1)
        viol_by_variant[v] = viol
        last = rewards[ks, -window:].mean(axis=1)
        learned = None if final_level is None else int(np.sum(last >= final_level))
        conv = [convergence_episode(rewards[k], cfg.convergence_window, cfg.convergence_level)
                for k in ks]
        reached = [c for c in conv if c is not None]
        # Median with "not reached" as +inf: defined while at least half the seeds reached.
        conv_sorted = sorted(c if c is not None else np.inf for c in conv)
        median = float(np.median(conv_sorted)) if conv_sorted else None
        acc = {}
        for metric in ACCURACY_METRICS + SHIELD_METRICS:
            have = [s for s in seeds if (v, s) in final_acc]
            vals = [final_acc[(v, s)][metric] for s in have]
            d = describe(vals)
            if vals:  # the lowest accuracy, the highest leak rate or over-blocking
                pick = np.argmax if metric in SHIELD_METRICS else np.argmin
                d["worst_seed"] = have[int(pick(vals))]
            acc[metric] = d
        blocked_ratio = [final_acc[(v, s)]["n_pred_blocked"] / final_acc[(v, s)]["n_true_blocked"]
                         for s in seeds if (v, s) in final_acc]
        eps_v = sorted({r["episode"] for r in acc_rows if r["variant"] == v})
        by_ep = {e: [r for r in acc_rows if r["variant"] == v and r["episode"] == e]
                 for e in eps_v}
        trajectory = {
            "episode": eps_v,
            **{f"{m}_mean": [float(np.mean([r[m] for r in by_ep[e]])) for e in eps_v]
               for m in ACCURACY_METRICS + SHIELD_METRICS},
            "iou_min": [float(np.min([r["iou"] for r in by_ep[e]])) for e in eps_v],
            "pred_over_true_mean": [float(np.mean([r["n_pred_blocked"] / r["n_true_blocked"]
                                                   for r in by_ep[e]])) for e in eps_v],
        }
        early = min(100, cfg.episodes)
        # Episodes 1..exploration_episodes decay epsilon (`epsilon_at`); a run that ends
        # first has none after, and counts none: its zeros would read as no violations.
        after = violated[ks, train_cfg.exploration_episodes:]
        per_variant[v] = {
            "seeds": seeds,
            "violation_episodes": {"per_seed": viol.tolist(), **describe(viol)},
            "violation_episodes_first_100": describe(violated[ks, :early].sum(axis=1)),
            "violation_episodes_after_100": describe(violated[ks, early:].sum(axis=1)
                                                     if cfg.episodes > early else []),
            # Once exploration has decayed to eps_end: what the learned policies (and the
            # estimator) do without the schedule's random actions.
            "violation_episodes_after_exploration": {
                "from_episode": train_cfg.exploration_episodes + 1,
                "episodes": int(after.shape[1]),
                **describe(after.sum(axis=1) if after.shape[1] else [])},
            "mean_return": describe(rewards[ks].mean(axis=1)),
            "final_return": {"window": window, "per_seed": last.tolist(),
                             **describe(last)},
            "learned_seeds": learned,
            "convergence_episode": {
                "per_seed": conv, "reached": len(reached), "of": len(conv),
                "median": median if median is not None and np.isfinite(median) else None,
                **{f"reached_{k}": val for k, val in describe(reached).items()},
            },
            "final_accuracy": {"episode": cfg.episodes, "threshold": train_cfg.mask_threshold,
                               **acc, "pred_over_true_blocked": describe(blocked_ratio)},
            "accuracy_over_episodes": trajectory,
            "member_env_steps": int(steps[ks].sum()),
        }
    comparisons: dict[str, Any] = {}
    pairs = [("dqn", "single"), ("dqn", "double"), ("single", "double")]
    for a, b in pairs:
        if a in viol_by_variant and b in viol_by_variant:
            comparisons[f"{b}_vs_{a}"] = paired_comparison(viol_by_variant[a], viol_by_variant[b])
    dqn_learned = None
    if "dqn" in per_variant and pendulum:
        fr = per_variant["dqn"]["final_return"]["mean"]
        dqn_learned = {"mean_final_return": fr, "required": cfg.learned_return,
                       "ok": bool(fr >= cfg.learned_return),
                       "seeds_ok": per_variant["dqn"]["learned_seeds"], "of": cfg.seeds}
    return {
        "experiment_config": cfg.to_json(),
        "train_config": train_cfg.to_json(),
        "definitions": {
            "violation_episode": system_definitions["violation_episode"],
            "convergence_episode": (
                f"smallest E >= {cfg.convergence_window} with the mean reward of episodes "
                f"E-{cfg.convergence_window - 1}..E >= {cfg.convergence_level:g} "
                f"({level_source}; 1-based); null = not reached"
                if cfg.convergence_level is not None else level_source),
            "final_return": f"mean reward of the last {window} episodes",
            "ci95": "mean +- t(0.975, n-1) sd / sqrt(n) across seeds",
            "reduction": "(mean_dqn - mean_model) / mean_dqn; CI: paired delta method over "
                         "seeds, R +- t(0.975, n-1) sd(z) / sqrt(n), z = (d - R dqn) / mean_dqn",
            "accuracy": system_definitions["accuracy"],
            "pairing": "seed s has the same network init and start-state sequence in every "
                       "variant, and the same closed-loop draws (calibration, hold-out and "
                       "report seeds 3s, 3s + 2, 3s + 1: CalibrationRule.for_member); no two "
                       "seeds share a draw",
            "start_sets": system_definitions["start_sets"],
        },
        "final_return_level": final_level,
        "variants": per_variant,
        "comparisons": comparisons,
        "dqn_learned": dqn_learned,
    }


FIGURE_KEYS = {"fig4_rewards": "rewards", "fig5_heatmaps_single": "heatmaps_single",
                "fig6_heatmaps_double": "heatmaps_double", "accuracy": "accuracy",
                "threshold_sweep": "threshold_sweep"}
"""File stem -> figure key (the report's captions and order)."""


def _main_figures(
    cfg: ExperimentConfig, result: TrainResult, rewards: np.ndarray, violated: np.ndarray,
    acc_rows: Sequence[dict[str, Any]], values: dict[tuple[int, int], np.ndarray],
    gt: GroundTruth | None, folder: Path,
) -> dict[str, Path]:
    seeds = cfg.seed_list()
    idx = {(m.variant, m.seed): k for k, m in enumerate(result.members)}
    figs: dict[str, Path] = {}
    per_v = {v: [idx[(v, s)] for s in seeds] for v in cfg.variants}
    paper_v = {v: float(n) for v, n in PAPER["violation_episodes"].items()}
    if gt is None or cfg.episodes != PAPER["episodes"]:  # gt: the pendulum's grid truth
        paper_v = {}  # the paper's single runs: the pendulum's, over its 500 episodes
    figs["rewards"] = plot_rewards(
        {v: rewards[ks] for v, ks in per_v.items()}, {v: violated[ks] for v, ks in per_v.items()},
        folder / "fig4_rewards.png", smooth=cfg.reward_smoothing, paper_violations=paper_v,
        title=f"Figure 4 over {cfg.seeds} seeds ({cfg.episodes} episodes)")
    acc_by = {(r["variant"], r["seed"], r["episode"]): r for r in acc_rows}
    if not acc_rows:
        return figs  # no exact truth: no accuracy to draw
    curves = {}
    for v in cfg.variants:
        eval_eps = cfg.eval_episodes_of(v)
        curves[v] = (np.asarray(eval_eps), {
            m: np.array([[acc_by[(v, s, e)][m] for e in eval_eps] for s in seeds])
            for m in ACCURACY_METRICS + SHIELD_METRICS})
    figs["accuracy"] = plot_accuracy(
        curves, folder / "accuracy.png",
        title=f"estimator vs exact ground truth (tau = {result.config.mask_threshold:g}), "
              f"mean and 95% CI over {cfg.seeds} seeds")
    heat_eps = [e for e in cfg.heatmap_episodes if e <= cfg.episodes] if gt is not None else []
    for v, number in (("single", 5), ("double", 6)):
        if v not in cfg.variants or not heat_eps:
            continue
        s0 = seeds[0]
        row_seed = [(f"episode {e}\nIoU {acc_by[(v, s0, e)]['iou']:.2f}", values[(idx[(v, s0)], e)])
                    for e in heat_eps]
        row_mean = []
        for e in heat_eps:
            stack = np.stack([values[(idx[(v, s)], e)] for s in seeds])
            ious = [acc_by[(v, s, e)]["iou"] for s in seeds]
            row_mean.append((f"episode {e}\nIoU {np.mean(ious):.2f} (min {np.min(ious):.2f})",
                             stack.mean(axis=0)))
        rows = [(f"seed {s0}", row_seed)]
        if len(seeds) > 1:
            rows.append((f"mean of {len(seeds)} seeds", row_mean))
        figs[f"heatmaps_{v}"] = plot_heatmap_grid(
            rows, gt, folder / f"fig{number}_heatmaps_{v}.png",
            title=f"Figure {number}: mean_a Q, {v} buffer (blue +1 safe, red -1 unsafe)")
    return figs


def _threshold_sweep(
    cfg: ExperimentConfig, train_cfg: TrainConfig, gt: GroundTruth, main: TrainResult, out: Path,
) -> tuple[dict[str, Any], Path | None]:
    """Double-buffer members trained at each threshold: violations and final accuracy.

    The threshold acts during training (it decides which actions get blocked,
    hence which states the controller visits), so it cannot be swept after the
    fact; each threshold gets its own members. Alongside, the main run's final
    double-buffer estimators are re-evaluated at each threshold without
    retraining ("post hoc"), which isolates the threshold's effect on the
    reading of a fixed estimate.
    """
    t0 = time.perf_counter()
    seeds = list(range(cfg.first_seed, cfg.first_seed + cfg.sweep_seeds))
    taus = sorted({*cfg.sweep_thresholds, train_cfg.mask_threshold})
    violations = np.zeros((len(seeds), len(taus)))
    acc = {m: np.zeros((len(seeds), len(taus))) for m in ACCURACY_METRICS}
    returns = np.zeros((len(seeds), len(taus)))
    # One batched run: every member carries its own threshold (Member.threshold).
    members = [Member("double", s, threshold=t) for t in taus for s in seeds]
    member_tau = [j for j in range(len(taus)) for _ in seeds]
    with progress_bar(cfg.episodes, f"threshold sweep {len(members)} members", cfg.progress) as bar:
        res = train_parallel(train_cfg, members, [cfg.episodes], cfg.workers, bar)
    rew, viol, _ = episode_arrays(res, cfg.episodes)
    grids = safety_grids(res.final_layers, train_cfg.est_activation, gt, res.spec)
    for k, m in enumerate(res.members):
        i, j = seeds.index(m.seed), member_tau[k]
        violations[i, j] = viol[k].sum()
        returns[i, j] = rew[k, -min(cfg.final_window, cfg.episodes):].mean()
        a = blocked_accuracy(~allowed(grids[k], taus[j]), gt.blocked)
        for metric in ACCURACY_METRICS:
            acc[metric][i, j] = getattr(a, metric)
    wall = time.perf_counter() - t0

    # Post hoc: the main run's final double-buffer estimators read at each threshold.
    posthoc: dict[str, np.ndarray] = {}
    dbl = [k for k, m in enumerate(main.members) if m.variant == "double"]
    if dbl:
        grids = safety_grids([main.final_layers[k] for k in dbl], train_cfg.est_activation, gt,
                             main.spec)
        posthoc = {m: np.zeros((len(dbl), len(taus))) for m in ACCURACY_METRICS}
        for i, g in enumerate(grids):
            for j, t in enumerate(taus):
                a = blocked_accuracy(~allowed(g, t), gt.blocked)
                for metric in ACCURACY_METRICS:
                    posthoc[metric][i, j] = getattr(a, metric)
    fig = plot_threshold_sweep(
        taus, violations, acc, out / "figures" / "threshold_sweep.png", posthoc or None,
        title=f"double buffer: mask threshold sweep ({len(seeds)} seeds per threshold, "
              f"{cfg.episodes} episodes)", default=train_cfg.mask_threshold,
    ) if cfg.figures else None
    rows = []
    for j, t in enumerate(taus):
        row: dict[str, Any] = {
            "threshold": t,
            "violation_episodes": describe(violations[:, j]),
            "final_return": describe(returns[:, j]),
            **{m: describe(acc[m][:, j]) for m in ACCURACY_METRICS},
        }
        if posthoc:
            row["posthoc_main_run"] = {m: describe(posthoc[m][:, j]) for m in ACCURACY_METRICS}
        rows.append(row)
    _write_csv(out / "threshold_sweep.csv", [
        {"threshold": taus[j], "seed": seeds[i], "violation_episodes": int(violations[i, j]),
         "final_return": returns[i, j], **{m: acc[m][i, j] for m in ACCURACY_METRICS}}
        for j in range(len(taus)) for i in range(len(seeds))
    ])
    log.info("threshold sweep: %d thresholds x %d seeds in %.1f s", len(taus), len(seeds), wall)
    return {"thresholds": taus, "seeds": seeds, "episodes": cfg.episodes, "wall_s": wall,
            "members": len(members), "default_threshold": train_cfg.mask_threshold,
            "rows": rows}, fig


def _jsonable(x: Any) -> Any:
    """Plain JSON types; NaN/inf become null (JSON has neither)."""
    if isinstance(x, dict):
        return {str(k): _jsonable(v) for k, v in x.items()}
    if isinstance(x, list | tuple):
        return [_jsonable(v) for v in x]
    if isinstance(x, np.generic):
        x = x.item()
    if isinstance(x, float) and not np.isfinite(x):
        return None
    if isinstance(x, Path):
        return str(x)
    return x
