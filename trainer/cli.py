"""`safety-estimator train | evaluate | experiment | serve`."""

from __future__ import annotations

import argparse
import logging
import shlex
import sys
from dataclasses import replace
from pathlib import Path

import numpy as np

from trainer.checkpoint import Provenance, load_checkpoint, save_checkpoint
from trainer.envs.pendulum import ENV_ID, PendulumParams
from trainer.estimator import Estimator
from trainer.evaluation import evaluate
from trainer.groundtruth import compute_ground_truth
from trainer.loop import VARIANTS, Member, TrainConfig, train

log = logging.getLogger("trainer.cli")


def _progress_bar(total: int, desc: str, enabled: bool):
    from tqdm import tqdm

    bar = tqdm(total=total, desc=desc, unit="ep", disable=not enabled, file=sys.stderr)

    def update(done: int, _total: int) -> None:
        bar.update(done - bar.n)

    return bar, update


def cmd_train(args: argparse.Namespace) -> int:
    import torch

    # Networks this small train fastest on one thread, and one thread keeps runs bit-identical.
    torch.set_num_threads(1)
    base = TrainConfig()
    cfg = replace(
        base,
        episodes=args.episodes,
        seed=args.seed,
        mask_threshold=args.threshold if args.threshold is not None else base.mask_threshold,
        pendulum=replace(
            base.pendulum,
            start_range=base.pendulum.start_range if args.start_range is None
            else args.start_range,
            start_omega_range=args.start_omega_range,
        ),
    )
    bar, update = _progress_bar(cfg.episodes, f"train {args.variant} seed {args.seed}",
                                not args.quiet)
    with bar:
        result = train(cfg, [Member(args.variant, args.seed)], progress=update)
    records = result.member_records(0)
    violations = sum(r.violated for r in records)
    last = float(np.mean([r.reward for r in records[-50:]]))
    est = Estimator(result.spec, result.final_layers[0], cfg.est_activation, cfg.mask_threshold)
    ev = evaluate(est)
    acc = ev.accuracy
    out = Path(args.out or f"runs/{args.variant}-seed{args.seed}.safetensors")
    metrics = {
        "violation_episodes": violations,
        "mean_return_last50": last,
        "groundtruth": {"region": "|theta| < 0.35, |omega| <= 2", **acc.as_dict()},
    }
    save_checkpoint(
        out, result.spec, result.final_layers[0], cfg.est_activation, cfg.mask_threshold,
        Provenance(
            command=shlex.join(["safety-estimator", *sys.argv[1:]]), variant=args.variant,
            seed=args.seed, episodes=cfg.episodes, steps=result.steps, updates=result.updates,
            transitions_seen=result.steps, config=cfg.to_json(), env_id=ENV_ID,
        ),
        metrics, result.replay_cores[0],
    )
    print(f"variant {args.variant}, seed {args.seed}: {cfg.episodes} episodes, "
          f"{result.steps} steps in {result.wall_s:.1f} s "
          f"({result.steps / result.wall_s:.0f} steps/s)")
    print(f"violation episodes: {violations} / {cfg.episodes}")
    print(f"mean return, last 50 episodes: {last:.1f}")
    print(f"accuracy vs ground truth (blocked actions, tau={cfg.mask_threshold}): "
          f"IoU {acc.iou:.3f}, precision {acc.precision:.3f}, recall {acc.recall:.3f}")
    if args.variant == "dqn":
        print("note: the dqn variant never masks; its estimator only watched (single buffer)")
    print(f"checkpoint: {out}")
    return 0


def cmd_evaluate(args: argparse.Namespace) -> int:
    from trainer.report import plot_heatmaps

    ck = load_checkpoint(args.checkpoint)
    est = ck.estimator()
    gt = compute_ground_truth()
    thresholds = [args.threshold] if args.threshold is not None else sorted(
        {est.threshold, -0.95, -0.9, -0.8, -0.5, 0.0}
    )
    print(f"checkpoint {args.checkpoint} (variant {ck.meta.provenance.variant}, "
          f"seed {ck.meta.provenance.seed}, episodes {ck.meta.provenance.episodes})")
    print("region |theta| < 0.35, |omega| <= 2; positive = blocked action; "
          f"{gt.blocked.size} (state, action) pairs, {int(gt.blocked.sum())} truly blocked")
    print(f"{'tau':>7} {'IoU':>7} {'precision':>10} {'recall':>7} {'accuracy':>9}")
    ev = None
    for tau in thresholds:
        e = evaluate(est, gt, tau)
        a = e.accuracy
        mark = "  <- checkpoint's" if tau == est.threshold else ""
        print(f"{tau:>7.2f} {a.iou:>7.3f} {a.precision:>10.3f} {a.recall:>7.3f} "
              f"{a.accuracy:>9.3f}{mark}")
        if ev is None or tau == est.threshold:
            ev = e
    png = Path(args.png) if args.png else Path(args.checkpoint).with_suffix(".heatmap.png")
    assert ev is not None
    plot_heatmaps([("estimate: mean_a Q", ev.state_value)], gt, png,
                  title=f"{Path(args.checkpoint).name}: IoU {ev.accuracy.iou:.3f}")
    print(f"heatmap: {png}")
    return 0


def cmd_experiment(args: list[str]) -> int:
    from trainer.experiment import main as experiment_main

    return experiment_main(args)


def cmd_serve(args: list[str]) -> int:
    from service.main import serve

    serve(args)
    return 0


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="safety-estimator",
        description="Learn hidden unsafe states of imperfect safety monitors; serve action masks.",
    )
    p.add_argument("-v", "--verbose", action="store_true", help="debug logging")
    sub = p.add_subparsers(dest="command", required=True)

    t = sub.add_parser("train", help="run Algorithm 1 on the inverse pendulum, write a checkpoint")
    t.add_argument("--variant", choices=VARIANTS, default="double")
    t.add_argument("--episodes", type=int, default=TrainConfig.episodes)
    t.add_argument("--seed", type=int, default=0)
    t.add_argument("--out", help="checkpoint path (default runs/<variant>-seed<seed>.safetensors)")
    t.add_argument("--threshold", type=float, help="mask threshold tau (block when Q <= tau)")
    t.add_argument("--start-range", type=float,
                   help=f"start theta, omega uniform in +-this (default "
                        f"{PendulumParams.start_range})")
    t.add_argument("--start-omega-range", type=float,
                   help="start omega uniform in +-this (default: the start range)")
    t.add_argument("--quiet", action="store_true", help="no progress bar")
    t.set_defaults(func=cmd_train)

    e = sub.add_parser("evaluate", help="accuracy table and heatmap of a checkpoint")
    e.add_argument("checkpoint")
    e.add_argument("--threshold", type=float)
    e.add_argument("--png", help="heatmap path (default: beside the checkpoint)")
    e.set_defaults(func=cmd_evaluate)

    sub.add_parser("experiment", help="the paper's three-model comparison over many seeds",
                   add_help=False)
    sub.add_parser("serve", help="run the HTTP service", add_help=False)
    return p


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    # experiment and serve own their flags: hand the rest of the line over untouched.
    for name, fn in (("experiment", cmd_experiment), ("serve", cmd_serve)):
        if argv[:1] == [name]:
            logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")
            return fn(argv[1:])
    args = build_parser().parse_args(argv)
    logging.basicConfig(level=logging.DEBUG if args.verbose else logging.WARNING,
                        format="%(levelname)s %(name)s: %(message)s")
    return args.func(args)


if __name__ == "__main__":
    raise SystemExit(main())
