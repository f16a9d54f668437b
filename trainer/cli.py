"""The trainer's commands: `safety-estimator train | calibrate | evaluate | experiment`.

The console script is `service.cli:main`, which adds `serve`: trainer/ never
imports service/, so the one command that needs both lives on the service side
and hands every other command line to `main` here.
"""

from __future__ import annotations

if __name__ == "__main__":  # `python -m trainer.cli`, before this module's imports (torch)
    # A Ctrl-C in them is said in one line (130) as the console script says it
    # (`service.cli`), not as a traceback: this module is imported again, under its own
    # name, inside the rule that says it, and its `main` runs there too. (The trainer
    # package, imported before this line runs, is left out: nothing here runs before it.)
    from trainer.stopping import stop_said

    with stop_said():
        from trainer.cli import main

        raise SystemExit(main())

import argparse
import contextlib
import logging
import re
import shlex
import signal
import sys
import threading
from collections.abc import Callable, Iterator, Mapping
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np

from trainer.arguments import output_problem, seed_arg, seed_problem
from trainer.calibration import Calibration, CalibrationRule, add_grid_arguments
from trainer.checkpoint import (
    Checkpoint,
    Provenance,
    ReplayCore,
    load_checkpoint,
    save_checkpoint,
)
from trainer.closed_loop import (
    CONTROLLERS,
    ClosedLoopReport,
    closed_loop,
    format_table,
    greedy_controller,
    summary_row,
)
from trainer.envs.pendulum import PendulumParams
from trainer.estimator import Estimator, snap_applies
from trainer.evaluation import (
    calibrate_estimator,
    checkpoint_metrics,
    closed_loop_setup,
    evaluate,
    shield_report,
    trained_physics,
    truth_accuracy,
)
from trainer.groundtruth import GroundTruth
from trainer.limits import BLOCK_EVERY_ACTION, blocks_every_action, threshold_problem
from trainer.loop import VARIANTS, Member, TrainConfig, TrainResult, core_range, train
from trainer.nets import controller_q, hidden_sizes_problem
from trainer.progress import progress_bar
from trainer.registry import System, bound_differences, is_the_pendulum, load_system, system_of
from trainer.report import figure_name_problem, plots_problem
from trainer.rollout_system import starts_anywhere
from trainer.stats import bound_text, fixed, zero_events_bound
from trainer.stopping import (
    Stopping,
    Terminated,
    calibrate_command,
    exit_status,
    say_stopped,
)
from trainer.system import SystemSpec

log = logging.getLogger("trainer.cli")


def _calibration_rule(args: argparse.Namespace) -> CalibrationRule:
    base = CalibrationRule()
    return CalibrationRule(
        candidates=tuple(args.candidates) if args.candidates else base.candidates,
        margins=tuple(args.margins) if args.margins else base.margins,
        episodes=args.calibration_episodes, seed=base.seed,
    )


OUTSIDE_HINT = ("beyond the range it was trained on, or the system's domain: every action "
                "is answered blocked there, and the fallback is a guess at states the network "
                "never saw; `evaluate` prints the trained range")


def _falls_of(tried: dict[str, Any], key: str = "falls") -> int:
    """The falls of a candidate's row in `Calibration.tried` (a failed one's: ">= n");
    `key` "holdout_falls": those on the hold-out draws (0 where it was not checked there)."""
    return int(str(tried.get(key) or 0).removeprefix(">= "))


def _through_allowed(tried: dict[str, Any]) -> bool:
    """Whether a candidate's row has a fall through an action the mask allowed (more falls
    than took the fallback), on the calibration's draws or on the hold-out's."""
    return any(_falls_of(tried, key) > (tried.get(fallback) or 0)
               for key, fallback in (("falls", "fallback_falls"),
                                     ("holdout_falls", "holdout_fallback_falls")))


def _failed_holdout(tried: dict[str, Any]) -> bool:
    """Whether a candidate passed on the calibration's draws and fell on the hold-out's."""
    return _falls_of(tried, "holdout_falls") > 0


def _print_calibration(cal: Calibration) -> None:
    print(f"calibration ({cal.rule.to_json()['rule']}; {cal.rule.episodes} episodes per "
          "controller and start set):")
    if cal.cannot_judge:
        u = cal.unshielded
        assert u is not None
        print(f"calibration FAILED: nothing judged the mask. With nothing blocked, none of "
              f"{u.episodes} random episodes from the system's starts fell (mean length "
              f"{u.mean_length:.1f} steps), so these episodes cannot tell a mask that keeps "
              f"controllers up from one that lets them fall, and no candidate is vouched "
              f"for. Make the simulator's episodes as long as the system's (a rollouts "
              f"hook's max_steps), start them where falls can follow, or give the system an "
              f"exact truth (docs/SYSTEMS.md)")
        return
    leaking = [t for t in cal.tried if t["falls"] is None]
    rolled = [t for t in cal.tried if t["falls"] is not None]
    if leaking:
        print(f"{len(leaking)} candidates (margin, tau) leak on the exact truth"
              + ("; of the rest, least over-blocking first:" if rolled else ""))
    if rolled:
        print(format_table(rolled))
    if cal.passed:
        b = cal.report.boundary
        over = f", over-blocking {fixed(b.over_blocking, 4)}" if b is not None else ""
        print(f"served threshold {cal.threshold}, margin {cal.margin}{over}")
        if cal.report.rollouts:  # a truth alone (no simulator) rolls nothing out
            bound = zero_events_bound(cal.rule.episodes)
            # Rolled out in order until one passed both: those before it fell, on the
            # calibration's draws or on the hold-out's.
            held = sum(map(_failed_holdout, rolled))
            fell = len(rolled) - 1
            if held:
                who = (f"{held} candidates that these episodes spared were not served: they"
                       if held > 1 else
                       "1 candidate that these episodes spared was not served: it")
                print(f"{who} fell on the hold-out draws (seed {cal.rule.holdout_seed}; "
                      "holdout_falls above)")
            chosen = (f"though these draws also chose it after {fell} candidate"
                      f"{'s' if fell > 1 else ''} fell, so the bound is optimistic "
                      "(`evaluate` judges it on other draws)" if fell else
                      "the first candidate these episodes judged")
            print(f"0 falls in {cal.rule.episodes} episodes per controller and start set, "
                  f"and again on hold-out draws: each one's fall rate per episode is below "
                  f"{bound_text(bound, 3)} (95% confidence), {chosen}; rarer falls need more "
                  "--calibration-episodes")
        if b is None:
            print("no exact truth: only episodes from the system's starts judged this mask; "
                  "it may leak at states they never reached, and its over-blocking is unknown "
                  "(docs/SHIELD.md, where a calibration vouches)")
    elif not rolled:
        b = cal.report.boundary
        assert b is not None  # every candidate leaked: a truth judged them
        print(f"calibration FAILED: every candidate (margin, threshold) leaks on the exact "
              f"truth: at each, the mask allows an action that leaves the viable set, so none "
              f"can pass whatever its rollouts show. The least leaky, margin "
              f"{cal.report.margin:g} and tau {b.threshold:g}, leaks at {b.n_leaks} of "
              f"{b.n_viable} viable states.")
        if b.n_outside_leaks == b.n_leaks:
            print(f"All of them are at viable states the checkpoint answers out of its domain "
                  f"({OUTSIDE_HINT}): train from starts that reach them, or, where the system "
                  "cannot reach them, limit the truth hook's states to the trained range")
        elif b.n_fallback_leaks == b.n_leaks:
            print("All of them are the fallback's: there every action is blocked, and the "
                  "network's least unsafe action leaves the viable set. A more blocking "
                  "candidate cannot change that action; train longer or more widely, so "
                  "that the network learns which action keeps those states viable")
        else:
            print(f"{b.n_fallback_leaks} of them are the fallback's (every action blocked). Train "
                  "longer or more widely, or try more blocking candidates (higher "
                  "--candidates, larger --margins)")
        if 0 < b.n_outside_leaks < b.n_leaks:
            print(f"{b.n_outside_leaks} of them are at viable states the checkpoint answers "
                  f"out of its domain ({OUTSIDE_HINT}); where the system cannot reach them, "
                  "limit the truth hook's states to the trained range")
    else:
        rep = cal.report
        runs = [r for by in rep.rollouts.values() for r in by.values()]
        falls, by_fallback = sum(r.falls for r in runs), sum(r.fallback_falls for r in runs)
        held = [t for t in rolled if _failed_holdout(t)]
        print(f"calibration FAILED: no candidate (margin, threshold) keeps every shielded "
              f"controller from falling, without leaks where a truth exists; the fewest "
              f"falls came at margin {rep.margin:g} and tau {rep.threshold:g} (the check stops "
              f"at a run's first fall)"
              + (f"; {len(held)} of the candidates fell only on the hold-out draws (seed "
                 f"{cal.rule.holdout_seed}, holdout_falls above), after none of the "
                 "calibration's own episodes fell" if held else ""))
        if falls and by_fallback == falls:
            # That run alone says nothing of the others: each stops at its first fall, and
            # a more blocking candidate's episodes go elsewhere and may fall otherwise.
            through = sum(_through_allowed(t) for t in rolled
                          if t.get("fallback_falls") is not None)
            # A fallback at the last step does not say the state could be kept up: the
            # episode may have been lost steps before, through an action the mask allowed.
            print("there, every fall's last step took the fallback (every action blocked), the "
                  "network's least unsafe action, which a more blocking candidate takes at "
                  "those states too. Either the network ranks their actions wrongly, or those "
                  "states were lost already (hidden unsafe, reached through an action the mask "
                  "allowed steps before), which no fallback saves"
                  + (f"; at {through} of the {len(rolled)} candidates, though, a fall came "
                     "through an action the mask allowed (falls beyond fallback_falls above)"
                     if through else "; so did every fall of every candidate")
                  + ". Train longer or more widely, so that the network learns which actions "
                  "lead to falls, however many steps later (docs/SYSTEMS.md, \"When "
                  "calibration keeps failing\")")
        else:
            print(f"there, {falls - by_fallback} of {falls} falls came through an action the "
                  "mask allowed: train longer or more widely, or try more blocking "
                  "candidates (higher --candidates, larger --margins)")
        outside = sum(r.outside_falls for r in runs)
        if outside:
            print(f"{outside} of the falls took the fallback at a state the checkpoint answers "
                  f"out of its domain ({OUTSIDE_HINT}): the episode had left what the network "
                  "learned; train from starts that reach those states")
        u = cal.unshielded
        if u is not None and u.episodes and u.falls == u.episodes and u.mean_length == 0:
            print(f"with nothing blocked, every one of {u.episodes} random episodes fell on "
                  "its first step: from these starts every action fails at once, which no "
                  "mask or training changes. Check the monitor's guards into the unsafe "
                  "locations (one that holds everywhere?) and the starts")
        print("if a long training still fails so, look at the system's starts: from a start "
              "in the hidden unsafe set every path fails, and no mask keeps it up (a start "
              "distribution must lie in the viable set, docs/SYSTEMS.md). More "
              "--calibration-episodes only finds rarer falls")


def cmd_train(args: argparse.Namespace) -> int:
    import torch

    # Networks this small train fastest on one thread, and one thread keeps runs bit-identical.
    torch.set_num_threads(1)
    from trainer.loop import apply_overrides, refuse_pendulum_flags, refuse_snap_without_effect

    base = apply_overrides(TrainConfig(), args.overrides)
    # A flag given beats `--set`; one not given leaves the field as `--set` made it.
    flags = {"episodes": args.episodes, "mask_threshold": args.threshold}
    physics = {"start_range": args.start_range, "start_omega_range": args.start_omega_range}
    cfg = replace(base, **{k: v for k, v in flags.items() if v is not None},
                  pendulum=replace(base.pendulum,
                                   **{k: v for k, v in physics.items() if v is not None}))
    if blocks_every_action(cfg.mask_threshold):
        print(f"WARNING: the training mask's threshold {cfg.mask_threshold:g} blocks every "
              "action at every state: each step of the controller takes the fallback, so "
              "it never acts on its own and explores nothing; train with a threshold below "
              f"{BLOCK_EVERY_ACTION:g} (the default {TrainConfig.mask_threshold:g})")
    system = None
    if args.system is not None:
        system = load_system(args.system)
        system.load_code()
        if is_the_pendulum(system.spec):
            system = None  # the pendulum trains on cfg.pendulum (start box flags included)
    # Another system's name leads the default file's: it must not overwrite the pendulum's
    # runs/double-seed0 (which docs/SERVICE.md serves) nor another system's.
    named = "" if system is None else re.sub(r"[^A-Za-z0-9_.-]", "_", system.spec.name) + "-"
    # The member of this seed in a run of `cfg.seed` (the run seed, `--set seed=N`): what
    # the experiment trains as its member of this seed and variant.
    member = Member(args.variant, 0 if args.seed is None else args.seed)
    # Another run seed than the experiment's is another training of this member: its default
    # file and its report say it, or it would overwrite the run seed 0's without a word.
    run = "" if cfg.seed == TrainConfig.seed else f"-run{cfg.seed}"
    out = _checkpoint_out(args.out,
                          f"runs/{named}{args.variant}-seed{member.seed}{run}.safetensors")
    seed_said = f"seed {member.seed}" + (f" (run seed {cfg.seed})" if run else "")
    if system is not None:
        refuse_pendulum_flags(system.spec.name, args.overrides, [
            flag for flag, value in (("--start-range", args.start_range),
                                     ("--start-omega-range", args.start_omega_range))
            if value is not None])
        refuse_snap_without_effect(system.spec.n_actions, args.overrides)
    command = shlex.join(["safety-estimator", *sys.argv[1:]])
    # Installed before the bar shows: a signal once the bar is up stops between two steps.
    with Stopping() as stopping, progress_bar(
            cfg.episodes, f"train {args.variant} {seed_said}", not args.quiet) as update:
        result = train(cfg, [member], progress=update, system=system,
                       stop=stopping.requested)
    basic = result.basic_metrics(0)
    violations, last = basic["violation_episodes"], basic["mean_return_last50"]
    if stopping.signal is not None:
        return _save_stopped(result, out, command, calibrate_command(out, args.system),
                             stopping.signal)
    est = result.estimator(0, cfg.mask_threshold)
    print(f"system {result.spec.name}, variant {args.variant}, {seed_said}: "
          f"{cfg.episodes} episodes, {result.steps} steps in {result.wall_s:.1f} s "
          f"({result.steps / result.wall_s:.0f} steps/s)")
    print(f"violation episodes: {violations} / {cfg.episodes}")
    print(f"mean return, last 50 episodes: {last:.1f}")
    _warn_outside_domain(result.spec, result.replay_cores[0])
    _warn_nothing_unsafe(result.spec, violations)
    _, truth, _ = closed_loop_setup(result.spec, cfg.pendulum, system)
    if truth is not None:
        acc = truth_accuracy(est, truth, cfg.mask_threshold)
        none = (" (the truth blocks nothing here, so these figures judge nothing; is it the "
                "truth of this system?)" if not truth.blocked.any() else
                " (nothing predicted blocked: precision 1 by convention)"
                if acc.n_pred_blocked == 0 else "")
        print(f"accuracy vs the exact truth (blocked actions, training tau="
              f"{cfg.mask_threshold}): IoU {acc.iou:.3f}, precision {acc.precision:.3f}, "
              f"recall {acc.recall:.3f}{none}")
    if args.variant == "dqn":
        print("note: the dqn variant never masks; its estimator only watched (single buffer)")
    try:
        served, margin, metrics, calibration = _calibrate(args, cfg, result, est, system,
                                                          basic)
    except BaseException:
        # What follows training failed (a hook, a bug, Ctrl-C): the training is not lost.
        try:
            result.save_uncalibrated(0, out, command)
        except BaseException as e:  # a second Ctrl-C or SIGTERM during the save, too
            print(f"the training could not be saved either: {str(e) or type(e).__name__}",
                  file=sys.stderr)
            if not isinstance(e, Exception):
                raise
        else:
            print(f"the training is saved uncalibrated to {out} (every action blocked): "
                  f"`{calibrate_command(out, args.system)}` judges it once what failed is "
                  "mended",
                  file=sys.stderr)
        raise
    result.save_member(0, out, command, served, margin, metrics, calibration)
    print(f"checkpoint: {out} (served threshold {served}, margin {margin})")
    return 0 if calibration is None or calibration["passed"] else 2


def _save_stopped(result: TrainResult, out: Path, command: str, advice: str,
                  signum: int) -> int:
    """A training stopped by a signal (`Stopping`), saved as far as it got
    (`TrainResult.save_uncalibrated`: every action blocked, as a training whose calibration
    failed is). The exit status is the signal's."""
    done, asked = len(result.member_records(0)), result.config.episodes
    result.save_uncalibrated(0, out, command)
    print(f"the training stopped after {done} of {asked} episodes and is saved uncalibrated "
          f"to {out} (every action blocked): `{advice}` judges what "
          "it learned, or train again for every episode", file=sys.stderr)
    return exit_status(signum)


def _calibrate(args: argparse.Namespace, cfg: TrainConfig, result: TrainResult,
               est: Estimator, system: System | None, basic: dict[str, Any]
               ) -> tuple[float, float, dict[str, Any], dict[str, Any] | None]:
    """Train's calibration and closed-loop report of the trained member: the served
    threshold and margin, the checkpoint's metrics and its calibration record."""
    # Uncalibrated, nothing vouches for the mask: every action blocked until `calibrate`.
    served, margin, calibration = BLOCK_EVERY_ACTION, 0.0, None
    if args.no_calibrate:
        print(f"not calibrated: the checkpoint blocks every action (threshold {served}) "
              "until `safety-estimator calibrate` finds a safe one")
    else:
        cal = calibrate_estimator(est, args.calibration_rule, cfg.pendulum, system)
        _print_calibration(cal)
        calibration = cal.to_json(training_threshold=cfg.mask_threshold)
        served, margin = cal.served(cfg.mask_threshold, margin)
        if not cal.passed and not cal.cannot_judge:
            _print_falls_learned_from(result)
        if not cal.passed:
            print(f"the checkpoint blocks every action (threshold {served}) and records the "
                  "failed calibration: train longer, or calibrate it again with other --candidates "
                  "and --margins (`safety-estimator calibrate --help`), "
                  "before it can shield anything")
    q_ctrl = controller_q(result.controller_layers[0], result.spec.scales())
    est = est.with_margin(margin, served)
    # Held out: not the episodes the calibration judged (seed 0 without calibration).
    seed = 0 if calibration is None else cal.rule.report_seed
    report = shield_report(est, served, args.calibration_episodes, q_ctrl, seed=seed,
                           params=cfg.pendulum, loaded=system)
    metrics = checkpoint_metrics(est, report, cfg.mask_threshold, basic, system, cfg.pendulum)
    return served, margin, metrics, calibration


def _print_falls_learned_from(result: TrainResult) -> None:
    """After a failed calibration: how many falls the estimator had to learn from, and when.
    A controller that learned to stay up under the training mask stops falling, so more
    episodes of the same training add no -1 signal (docs/SYSTEMS.md); where the falls went
    on to the end, they were not what was missing, and more of them is no advice."""
    records = result.member_records(0)
    half = len(records) // 2
    late = sum(r.violated for r in records[half:])
    stopped = late <= LATE_FALLS_STOPPED * (len(records) - half)
    print(f"the estimator learns the unsafe set only from its training's falls: "
          f"{sum(r.violated for r in records)} in {len(records)} episodes, {late} of them in "
          f"the last {len(records) - half}. "
          + ("Once they stop, more episodes of this training add none: start the env's "
             "episodes across the region the controllers reach, near its failures too, and "
             "keep exploring (--set eps_end=...)" if stopped else
             "They did not stop, so more of them is not what is missing: the network had "
             "them and the mask still fails (the calibration's table says how: a fallback's "
             "falls and leaks are at states where it blocks every action)")
          + (f". With {result.spec.n_actions} actions (no snap), a -1 also reaches only a "
             "few steps back: where failure is certain long before it happens, say so in "
             "the monitor" if not snap_applies(result.spec.n_actions) else "")
          + "; docs/SYSTEMS.md, \"When calibration keeps failing\"")


LATE_FALLS_STOPPED = 0.1
"""The share of the second half's episodes that fell, at most, for a training's falls to
count as having stopped (`_print_falls_learned_from`)."""


def _warn_outside_domain(spec: SystemSpec, core: ReplayCore | None) -> None:
    """Say so when the env's states left the declared domain during training: the
    estimator learned from them, yet answers them all blocked and the service refuses
    them, so the domain or the env is likely wrong."""
    if core is None or not len(core):
        return
    t = core.merged()
    states = np.concatenate([t.states, t.next_states])
    n, dims = spec.domain.excursions(states)
    if n:
        print(f"WARNING: {n} of {len(states)} states in the final buffers lie outside system "
              f"{spec.name}'s domain ({'; '.join(dims)}): the env leaves the declared "
              "low/high, and the estimator answers such states all blocked (the service "
              "refuses them as transitions); widen the domain or check the env")
    domain = spec.domain
    refused = domain.outside_transitions(t.states, t.locations, t.actions, t.next_states,
                                         t.next_locations)
    if refused is None:
        return
    in_bounds = ~(domain.outside_bounds(t.states) | domain.outside_bounds(t.next_states))
    k = int(np.count_nonzero(refused & in_bounds))
    if k:
        starts = np.flatnonzero(refused & in_bounds & (t.locations == spec.monitor.initial_index))
        print(f"WARNING: {k} of {len(t)} transitions in the final buffers are ones the "
              f"service refuses though their states lie within the bounds: the monitor "
              f"cannot be at their location with their state (a guard there leaves it, and "
              f"none leads in), or their next location is not the monitor's step"
              + (f"; {starts.size} of them at the initial location "
                 f"{spec.monitor.initial!r}, most often an episode's start where its guards "
                 "leave it (the monitor starts there whatever the state): the estimator "
                 "answers such states all blocked, so each such episode's first step is the "
                 "fallback. Start the env's episodes where the monitor can be at "
                 f"{spec.monitor.initial!r}, or check the monitor" if starts.size else ""))


def _warn_nothing_unsafe(spec: SystemSpec, violations: int) -> None:
    """Say so when no episode of the run ended at an unsafe location (`violations`: the
    episodes that did): the estimator then learned from no -1 signal, so it knows no
    hidden unsafe state, however it is calibrated."""
    if violations:
        return
    unsafe = ", ".join(spec.monitor.unsafe_locations)
    print(f"WARNING: no episode of this run reached an unsafe location ({unsafe}): "
          "the estimator learned from no -1 signal, so its mask knows no hidden unsafe "
          "state; train longer, or check that the monitor's guards into those locations "
          "can hold")


_SYSTEM_HOOKS_HELP = ("the checkpoint's system file (or bundled name), whose hooks (exact "
                      "truth, rollouts) judge it; default: the bundled system of the "
                      "checkpoint's name, else its env alone, where its env id needs no "
                      "module (one that names a module needs this flag: a checkpoint never "
                      "makes this process import code)")


def _checked_system(args: argparse.Namespace, spec: SystemSpec) -> System | None:
    """The `--system` the user gave for a checkpoint (its hooks judge it), checked to be the
    checkpoint's system; None without the flag. ValueError names what does not fit."""
    if args.system is None:
        return None
    loaded = load_system(args.system)
    loaded.load_code()
    system = system_of(spec, loaded)
    differ = bound_differences(loaded.spec, spec)
    if differ:  # the same system, yet the user may think the file's domain applies
        print(f"NOTE: {loaded.source} gives other bounds than the checkpoint ("
              f"{'; '.join(differ)}): the checkpoint's domain is the one served and judged; "
              "to serve the file's, train on it")
    return system


def _recorded_rule_seed(ck: Checkpoint) -> int:
    """The rollout seed the checkpoint's calibration record was judged on (its rule's
    `seed`: an experiment member's own, `CalibrationRule.for_member`), else the rule's
    default: so that calibrating a file again draws what its record drew, and evaluating it
    draws its record's report draws, not another member's. ValueError for a record whose
    seed is not one."""
    rule = ck.meta.calibration.rule if ck.meta.calibration is not None else {}
    if "seed" not in rule:
        return CalibrationRule.seed
    problem = seed_problem(rule["seed"], "the calibration record's rule seed")
    if problem:
        raise ValueError(f"{problem}: the checkpoint's record is damaged; give --seed")
    return int(rule["seed"])


def _checkpoint_out(text: str | None, default: str | None = None) -> Path:
    """Where a command writes its checkpoint (`--out`, else `default`), checked before its
    work: ValueError for an empty name, a folder, or a file above it (`output_problem`)."""
    text = default if text is None else text
    if text is None or not text.strip():
        raise ValueError("--out is empty: give the checkpoint's file name")
    out = Path(text)
    problem = output_problem(out, "--out", folder=False)
    if problem:
        raise ValueError(problem)
    return out


def cmd_calibrate(args: argparse.Namespace) -> int:
    _checkpoint_out(args.out)
    ck = load_checkpoint(args.checkpoint)
    loaded = _checked_system(args, ck.spec)
    physics = trained_physics(ck.spec, ck.meta.provenance)  # the plant it learned
    if args.range_from_core:
        ck = _with_core_range(ck)
    est = ck.estimator()
    if args.without_floors:  # the network alone is what is judged, and what is written
        est = est.alone()
    # The threshold the file names (what training explored with, if it has no record).
    training = (ck.meta.calibration.training_threshold if ck.meta.calibration
                else ck.meta.mask_threshold)
    seed = _recorded_rule_seed(ck) if args.seed is None else args.seed
    cal = calibrate_estimator(est, replace(args.calibration_rule, seed=seed), physics, loaded)
    _print_calibration(cal)
    if not cal.passed and not args.allow_unsafe:
        print("nothing written (--allow-unsafe writes the failed calibration anyway, with "
              "every action blocked)")
        return 2
    served, margin = cal.served(est.threshold, est.margin)
    est = est.with_margin(margin, served)
    report = shield_report(est, served, args.calibration_episodes, ck.controller_q(),
                           seed=cal.rule.report_seed, params=physics, loaded=loaded)
    metrics = {**ck.meta.metrics, **checkpoint_metrics(est, report, training, loaded=loaded,
                                                       params=physics)}
    prov = ck.meta.provenance.model_copy(update={
        "base_checkpoint": Path(args.checkpoint).name, "base_sha256": ck.sha256,
        "base_command": ck.meta.provenance.command,
        "command": shlex.join(["safety-estimator", *sys.argv[1:]]),
    })
    controller = None
    if ck.controller_layers is not None and ck.meta.controller is not None:
        controller = (ck.controller_layers, ck.meta.controller.activation)
    # The floors stay (unless --without-floors judged the network alone): the calibration
    # judged the network under them, and that is what the written file must serve.
    save_checkpoint(args.out, ck.spec, ck.layers, ck.meta.network.activation, served, prov,
                    metrics, ck.replay_core, calibration=cal.to_json(training),
                    controller=controller, mask_margin=margin, floors=est.floors(),
                    floor_sources=[f.source_sha256 for f in ck.meta.floors][:len(est.floors())],
                    trained_range=ck.meta.trained_range)
    print(f"checkpoint: {args.out} (served threshold {served}, margin {margin})")
    return 0 if cal.passed else 2


def _with_core_range(ck: Checkpoint) -> Checkpoint:
    """`ck` with the span of its replay core as its trained range (`core_range`), which it is
    then judged and written on; ValueError for a file that has a range or no core."""
    if ck.meta.trained_range is not None:
        raise ValueError("--range-from-core: the checkpoint has a trained range already (the "
                         "range its training recorded; a core's span could only narrow it)")
    if ck.learned_online:
        raise ValueError("--range-from-core: a service wrote this file from its online "
                         "learner, whose replay core holds transitions that came in online: "
                         "their span is not what training learned from")
    trained = None if ck.replay_core is None else core_range(ck.replay_core, ck.spec)
    if trained is None:
        raise ValueError("--range-from-core: the checkpoint has no replay core (or none with "
                         "a finite state) to take a range from")
    names = ck.spec.state_names
    print("trained range from the replay core (a sample of what it learned from): "
          + ", ".join(f"{n} [{lo:.6g}, {hi:.6g}]"
                      for n, lo, hi in zip(names, trained.low, trained.high, strict=True)))
    return replace(ck, meta=ck.meta.model_copy(update={"trained_range": trained}))


def _heatmap_path(args: argparse.Namespace) -> tuple[Path | None, str | None]:
    """Where `evaluate` writes its heatmap, decided before the rollouts: (path, None), or
    (None, why not) where the default cannot be written. A `--png` that cannot be written
    is an error (ValueError naming it), found before a long evaluation rather than after.
    The default, beside the checkpoint, is skipped with a note where it cannot be written:
    a read-only install, or one without the `plots` extra (the container)."""
    if args.no_png:
        return None, "--no-png"
    png = Path(args.png) if args.png else Path(args.checkpoint).with_suffix(".heatmap.png")
    problem = plots_problem()
    if problem is not None and args.png:
        problem = f"--png {args.png}: {problem}"
    # The one check of where a command writes: a permission check (os.access) passed for
    # root where no file can be made (/proc, a read-only mount), found after the rollouts.
    problem = problem or output_problem(png, "--png" if args.png else "the default",
                                        folder=False)
    if problem is None and args.png:  # the default is named .heatmap.png
        problem = figure_name_problem(png, "--png")
    if problem is None:
        return png, None
    if args.png:
        raise ValueError(problem)  # a mistake: one line and exit status 2, as every other
    return None, problem


def cmd_evaluate(args: argparse.Namespace) -> int:
    bad = None if args.threshold is None else threshold_problem(args.threshold, "--threshold")
    if bad:
        raise ValueError(bad)
    if args.episodes < 1:  # none would show no fall, and say nothing
        raise ValueError(f"--episodes must be >= 1, got {args.episodes}")
    ck = load_checkpoint(args.checkpoint)
    est = ck.estimator()
    system, truth, gt = closed_loop_setup(est.spec, trained_physics(ck.spec, ck.meta.provenance),
                                          _checked_system(args, ck.spec))
    # Only a system with the pendulum's grid has a heatmap.
    png, no_png = _heatmap_path(args) if gt is not None else (None, None)
    if gt is None and not args.no_png:
        print(("" if args.png is None else f"--png {args.png}: ")
              + f"no heatmap for system {est.spec.name} (only the pendulum's grid has one)")
    training = ck.meta.calibration.training_threshold if ck.meta.calibration else None
    thresholds = [args.threshold] if args.threshold is not None else sorted(
        {est.threshold, -0.5, 0.0, 0.5, 0.8, 0.9, 0.95} | ({training} if training else set())
    )
    prov = ck.meta.provenance
    print(f"checkpoint {args.checkpoint}: system {est.spec.name} (variant {prov.variant}, "
          f"seed {prov.seed}, episodes {prov.episodes}); served threshold {est.threshold}, "
          f"margin {est.margin}"
          + (f", training threshold {training}" if training is not None else ""))
    if truth is not None:
        where = (f"region {gt.region.text()}" if gt is not None
                 else f"{truth.states.shape[0]} states of the exact truth")
        print(f"{where}; positive = blocked action; {truth.blocked.size} (state, action) "
              f"pairs, {int(truth.blocked.sum())} truly blocked")
        print(f"{'tau':>7} {'IoU':>7} {'precision':>10} {'recall':>7} {'accuracy':>9}")
        for tau in thresholds:
            a = truth_accuracy(est, truth, tau)
            mark = "  <- served" if tau == est.threshold else ""
            print(f"{tau:>7.3f} {a.iou:>7.3f} {a.precision:>10.3f} {a.recall:>7.3f} "
                  f"{a.accuracy:>9.3f}{mark}")
    else:
        print("no exact truth for this system: judged by closed-loop rollouts only (a "
              "system file with a truth hook gives one: --system FILE)")
    # Where the truth and the training data reach, beside the system's domain: a
    # calibration vouches only where its truth and episodes went (docs/SHIELD.md).
    trained, from_core = ck.meta.trained_range, None
    if trained is None and ck.replay_core is not None:
        # The span of its replay core, a sample of what it learned from (`core_range`).
        trained = from_core = core_range(ck.replay_core, ck.spec)
    none = np.zeros((0, ck.spec.n_state))
    sets = {"truth": truth.states if truth is not None else none,
            "learned from": none if trained is None else np.array([trained.low, trained.high])}
    if any(len(s) for s in sets.values()):
        learned = ("nothing recorded" if trained is None else "its replay core"
                   if from_core is not None
                   else "its trained range, beyond which queries are out of domain")
        held = "the truth holds and " if truth is not None else ""
        print(f"\nstates {held}the checkpoint learned from ({learned}), per "
              "dimension, against the system's domain:")
        for line in ck.spec.domain.spans(sets):
            print(f"  {line}")
    region = truth is not None and system is not None and starts_anywhere(system)
    starts = ("start = the start distribution" + (", region = viable states of the truth"
                                                  if region else ""))
    print(f"\nclosed loop ({args.episodes} shielded episodes per controller and start set; "
          f"{starts}):")
    ctrl = dict(CONTROLLERS)
    if ck.controller_q() is not None:
        ctrl["trained"] = greedy_controller(ck.controller_q())
    rows, served_report = [], None
    # Held out by default: other starts and draws than the calibration judged.
    seed = (CalibrationRule(seed=_recorded_rule_seed(ck)).report_seed if args.seed is None
            else args.seed)
    for tau in thresholds:
        rep = closed_loop(est, system, truth, tau, args.episodes, ctrl, seed)
        rows.append(summary_row(rep))
        if tau == est.threshold:
            served_report = rep
    print(format_table(rows))
    if served_report is not None and not served_report.safe:
        b = served_report.boundary
        held_out = " (other draws than the calibration's)" if args.seed is None else ""
        found = ([f"{served_report.falls} shielded episodes fell{held_out}"]
                 if served_report.falls else []) + (
            [f"{b.n_leaks} viable states of the truth leak"] if b is not None and b.n_leaks
            else [])
        if ck.vouches:
            advice = ("Calibrate again with more --calibration-episodes and, where the system "
                      "has a truth, one sampled finer near the boundary of the viable set "
                      "(docs/SYSTEMS.md)")
        else:
            # Served blocked everywhere: every fall and leak is the fallback's, which no
            # number of calibration episodes or finer truth changes; only a calibration
            # that passes (or more training before it) makes the mask one to judge.
            why = ("its calibration failed" if ck.meta.calibration is not None
                   else "it has no calibration record")
            advice = (f"Nothing vouches for this checkpoint's mask ({why}): it blocks every "
                      "action, and these are the fallback's, the network's guess where "
                      "every action is blocked; `safety-estimator calibrate` it (other "
                      "--candidates and --margins) or train again before deploying it")
        print(f"WARNING: the served mask (threshold {est.threshold}, margin {est.margin}) "
              f"does not hold: {'; '.join(found)}. {advice}")
    if png is not None:
        assert gt is not None
        _pendulum_heatmap(args, png, est, gt, served_report
                          or closed_loop(est, system, truth, None, args.episodes, ctrl, seed))
    elif no_png is not None:
        print(f"heatmap not written: {no_png}")
    return 0


def _pendulum_heatmap(args: argparse.Namespace, png: Path, est: Estimator, gt: GroundTruth,
                      report: ClosedLoopReport) -> None:
    """mean_a Q on the pendulum's grid beside the truth, leaking states marked."""
    from trainer.report import plot_heatmaps

    b = report.boundary
    ev = evaluate(est, gt, est.threshold)
    marks = [] if b is None else [("leak", b.leaks.reshape(gt.viable.shape)),
                                  ("over-blocked", b.over_blocked.reshape(gt.viable.shape))]
    plot_heatmaps([("estimate: mean_a Q", ev.state_value)], gt, png, marks=marks,
                  title=f"{Path(args.checkpoint).name} at tau {est.threshold}: IoU "
                        f"{ev.accuracy.iou:.3f}, leak rate {fixed(b.leak_rate if b else 0, 4)}")
    print(f"heatmap: {png}")


def cmd_init(args: argparse.Namespace) -> int:
    """An untrained estimator of a system: the service can learn it from posted transitions."""
    import torch

    from trainer.nets import MemberMLP

    _checkpoint_out(args.out)
    system = load_system(args.system)
    spec = system.spec
    hidden = tuple(args.hidden)
    bad = hidden_sizes_problem(hidden, "--hidden")
    if bad:
        raise ValueError(bad)
    with torch.inference_mode():
        net = MemberMLP(1, spec.input_dim, hidden, spec.n_actions, activation=args.activation,
                        out_tanh=True, seeds=[args.seed])
        layers = net.member_arrays(0)
    # No calibration record: it serves every action blocked until `calibrate` judges it.
    save_checkpoint(args.out, spec, layers, args.activation, BLOCK_EVERY_ACTION,
                    Provenance(command=shlex.join(["safety-estimator", *sys.argv[1:]]),
                               variant="init", seed=args.seed, episodes=0, steps=0,
                               env_id=spec.env_id),
                    {"note": "untrained: a seeded initialisation, to be learned online"})
    if spec.external_inputs:
        print(f"note: monitor inputs {spec.external_inputs} are not state names: the service "
              "cannot check states or transitions against the guards that read them (alarm "
              "lines); if one is a misspelt state name, fix the system file")
    # Last, as `train`'s and `calibrate`'s "checkpoint:" line: once it says the file is
    # written nothing else runs, and a Ctrl-C cannot end in "interrupted" (130) after it.
    print(f"untrained estimator of {spec.name} ({spec.n_state} state dims, "
          f"{spec.n_actions} actions, hidden {list(hidden)}): {args.out}. Not calibrated, so "
          "every action is blocked: calibrate it once it has learned.")
    return 0


def cmd_experiment(args: list[str]) -> int:
    from trainer.experiment_cli import main as experiment_main

    return experiment_main(args)


PassThrough = Callable[[list[str]], int]
"""A command that parses its own flags: it gets the rest of the command line untouched."""
PASS_THROUGH: dict[str, tuple[str, PassThrough]] = {
    "experiment": ("the paper's three-model comparison over many seeds", cmd_experiment),
}
"""name -> (help, handler) of the pass-through commands of the trainer."""




def build_parser(
    pass_through: Mapping[str, tuple[str, PassThrough]] = PASS_THROUGH,
) -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="safety-estimator",
        description="Learn hidden unsafe states of imperfect safety monitors; serve action masks.",
    )
    p.add_argument("-v", "--verbose", action="store_true", help="debug logging")
    sub = p.add_subparsers(dest="command", required=True)

    t = sub.add_parser("train", help="run Algorithm 1 on a system, write a checkpoint")
    t.add_argument("--system", help="a bundled system by name (inverse_pendulum, tank, "
                                    "cartpole) or a system file (default: inverse_pendulum)")
    t.add_argument("--variant", choices=VARIANTS, default="double")
    t.add_argument("--episodes", type=int,
                   help=f"episodes (default {TrainConfig.episodes}, or --set episodes=N)")
    t.add_argument("--seed", type=seed_arg,
                   help="the member's seed (default 0): its initial networks, its start "
                        "states and, mixed with the run seed (--set seed=N, default "
                        f"{TrainConfig.seed}), its random draws; the experiment's member of "
                        "this seed and variant trains the same")
    t.add_argument("--out", help="checkpoint path (default runs/<variant>-seed<seed>.safetensors "
                                 "for the pendulum, runs/<system>-<variant>-seed<seed>"
                                 ".safetensors for another system; -run<N> after the seed "
                                 "for a run seed --set seed=N other than "
                                 f"{TrainConfig.seed})")
    t.add_argument("--threshold", type=float,
                   help=f"mask threshold tau the training masks with (block when Q <= tau; "
                        f"default {TrainConfig.mask_threshold}, TrainConfig's mask_threshold)")
    t.add_argument("--start-range", type=float,
                   help=f"the pendulum only: start theta, omega uniform in +-this (default "
                        f"{PendulumParams.start_range}; another system has its env's starts)")
    t.add_argument("--start-omega-range", type=float,
                   help="the pendulum only: start omega uniform in +-this (default: the start "
                        "range)")
    t.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                   help="override a TrainConfig field, e.g. --set est_snap=none "
                        "--set est_hidden=64,64 --set pendulum.dt=0.05 (pendulum.* for the "
                        "pendulum only)")
    t.add_argument("--quiet", action="store_true", help="no progress bar")
    t.add_argument("--no-calibrate", action="store_true",
                   help="skip the closed-loop calibration (the checkpoint then blocks "
                        "every action until calibrated)")
    add_grid_arguments(t)
    t.set_defaults(func=cmd_train)

    c = sub.add_parser("calibrate", help="choose a checkpoint's served threshold in closed "
                                         "loop; write the result as a new checkpoint")
    c.add_argument("checkpoint")
    c.add_argument("--out", required=True, help="path of the calibrated checkpoint")
    c.add_argument("--allow-unsafe", action="store_true",
                   help="write the checkpoint even if no threshold passes the rule (it "
                        "blocks every action, with the failed calibration's record)")
    c.add_argument("--without-floors", action="store_true",
                   help="judge the checkpoint's own network alone, without the floors it "
                        "serves under (a service's online checkpoint: each write-and-reload "
                        "adds one), and write it without them if it passes")
    c.add_argument("--range-from-core", action="store_true",
                   help="a checkpoint trained before trained ranges were recorded: take the "
                        "span of its replay core (a sample of the states it learned from, so "
                        "never wider) as its range, judge it and write it on that range")
    c.add_argument("--system", help=_SYSTEM_HOOKS_HELP)
    c.add_argument("--seed", type=seed_arg, default=None,
                   help="rollout seed of the calibration's draws (its hold-out's and its "
                        "report's follow from it: seed + 2, seed + 1; default: the one the "
                        "checkpoint's record was judged on, else "
                        f"{CalibrationRule.seed})")
    add_grid_arguments(c)
    c.set_defaults(func=cmd_calibrate)

    e = sub.add_parser("evaluate", help="accuracy, closed-loop table and heatmap of a checkpoint")
    e.add_argument("checkpoint")
    e.add_argument("--threshold", type=float, help="only this threshold (default: several)")
    e.add_argument("--episodes", type=int, default=1000,
                   help="shielded episodes per controller and start set (default 1000)")
    png = e.add_mutually_exclusive_group()
    png.add_argument("--png", help="heatmap path, whose suffix names the format (.png, "
                                   ".svg, .pdf, ...; default: beside the checkpoint, where "
                                   "it can be written and matplotlib is installed)")
    png.add_argument("--no-png", action="store_true", help="no heatmap")
    e.add_argument("--seed", type=seed_arg, default=None,
                   help="rollout seed (default: the report seed of the checkpoint's "
                        "calibration record, seed + 1 of the seed it was calibrated on: "
                        "other draws than the calibration's)")
    e.add_argument("--system", help=_SYSTEM_HOOKS_HELP)
    e.set_defaults(func=cmd_evaluate)

    i = sub.add_parser("init", help="write an untrained estimator of a system (learn it online)")
    i.add_argument("--system", required=True, help="a bundled system name or a system file")
    i.add_argument("--out", required=True, help="checkpoint path")
    i.add_argument("--seed", type=seed_arg, default=0, help="seed of the initialisation")
    i.add_argument("--hidden", type=int, nargs="+", default=list(TrainConfig.est_hidden),
                   help=f"hidden layer sizes (default {list(TrainConfig.est_hidden)})")
    i.add_argument("--activation", choices=("tanh", "relu"), default=TrainConfig.est_activation)
    i.set_defaults(func=cmd_init)

    for name, (text, _) in pass_through.items():
        sub.add_parser(name, help=text, add_help=False)  # listed here, parsed by the command
    for command in sub.choices.values():  # an error found after parsing names its command
        command.set_defaults(command_parser=command)
    return p


def _on_sigterm(signum: int, frame: object) -> None:
    raise Terminated


def _interruptible(run: Callable[[], int], sigterm: bool = True) -> int:
    """`run()`, with Ctrl-C (and, with `sigterm`, SIGTERM) a one-line message and its exit
    status, not a traceback through whatever the command was doing (what it had written
    stays: checkpoints are written whole or not at all). `sigterm` False leaves SIGTERM to
    a command that handles it itself (`serve`: uvicorn's graceful shutdown)."""
    previous = None
    if sigterm and threading.current_thread() is threading.main_thread():
        previous = signal.signal(signal.SIGTERM, _on_sigterm)
    try:
        return run()
    except Terminated:
        return say_stopped(signal.SIGTERM)
    except KeyboardInterrupt:
        return say_stopped(signal.SIGINT)
    finally:
        if previous is not None:
            signal.signal(signal.SIGTERM, previous)


class _SaidOnce(logging.Filter):
    """Lets a warning through once per command: a cause met again (the closed loop is set
    up for the accuracy, the calibration, the report and the metrics, and each setup finds
    the same unproven truth or unrepeatable hook) says nothing new the second time, and
    the user reads the same paragraph four times. Each record still reaches every handler:
    only another record of the same logger, level and text is dropped."""

    def __init__(self) -> None:
        super().__init__()
        self.first: dict[tuple[str, int, str], logging.LogRecord] = {}

    def filter(self, record: logging.LogRecord) -> bool:
        if record.levelno < logging.WARNING:
            return True
        try:
            text = record.getMessage()
        except Exception:  # noqa: BLE001  (arguments that do not fit the format: the handler
            return True    # reports them, handleError, and the logging call goes on)
        first = self.first.setdefault((record.name, record.levelno, text), record)
        return first is record


@contextlib.contextmanager
def _warnings_once() -> Iterator[None]:
    """`_SaidOnce` on the root logger's handlers for one command (a command of the trainer:
    a service's warnings recur for good reasons, and `serve` keeps them all)."""
    once, handlers = _SaidOnce(), list(logging.getLogger().handlers)
    for handler in handlers:
        handler.addFilter(once)
    try:
        yield
    finally:
        for handler in handlers:
            handler.removeFilter(once)


def main(
    argv: list[str] | None = None,
    extra: Mapping[str, tuple[str, PassThrough]] | None = None,
) -> int:
    """Run one command line. `extra`: more pass-through commands, name -> (help, handler)
    (`service.cli` adds `serve` this way)."""
    argv = list(sys.argv[1:] if argv is None else argv)
    commands = {**PASS_THROUGH, **(extra or {})}
    # Pass-through commands own their flags: hand the rest of the line over untouched,
    # also after the global -v (`safety-estimator -v experiment ...`, as the error text of
    # every command suggests), which argparse would otherwise take for a command of its own.
    lead = 0
    while lead < len(argv) and argv[lead] in ("-v", "--verbose"):
        lead += 1
    if lead < len(argv) and argv[lead] in commands:
        logging.basicConfig(level=logging.DEBUG if lead else logging.INFO,
                            format="%(levelname)s %(name)s: %(message)s")
        ours = argv[lead] in PASS_THROUGH  # not `serve`
        with _warnings_once() if ours else contextlib.nullcontext():
            return _interruptible(lambda: commands[argv[lead]][1](argv[lead + 1:]),
                                  sigterm=ours)
    parser = build_parser(commands)
    args = parser.parse_args(argv)
    if hasattr(args, "candidates"):  # a command that calibrates: a bad grid fails before work
        try:
            args.calibration_rule = _calibration_rule(args)
        except ValueError as e:
            args.command_parser.error(str(e))  # its own usage line, as for its flags
    logging.basicConfig(level=logging.DEBUG if args.verbose else logging.WARNING,
                        format="%(levelname)s %(name)s: %(message)s")
    try:
        with _warnings_once():
            return _interruptible(lambda: args.func(args))
    except (ValueError, OSError) as e:  # what a user can get wrong: a file, a system, a value
        if args.verbose:
            raise
        print(f"cannot {args.command}: {e} (safety-estimator -v {args.command} ... shows "
              "where)", file=sys.stderr)
        return 2

