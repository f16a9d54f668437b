"""The experiment's shield stages: every masked member calibrated and rolled out in
closed loop, and fresh controllers learning under a deployed checkpoint's mask.

Both run after the main comparison (trainer/experiment.py) and return plain rows
and summaries for summary.json; docs/SHIELD.md describes the measures.
"""

from __future__ import annotations

import time
from collections.abc import Sequence
from dataclasses import replace
from pathlib import Path
from typing import TYPE_CHECKING, Any

from trainer.calibration import Calibration, calibrate
from trainer.checkpoint import default_checkpoint_path, load_checkpoint
from trainer.closed_loop import CONTROLLERS, closed_loop, greedy_controller, summary_row
from trainer.evaluation import closed_loop_setup, truth_accuracy
from trainer.loop import Member, TrainConfig, TrainResult, train
from trainer.nets import controller_q
from trainer.online import DEFAULT_UPDATES_PER_TRANSITION, OnlineConfig, trained_rule
from trainer.progress import progress_bar
from trainer.registry import System
from trainer.stats import convergence_episode, describe, episode_arrays

if TYPE_CHECKING:  # experiment.py imports this module; the config is only a type here
    from trainer.experiment import ExperimentConfig


def closed_loop_final(
    result: TrainResult, cfg: ExperimentConfig, train_cfg: TrainConfig,
    members_dir: Path | None = None, command: str | None = None,
    loaded: System | None = None,
) -> list[dict[str, Any]]:
    """Per masked member at its last episode: calibration, then the closed-loop report at the
    calibrated (margin, tau) with the random, edge-seeking and its own trained controller.

    With `members_dir`, each member's final estimator is also written there as a checkpoint
    (`<variant>-seed<seed>.safetensors`) at its served (margin, tau), with its calibration,
    controller and replay core, so that any seed can be re-calibrated, served or inspected
    without training it again. A member that failed calibration blocks every action and
    says so in its calibration record, like `safety-estimator train` (the closed-loop row
    above is its least failing candidate's).
    `loaded`: the system the members trained on (its hooks judge them; None: the
    pendulum, or a bundled system's own). Each member's calibration, hold-out and report
    draw from seeds of its own (`CalibrationRule.for_member`), which its row records."""
    system, truth, _ = closed_loop_setup(result.spec, train_cfg.pendulum, loaded)
    rule = cfg.calibration_rule()
    rows: list[dict[str, Any]] = []
    masked = [k for k, m in enumerate(result.members) if m.variant != "dqn"]
    with progress_bar(len(masked), "closed loop", cfg.progress) as bar:
        for i, k in enumerate(masked):
            m = result.members[k]
            est = result.estimator(k, train_cfg.mask_threshold)  # as its checkpoint serves
            # Draws of its own, so that the members' episodes are independent trials;
            # the seed's, not the variant's, so that variants stay paired on them.
            own = rule.for_member(m.seed)
            cal = calibrate(est, system, truth, own)
            served = est.with_margin(cal.report.margin, cal.report.threshold)
            ctrl = dict(CONTROLLERS)
            ctrl["trained"] = greedy_controller(controller_q(result.controller_layers[k],
                                                             result.spec.scales()))
            rep = closed_loop(served, system, truth, None, cfg.closed_loop_episodes, ctrl,
                              seed=own.report_seed)
            iou = (None if truth is None
                   else truth_accuracy(served, truth, cal.report.threshold).iou)
            rows.append({"member": k, "variant": m.variant, "seed": m.seed,
                         "calibration_seed": own.seed, "holdout_seed": own.holdout_seed,
                         "report_seed": own.report_seed,
                         "calibrated": cal.passed, "iou_served": iou, **summary_row(rep)})
            if members_dir is not None:
                _save_member(members_dir, result, k, train_cfg, cal, command)
            bar(i + 1, len(masked))
    return rows


def member_path(members_dir: Path, member: Member, finished: bool = True) -> Path:
    """Where the experiment writes a member's checkpoint. One stopped before it finished
    its episodes (an experiment stopped by a signal) has `-stopped` after its seed: no
    such file reads as a finished training."""
    return members_dir / (f"{member.variant}-seed{member.seed}"
                          f"{'' if finished else '-stopped'}.safetensors")


def _save_member(members_dir: Path, result: TrainResult, k: int, train_cfg: TrainConfig,
                 cal: Calibration, command: str | None) -> Path:
    m = result.members[k]
    served, margin = cal.served(train_cfg.mask_threshold, 0.0)
    path = member_path(members_dir, m)
    result.save_member(
        k, path, command or "safety-estimator experiment", served, margin,
        {"violation_episodes": int(sum(r.violated for r in result.member_records(k)))},
        cal.to_json(training_threshold=train_cfg.mask_threshold))
    return path


def summarise_closed_loop(rows: Sequence[dict[str, Any]], cfg: ExperimentConfig
                           ) -> dict[str, Any]:
    """Per variant: calibrated share, and over the calibrated seeds (the ones that serve
    their chosen candidate) the served tau and margin, leak rate, over-blocking and the
    falls of each controller from each start set; a seed whose calibration failed serves
    every action blocked, and its best failing candidate is listed apart (`failed`), not
    mixed into what the served shields did."""
    rule = cfg.calibration_rule().to_json()
    out: dict[str, Any] = {"episodes": cfg.closed_loop_episodes,
                           "calibration_episodes": cfg.calibration_episodes,
                           "candidates": rule["candidates"], "margins": rule["margins"],
                           "rule": rule["rule"], "variants": {}}
    for v in sorted({r["variant"] for r in rows}):
        vr = [r for r in rows if r["variant"] == v]
        served = [r for r in vr if r["calibrated"]]
        entry: dict[str, Any] = {
            "seeds": [r["seed"] for r in vr],
            "calibrated": len(served), "of": len(vr),
            # The calibrated seeds' report seeds: whether their episodes are independent
            # trials or share draws (`trainer.stats.zero_event_trials`).
            "report_seeds": [r.get("report_seed") for r in served],
            # Without an exact truth there is no leak rate, over-blocking or IoU (n = 0).
            **{key: describe([r[key] for r in served if r.get(key) is not None])
               for key in ("threshold", "margin", "leak_rate", "over_blocking", "iou_served")},
            "failed": [{key: r.get(key) for key in ("seed", "threshold", "margin", "leak_rate",
                                                    "over_blocking")}
                       | {"falls": int(sum(r[k] for k in r if k.startswith("falls_"))),
                          "episodes": int(sum(r[k] for k in r if k.startswith("episodes_")))}
                       for r in vr if not r["calibrated"]],
            "per_seed": vr,
        }
        for key in [k for k in vr[0] if k.startswith("falls_")]:
            n = sum(r[key.replace("falls_", "episodes_")] for r in served)
            entry[key] = {"falls": int(sum(r[key] for r in served)), "episodes": int(n),
                          "rate": sum(r[key] for r in served) / n if n else 0.0,
                          "most_in_one_seed": int(max((r[key] for r in served), default=0))}
        out["variants"][v] = entry
    return out


def deployed_shield(cfg: ExperimentConfig, train_cfg: TrainConfig, summary: dict[str, Any]
                     ) -> dict[str, Any]:
    """Fresh DQNs learning the pendulum under a checkpoint's served mask (the service's use).

    Three runs over the experiment's seeds: the mask fixed; the estimator also learning
    online from the new controller's transitions with the service's learner settings
    (`trainer.online.OnlineConfig`: learning rate, batch, buffer, one update per
    transition, the checkpoint's replay core as the starting buffers) and update rule
    (`trainer.online.trained_rule`: the checkpoint's), served
    tighten-only under the checkpoint as the service does by default (`online`); and the
    same with the online network alone (`online, replace`: ONLINE_PUBLISH=replace). Each
    answers on the checkpoint's domain (its trained range included): beyond it every
    action is blocked, as the service blocks it. The unmasked DQN of the main run is the
    baseline (same seeds, same start states).
    """
    t0 = time.perf_counter()
    ck = load_checkpoint(cfg.deployed_checkpoint or default_checkpoint_path())
    if ck.meta.floors:
        raise ValueError("the deployed-shield experiment takes a checkpoint without floors "
                         "(one the trainer calibrated), not an online version")
    shape = ck.meta.network
    online = OnlineConfig()
    rule, reservoir = trained_rule(ck)  # as the service's learner goes on from it
    episodes = cfg.deployed_episodes or cfg.episodes
    window = min(cfg.final_window, episodes)  # a shorter run averages all its episodes
    base = replace(train_cfg, episodes=episodes, est_hidden=tuple(shape.hidden),
                   est_activation=shape.activation, all_blocked="fallback")
    learning = replace(base, est_lr=online.lr, est_batch=online.batch_size,
                       est_buffer=online.buffer_capacity,
                       est_updates=DEFAULT_UPDATES_PER_TRANSITION,
                       est_learning_starts=1, est_snap=rule.snap,
                       est_unsafe_weight=rule.unsafe_weight, est_loss=rule.loss,
                       est_retention="reservoir" if reservoir else "fifo")
    # name: (config, mask fixed, served under the checkpoint as its floor)
    runs = {
        "fixed": (replace(base, est_updates=0), True, False),
        "online": (learning, False, True),
        "online, replace": (learning, False, False),
    }
    seeds = cfg.seed_list()
    out: dict[str, Any] = {"checkpoint": (cfg.deployed_checkpoint.name if cfg.deployed_checkpoint
                                          else "bundled default"),
                           "checkpoint_sha256": ck.sha256, "threshold": ck.served_threshold,
                           "margin": ck.meta.mask_margin, "episodes": episodes,
                           "final_window": window, "runs": {}}
    for name, (run_cfg, frozen, floored) in runs.items():
        # The threshold the checkpoint serves (`Checkpoint.served_threshold`: a failed
        # calibration blocks every action), as the service would.
        members = [Member("double", s, threshold=ck.served_threshold,
                          margin=ck.meta.mask_margin, frozen=frozen) for s in seeds]
        with progress_bar(episodes, f"deployed shield ({name})", cfg.progress) as bar:
            res = train(run_cfg, members, progress=bar,
                        est_init=[ck.layers] * len(members),
                        core_init=[ck.replay_core] * len(members) if not frozen else None,
                        floor_init=[ck.layers] * len(members) if floored else None,
                        domains=[ck.domain] * len(members))
        rewards, violated, _ = episode_arrays(res, episodes)
        viol = violated.sum(axis=1)
        last = rewards[:, -window:].mean(axis=1)
        conv = [convergence_episode(r, cfg.convergence_window, cfg.convergence_level)
                for r in rewards]
        out["runs"][name] = {
            "violation_episodes": {"per_seed": viol.tolist(), **describe(viol)},
            "final_return": {"per_seed": last.tolist(), **describe(last)},
            "convergence_episode": {"per_seed": conv,
                                    "reached": sum(c is not None for c in conv),
                                    "of": len(conv)},
            "wall_s": res.wall_s,
        }
    dqn = summary["variants"].get("dqn")
    if dqn is not None:
        # The main run's own length and window: with `deployed_episodes` they differ from
        # the deployed runs', and its row says so (`trainer.report.deployed_table`).
        out["runs"]["dqn (main run, unmasked)"] = {
            "episodes": cfg.episodes, "final_window": min(cfg.final_window, cfg.episodes),
            "violation_episodes": dqn["violation_episodes"], "final_return": dqn["final_return"],
            "convergence_episode": {k: dqn["convergence_episode"][k]
                                    for k in ("per_seed", "reached", "of")},
        }
    out["wall_s"] = time.perf_counter() - t0
    return out
