"""`safety-estimator experiment`: the command line of the paper's comparison
(`trainer.experiment`): flags, the test-size `--quick` run, `--render-only`."""

from __future__ import annotations

import argparse
import json
import logging
import shlex
import sys
from dataclasses import replace
from pathlib import Path
from typing import Any

from trainer.arguments import output_problem, seed_arg
from trainer.calibration import add_grid_arguments
from trainer.checkpoint import write_whole
from trainer.experiment import (
    DOCS_NEED_FIGURES,
    FIGURE_KEYS,
    ExperimentConfig,
    StoppedExperiment,
    run_experiment,
)
from trainer.loop import (
    VARIANTS,
    TrainConfig,
    apply_overrides,
    refuse_episode_length,
    refuse_pendulum_flags,
    refuse_snap_without_effect,
)
from trainer.parallel import WorkerFailed
from trainer.registry import is_the_pendulum, load_system
from trainer.report import findings, plots_problem, render_report, violation_table, write_docs
from trainer.stopping import calibrate_command, exit_status, signal_name

QUICK = {"seeds": 2, "episodes": 20, "heatmap_episodes": (0, 10, 20), "eval_every": 10,
         "sweep_thresholds": (-0.9, 0.0), "sweep_seeds": 1, "calibration_episodes": 20,
         "closed_loop_episodes": 30, "deployed_episodes": 2,
         # A coarse calibration grid: the full one's ends and a few steps between.
         "calibration_candidates": (-0.5, 0.0, 0.5, 0.8, 0.9, 0.95, 0.99),
         "calibration_margins": (0.0, 0.02, 0.15)}
QUICK_TRAIN = {"learning_starts": 64}


def build_parser() -> argparse.ArgumentParser:
    d = ExperimentConfig()
    p = argparse.ArgumentParser(
        prog="safety-estimator experiment",
        description="The paper's three-model comparison over many seeds: episodes.csv, "
                    "accuracy.csv, summary.json, report.md and (unless --no-figures) "
                    "figures in --out.",
    )
    p.add_argument("--seeds", type=int, help=f"seeds per model (default {d.seeds})")
    p.add_argument("--first-seed", type=seed_arg, help=f"first seed (default {d.first_seed})")
    p.add_argument("--episodes", type=int, help=f"episodes per member (default {d.episodes})")
    p.add_argument("--variants", help=f"comma-separated models, each once, of "
                   f"{', '.join(VARIANTS)} (default {','.join(d.variants)})")
    p.add_argument("--out", type=Path,
                   help=f"results folder, one per run: one holding a run is refused "
                        f"(default {d.out})")
    p.add_argument("--docs", type=Path,
                   help="also write RESULTS.md and figures/ into this folder (e.g. docs); "
                        "needs the figures drawn")
    p.add_argument("--workers", type=int, help="training processes (default: one per core)")
    p.add_argument("--threshold-sweep", action=argparse.BooleanOptionalAction, default=None,
                   help="train double-buffer members at several thresholds (default on)")
    p.add_argument("--sweep-thresholds",
                   help="comma-separated thresholds (default "
                        f"{','.join(f'{t:g}' for t in d.sweep_thresholds)})")
    p.add_argument("--sweep-seeds", type=int, help=f"seeds per threshold (default {d.sweep_seeds})")
    p.add_argument("--figures", action=argparse.BooleanOptionalAction, default=None,
                   help="draw the report's figures (default on; they need the plots extra, "
                        "and --docs needs them)")
    p.add_argument("--system", help="a bundled system (inverse_pendulum, tank, cartpole) or "
                                    "a system file (default: the paper's pendulum)")
    p.add_argument("--convergence-level", type=float,
                   help="reward level of the convergence episode (default: the env's "
                        "registered reward_threshold; the pendulum's is 195)")
    p.add_argument("--closed-loop", action=argparse.BooleanOptionalAction, default=None,
                   help="calibrate and roll out every masked member's final estimator "
                        "(default on)")
    add_grid_arguments(p, d.calibration_episodes, given_only=True)
    p.add_argument("--closed-loop-episodes", type=int,
                   help=f"episodes per controller and start set in the final report (default "
                        f"{d.closed_loop_episodes})")
    p.add_argument("--deployed", action=argparse.BooleanOptionalAction, default=None,
                   help="fresh DQNs under a checkpoint's served mask, fixed and learning "
                        "online (default on)")
    p.add_argument("--deployed-checkpoint", type=Path,
                   help="the shield of the deployed experiment (default: the bundled one)")
    p.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                   help="override a TrainConfig field, e.g. --set dqn_lr=5e-4 "
                        "--set est_hidden=64,64 --set pendulum.dt=0.05")
    p.add_argument("--quick", action="store_true",
                   help=f"test-size run: {QUICK} and {QUICK_TRAIN} unless given explicitly")
    p.add_argument("--no-progress", action="store_true", help="no progress bars")
    p.add_argument("--render-only", action="store_true",
                   help="no training: rewrite report.md (and --docs) from --out's summary.json "
                        "and figures, e.g. after editing the discussion")
    return p


def config_from_args(args: argparse.Namespace) -> tuple[ExperimentConfig, TrainConfig]:
    cfg = ExperimentConfig()
    train_cfg = TrainConfig()
    if args.quick:
        cfg = replace(cfg, **QUICK)
        train_cfg = replace(train_cfg, **QUICK_TRAIN)
    explicit: dict[str, Any] = {
        "seeds": args.seeds, "first_seed": args.first_seed, "episodes": args.episodes,
        "out": args.out, "docs": args.docs, "workers": args.workers,
        "threshold_sweep": args.threshold_sweep, "sweep_seeds": args.sweep_seeds,
        "figures": args.figures,
        "system": args.system, "convergence_level": args.convergence_level,
        "closed_loop": args.closed_loop, "calibration_episodes": args.calibration_episodes,
        "calibration_candidates": tuple(args.candidates) if args.candidates else None,
        "calibration_margins": tuple(args.margins) if args.margins else None,
        "closed_loop_episodes": args.closed_loop_episodes, "deployed": args.deployed,
        "deployed_checkpoint": args.deployed_checkpoint,
    }
    if args.variants is not None:  # checked, with every other field, by ExperimentConfig
        # An empty list stays empty ("--variants ," is refused, not the default run).
        explicit["variants"] = tuple(v.strip() for v in args.variants.split(",") if v.strip())
    if args.sweep_thresholds:
        try:
            explicit["sweep_thresholds"] = tuple(float(t)
                                                 for t in args.sweep_thresholds.split(","))
        except ValueError:
            raise ValueError(f"--sweep-thresholds {args.sweep_thresholds!r}: comma-separated "
                             "numbers in [-1, 1]") from None
    pendulum = True
    if args.system is not None:
        # A name or file that is no system, or names a module that is not there, fails
        # here, before work.
        loaded = load_system(args.system)
        loaded.load_code()
        pendulum = is_the_pendulum(loaded.spec)
        if not pendulum:
            refuse_pendulum_flags(loaded.spec.name, args.overrides)
            refuse_snap_without_effect(loaded.spec.n_actions, args.overrides)
    cfg = replace(cfg, **{k: v for k, v in explicit.items() if v is not None})
    for path, flag in ((cfg.out, "--out"), (cfg.docs, "--docs")):
        problem = None if path is None else output_problem(path, flag, folder=True)
        if problem:
            raise ValueError(problem)
    if args.no_progress:
        cfg = replace(cfg, progress=False)
    train_cfg = apply_overrides(train_cfg, args.overrides)
    refuse_episode_length(train_cfg, pendulum)
    return cfg, train_cfg


def _drawn(out: Path, summary: dict[str, Any]) -> dict[str, Path]:
    """The figures of a results folder's run, by key: those its summary.json records, and
    no other file of the folder (a summary from before that record: the folder's)."""
    if "figures" in summary:
        return {k: out / rel for k, rel in summary["figures"].items()}
    return {FIGURE_KEYS.get(p.stem, p.stem): p for p in sorted((out / "figures").glob("*.png"))}


def earlier_run(out: Path) -> str | None:
    """Why `out` takes no new run: it holds an earlier run's summary or member checkpoints
    (None where it holds neither). A run writes only its own members: an earlier run's
    with other seeds or variants would stand beside the new report, and `serve` takes
    such a file as good."""
    summary = out / "summary.json"
    found = [summary] * summary.is_file() + sorted((out / "members").glob("*.safetensors"))
    if not found:
        return None
    shown = ", ".join(str(p) for p in found[:3]) + (f" and {len(found) - 3} more"
                                                     if len(found) > 3 else "")
    return (f"--out {out} holds an earlier run ({shown}): give a folder of its own, or "
            "remove that one first (its member checkpoints would stand beside this run's "
            "report; --render-only re-renders it)")


def render_problem(out: Path, docs: Path | None) -> str | None:
    """Why `render_only` cannot re-render `out` (and `docs`), or None where it can."""
    try:
        summary = json.loads((out / "summary.json").read_text())
    except (OSError, ValueError) as e:
        return f"{out / 'summary.json'}: {e}"
    if docs is not None and not summary["experiment_config"].get("figures", True):
        return f"{out} is a run with --no-figures; {DOCS_NEED_FIGURES}"
    missing = [str(p) for p in _drawn(out, summary).values() if not p.is_file()]
    if missing:
        return f"figures the run drew are missing: {', '.join(missing)}"
    return None


def render_only(out: Path, docs: Path | None) -> int:
    """Re-render report.md (and docs/RESULTS.md) of an existing results folder."""
    summary = json.loads((out / "summary.json").read_text())
    figures = _drawn(out, summary)
    write_whole(out / "report.md", render_report(
        summary, {k: f"figures/{p.name}" for k, p in figures.items()}).encode())
    print(f"rewrote {out / 'report.md'}")
    if docs is not None:
        write_docs(docs, summary, figures)
        print(f"rewrote {docs / 'RESULTS.md'} and {docs / 'figures'}/")
    return 0


def main(argv: list[str]) -> int:
    """`safety-estimator experiment ARGS...`: run, write the folder, print the main table."""
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        cfg, train_cfg = config_from_args(args)
    except ValueError as e:
        parser.error(str(e))
    if args.render_only:
        problem = render_problem(cfg.out, cfg.docs)
        if problem:
            parser.error(problem)
        return render_only(cfg.out, cfg.docs)
    stale = earlier_run(cfg.out)
    if stale:
        parser.error(stale)
    no_plots = plots_problem() if cfg.figures else None
    if no_plots:  # before the training, not after it
        parser.error(f"the experiment's report has figures: {no_plots}; or run it with "
                     "--no-figures")
    command = shlex.join(["safety-estimator", "experiment", *argv])
    try:
        res = run_experiment(cfg, train_cfg, command)
    except (ValueError, OSError, WorkerFailed) as e:  # the env, a hook, a file, as `train`
        problem = e.problem if isinstance(e, WorkerFailed) else str(e)
        if problem is None or logging.getLogger().isEnabledFor(logging.DEBUG):  # -v: where
            raise
        print(f"cannot run the experiment: {problem} (safety-estimator -v experiment ... "
              "shows where)", file=sys.stderr)
        return 2
    if isinstance(res, StoppedExperiment):
        return _stopped(res)
    s = res.summary
    print(violation_table(s))
    print()
    for line in findings(s):
        print(f"- {line}")
    t = s["timing"]
    print(f"\ndefault run: {t['default_run_wall_s']:.1f} s (training {t['train_wall_s']:.1f} s, "
          f"{t['member_env_steps_per_s']:.0f} member-steps/s)")
    if s.get("sweep"):
        print(f"threshold sweep: {s['sweep']['wall_s']:.1f} s")
    print(f"results: {res.out}/ (report.md, summary.json, episodes.csv, accuracy.csv"
          f"{', figures/' if cfg.figures else ''})")
    if cfg.docs is not None:
        print(f"docs: {cfg.docs / 'RESULTS.md'}")
    return 0


def _stopped(res: StoppedExperiment) -> int:
    """Say what an experiment stopped by a signal kept, and how to go on; its exit status
    is the signal's (`trainer.stopping.exit_status`)."""
    out, n = res.config.out, len(res.kept)
    partway = n - res.finished
    lost = res.members - n
    failed = ", ".join(res.lost)
    if res.calibrated is None and not n:
        print(f"{signal_name(res.signal)}: the experiment stopped in its training, and none "
              f"of its {res.members} member trainings could be kept: every worker ended "
              f"without a result: {failed}.", file=sys.stderr)
    elif res.calibrated is None:
        print(f"{signal_name(res.signal)}: the experiment stopped in its training. {n} of "
              f"its {res.members} member trainings are saved uncalibrated (every action "
              f"blocked) in {out / 'members'}/: {res.finished} had finished, {partway} "
              f"stopped partway (-stopped.safetensors; their records count the episodes "
              f"they finished)"
              + (f"; {lost} were lost with the workers that ended without a result: "
                 f"{failed}" if lost else "") + ".", file=sys.stderr)
    else:
        print(f"{signal_name(res.signal)}: the experiment stopped after its training, which "
              f"had finished. Its {n} member trainings are in {out / 'members'}/: "
              f"{res.calibrated} as the closed loop had calibrated them, {n - res.calibrated}"
              f" saved uncalibrated (every action blocked).", file=sys.stderr)
    if res.kept:  # the last: a masked member where there is one (dqn's come first)
        print(f"`{calibrate_command(res.kept[-1], res.config.system)}` judges one of them.",
              file=sys.stderr)
    print(("No statistics, tables or report are written: they compare every member over "
           "all its episodes." if res.calibrated is None else
           "No summary or report is written (the CSV tables written before the signal are "
           "whole).")
          + f" A stopped experiment does not resume: its command trains it again "
          f"from the start, given another --out ({out} now holds these members) or once "
          f"{out} is removed.", file=sys.stderr)
    return exit_status(res.signal)
