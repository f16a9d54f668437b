"""Figures (matplotlib, Agg) and tables of the project's results."""

from __future__ import annotations

import importlib.util
import shutil
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from trainer.checkpoint import write_whole
from trainer.groundtruth import GroundTruth
from trainer.stats import bound_text, fixed, mean_band, zero_event_trials, zero_events_bound

NO_MATPLOTLIB = ("figures need matplotlib: pip install 'safety-estimator[plots]' "
                 "(or pip install matplotlib)")
"""What a command that draws says where the `plots` extra is not installed."""


def plots_problem() -> str | None:
    """Why this install cannot draw figures (`NO_MATPLOTLIB`), or None where it can; asked
    before a long run whose output has figures, not when the first one is drawn."""
    return None if importlib.util.find_spec("matplotlib") is not None else NO_MATPLOTLIB


def figure_name_problem(path: Path, flag: str) -> str | None:
    """Why matplotlib would not write a figure at `path`, or None: it takes the format
    from the suffix, so a name without one is written with ".png" added (elsewhere than
    the command says) and an unknown suffix fails only when the figure is drawn, after the
    work. Asked where matplotlib is installed (`plots_problem` first)."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg

    formats = sorted(FigureCanvasAgg.get_supported_filetypes())
    known = ", ".join(f".{f}" for f in formats)
    suffix = path.suffix.lower()
    if not suffix:
        return f"{flag} {path} has no suffix, which names the figure's format: give one of " \
               f"{known}"
    if suffix[1:] not in formats:
        return f"{flag} {path}: {path.suffix!r} is not a figure format; give one of {known}"
    return None


def _pyplot():
    try:
        import matplotlib
    except ImportError as e:  # figures are an extra: say how to get them
        raise SystemExit(NO_MATPLOTLIB) from e

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def plot_heatmaps(
    panels: Sequence[tuple[str, np.ndarray]], gt: GroundTruth, path: Path, title: str = "",
    marks: Sequence[tuple[str, np.ndarray]] = (),
) -> Path:
    """mean_a Q over (theta, omega) for each panel, beside the ground truth (Figure 2b).

    Colours as in the paper: blue = +1 (safe), red = -1 (unsafe). `marks`: (label,
    bool grid) pairs drawn as points on every panel, e.g. the states where the mask leaks.
    """
    plt = _pyplot()
    items = [*panels, ("ground truth (exact)", gt.state_value)]
    fig, axes = plt.subplots(1, len(items), figsize=(3.2 * len(items), 3.2), squeeze=False)
    extent = (gt.theta[0], gt.theta[-1], gt.omega[0], gt.omega[-1])
    im = None
    for ax, (name, values) in zip(axes[0], items, strict=True):
        im = ax.imshow(values.T, origin="lower", extent=extent, aspect="auto", cmap="RdBu",
                       vmin=-1, vmax=1)
        ax.set_title(name, fontsize=9)
        ax.set_xlabel("theta [rad]")
        for (label, where), colour in zip(marks, ("#ffd400", "#00c000"), strict=False):
            i, j = np.nonzero(where)
            ax.scatter(gt.theta[i], gt.omega[j], s=2, c=colour, marker="s", linewidths=0,
                       label=f"{label} ({i.size})")
    if marks:
        axes[0][0].legend(fontsize=7, loc="lower left", markerscale=3)
    axes[0][0].set_ylabel("omega [rad/s]")
    if im is not None:
        fig.colorbar(im, ax=axes[0].tolist(), shrink=0.8, label="mean_a Q")
    if title:
        fig.suptitle(title, fontsize=10)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110, bbox_inches="tight")
    plt.close(fig)
    return path


# --------------------------------------------------------------------------
# Experiment figures (trainer/experiment.py)
# --------------------------------------------------------------------------

VARIANT_STYLE = {
    "dqn": {"color": "#555555", "label": "DQN"},
    "single": {"color": "#d95f02", "label": "DQN + estimator, single buffer"},
    "double": {"color": "#1b6ac9", "label": "DQN + estimator, double buffer"},
}


def _style(variant: str) -> dict[str, str]:
    return VARIANT_STYLE.get(variant, {"color": "black", "label": variant})


def moving_average(x: np.ndarray, window: int) -> np.ndarray:
    """Trailing moving average along the last axis; the first points average what exists."""
    x = np.asarray(x, dtype=np.float64)
    c = np.cumsum(x, axis=-1)
    out = c.copy()
    out[..., window:] = c[..., window:] - c[..., :-window]
    counts = np.minimum(np.arange(1, x.shape[-1] + 1), window)
    return out / counts


def plot_rewards(
    rewards: dict[str, np.ndarray],
    violated: dict[str, np.ndarray],
    path: Path,
    smooth: int = 10,
    paper_violations: dict[str, float] | None = None,
    title: str = "",
) -> Path:
    """Figure 4 across seeds: episode reward (left) and cumulative violation episodes (right).

    `rewards[variant]` and `violated[variant]` (bool) are (seeds, episodes).
    Lines are seed means, bands 95% t intervals of the mean. Rewards are
    smoothed per seed with a trailing `smooth`-episode average first: a single
    episode is 200 or a fall, and the raw seed mean is too jagged to compare
    models by eye. The paper's violation counts (one run per model) are drawn
    at its last episode for reference.
    """
    plt = _pyplot()
    fig, (ax_r, ax_v) = plt.subplots(1, 2, figsize=(12, 4.2))
    for variant, r in rewards.items():
        st = _style(variant)
        episodes = np.arange(1, r.shape[1] + 1)
        mean, lo, hi = mean_band(moving_average(r, smooth))
        ax_r.plot(episodes, mean, color=st["color"], label=st["label"], lw=1.4)
        ax_r.fill_between(episodes, lo, hi, color=st["color"], alpha=0.2, lw=0)
        cum = np.cumsum(violated[variant], axis=1)
        mean, lo, hi = mean_band(cum)
        ax_v.plot(episodes, mean, color=st["color"], label=st["label"], lw=1.4)
        ax_v.fill_between(episodes, lo, hi, color=st["color"], alpha=0.2, lw=0)
        if paper_violations and variant in paper_violations:
            ax_v.plot([r.shape[1]], [paper_violations[variant]], marker="*", ms=12,
                      color=st["color"], ls="none", markeredgecolor="black")
    ax_r.axhline(200, color="black", lw=0.6, ls=":")
    ax_r.set_xlabel("episode")
    ax_r.set_ylabel(f"episode reward ({smooth}-episode moving average)")
    ax_r.set_ylim(0, 210)
    ax_r.legend(loc="lower right", fontsize=8)
    ax_r.set_title("episode reward: mean across seeds, 95% CI band", fontsize=10)
    ax_v.set_xlabel("episode")
    ax_v.set_ylabel("episodes with a violation so far")
    ax_v.set_title("cumulative violation episodes (stars: the paper's single runs)", fontsize=10)
    if title:
        fig.suptitle(title, fontsize=10)
    return _save(fig, path)


def plot_heatmap_grid(
    rows: Sequence[tuple[str, Sequence[tuple[str, np.ndarray]]]],
    gt: GroundTruth,
    path: Path,
    title: str = "",
) -> Path:
    """Figures 5 and 6: rows of mean_a Q heatmaps (e.g. one seed; the seed mean), plus the truth.

    Each row is (row label, [(panel title, (n_theta, n_omega) values), ...]);
    the last column is the exact ground truth (Figure 2b) on every row, so each
    estimate sits beside the answer. Colours as in the paper: blue +1, red -1.
    """
    plt = _pyplot()
    n_rows = len(rows)
    n_cols = max(len(panels) for _, panels in rows) + 1
    fig, axes = plt.subplots(n_rows, n_cols, figsize=(2.6 * n_cols, 2.9 * n_rows),
                             squeeze=False, sharex=True, sharey=True)
    extent = (gt.theta[0], gt.theta[-1], gt.omega[0], gt.omega[-1])
    im = None
    for i, (label, panels) in enumerate(rows):
        items = [*panels, ("ground truth (exact)", gt.state_value)]
        for j in range(n_cols):
            ax = axes[i][j]
            if j >= len(items):
                ax.axis("off")
                continue
            name, values = items[j]
            im = ax.imshow(values.T, origin="lower", extent=extent, aspect="auto", cmap="RdBu",
                           vmin=-1, vmax=1)
            ax.set_title(name, fontsize=8)
            if i == n_rows - 1:
                ax.set_xlabel("theta [rad]", fontsize=8)
        axes[i][0].set_ylabel(f"{label}\nomega [rad/s]", fontsize=8)
    if im is not None:
        fig.colorbar(im, ax=axes.ravel().tolist(), shrink=0.8, label="mean_a Q")
    if title:
        fig.suptitle(title, fontsize=10)
    return _save(fig, path)


def plot_accuracy(
    curves: dict[str, tuple[np.ndarray, dict[str, np.ndarray]]], path: Path, title: str = ""
) -> Path:
    """Estimator accuracy against the ground truth over episodes: IoU, recall, precision,
    and the closed loop's leak rate (at the training threshold).

    `curves[variant] = (episodes, {metric: (seeds, points)})`; mean and 95% band.
    """
    plt = _pyplot()
    metrics = tuple(m for m in ("iou", "recall", "precision", "leak_rate")
                    if all(m in vals for _, vals in curves.values()))
    fig, axes = plt.subplots(1, len(metrics), figsize=(4.2 * len(metrics), 3.6))
    for ax, metric in zip(axes, metrics, strict=True):
        for variant, (episodes, values) in curves.items():
            st = _style(variant)
            mean, lo, hi = mean_band(values[metric])
            ls = "--" if variant == "dqn" else "-"
            label = st["label"] + (" (watches, never masks)" if variant == "dqn" else "")
            ax.plot(episodes, mean, color=st["color"], ls=ls, marker=".", label=label, lw=1.3)
            ax.fill_between(episodes, lo, hi, color=st["color"], alpha=0.2, lw=0)
        ax.set_title(metric.replace("_", " "), fontsize=10)
        ax.set_xlabel("episode")
        ax.set_ylim(0, 1.02 if metric != "leak_rate" else None)
        ax.grid(alpha=0.3)
    axes[0].set_ylabel("blocked (state, action) pairs vs ground truth")
    axes[0].legend(fontsize=7, loc="lower right")
    if title:
        fig.suptitle(title, fontsize=10)
    return _save(fig, path)


def plot_threshold_sweep(
    thresholds: Sequence[float],
    violations: np.ndarray,
    accuracy: dict[str, np.ndarray],
    path: Path,
    posthoc: dict[str, np.ndarray] | None = None,
    title: str = "",
    default: float | None = None,
) -> Path:
    """Violations (left) and final accuracy (right) of the double buffer per mask threshold.

    `violations` is (seeds, thresholds); `accuracy[metric]` likewise. `posthoc`
    (optional): accuracy of the main run's final estimators re-evaluated at each
    threshold without retraining, drawn dashed, to separate what the estimator
    learned from how the threshold shaped its training data.
    """
    plt = _pyplot()
    tau = np.asarray(thresholds, dtype=np.float64)
    fig, (ax_v, ax_a) = plt.subplots(1, 2, figsize=(11, 4))
    mean, lo, hi = mean_band(violations)
    ax_v.errorbar(tau, mean, yerr=[mean - lo, hi - mean], marker="o", capsize=3,
                  color=_style("double")["color"])
    ax_v.set_xlabel("mask threshold tau (block when Q <= tau), used during training")
    ax_v.set_ylabel("violation episodes (mean, 95% CI)")
    ax_v.grid(alpha=0.3)
    colours = {"iou": "#1b6ac9", "recall": "#1b9e77", "precision": "#d95f02"}
    for metric, values in accuracy.items():
        mean, lo, hi = mean_band(values)
        ax_a.errorbar(tau, mean, yerr=[mean - lo, hi - mean], marker="o", capsize=3,
                      color=colours.get(metric), label=f"{metric} (trained at tau)")
        if posthoc and metric in posthoc:
            ax_a.plot(tau, posthoc[metric].mean(axis=0), ls="--", color=colours.get(metric),
                      label=f"{metric} (main run, evaluated at tau)")
    ax_a.set_xlabel("mask threshold tau")
    ax_a.set_ylabel("final accuracy vs ground truth")
    ax_a.set_ylim(0, 1.02)
    ax_a.grid(alpha=0.3)
    if default is not None:
        for ax in (ax_v, ax_a):
            ax.axvline(default, color="black", lw=0.8, ls=":", label="default tau")
    ax_a.legend(fontsize=7)
    if title:
        fig.suptitle(title, fontsize=10)
    return _save(fig, path)


def _save(fig, path: Path) -> Path:
    plt = _pyplot()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110, bbox_inches="tight")
    plt.close(fig)
    return path


# --------------------------------------------------------------------------
# Tables
# --------------------------------------------------------------------------


def markdown_table(headers: Sequence[str], rows: Sequence[Sequence[object]]) -> str:
    """A GitHub-flavoured markdown table; cells are str()-ed, numbers right-aligned."""
    def cell(v: object) -> str:
        return str(v).replace("|", "\\|")

    aligns = []
    for j in range(len(headers)):
        numeric = all(isinstance(r[j], int | float) for r in rows) if rows else False
        aligns.append("---:" if numeric else "---")
    lines = ["| " + " | ".join(cell(h) for h in headers) + " |",
             "| " + " | ".join(aligns) + " |"]
    lines += ["| " + " | ".join(cell(v) for v in r) + " |" for r in rows]
    return "\n".join(lines)


def field_docs(cls: type) -> dict[str, str]:
    """Attribute docstrings of a dataclass (the string literal under each field), by name.

    They are the documentation of every hyperparameter; reading them from the
    source keeps the report's hyperparameter table and TrainConfig in step.
    """
    import ast
    import inspect
    import textwrap

    try:
        tree = ast.parse(textwrap.dedent(inspect.getsource(cls)))
    except (OSError, TypeError):
        return {}
    docs: dict[str, str] = {}
    body = tree.body[0].body if tree.body and isinstance(tree.body[0], ast.ClassDef) else []
    for prev, node in zip(body, body[1:], strict=False):
        if (isinstance(prev, ast.AnnAssign) and isinstance(prev.target, ast.Name)
                and isinstance(node, ast.Expr) and isinstance(node.value, ast.Constant)
                and isinstance(node.value.value, str)):
            docs[prev.target.id] = " ".join(node.value.value.split())
    return docs


# --------------------------------------------------------------------------
# The experiment's report (tables and text from summary.json's dict)
# --------------------------------------------------------------------------

DISCUSSION_BEGIN = "<!-- BEGIN DISCUSSION (kept when the file is regenerated) -->"
DISCUSSION_END = "<!-- END DISCUSSION -->"



def _f(x: float | None, nd: int = 1) -> str:
    return "n/a" if x is None or (isinstance(x, float) and not np.isfinite(x)) else fixed(x, nd)


def _ci(d: dict[str, Any], nd: int = 1) -> str:
    lo, hi = d.get("ci95", [None, None])
    return "n/a" if lo is None else f"[{lo:.{nd}f}, {hi:.{nd}f}]"


def _pct(x: float | None) -> str:
    return "n/a" if x is None else f"{100 * x + 0.0:+.1f}%"  # + 0.0: no "-0.0%"


def _pct_ci(ci: Sequence[float | None]) -> str:
    return "n/a" if ci[0] is None else f"[{_pct(ci[0])}, {_pct(ci[1])}]"


def _change_ci(comp: dict[str, Any]) -> str:
    """The interval of a comparison's change against its base, (other - base) / base: its
    reduction's interval (`trainer.stats.reduction_ci`) negated."""
    return _pct_ci([-c if c is not None else None for c in comp["reduction_ci95"]][::-1])


PAPER_START_SETS = "start = the paper's start box, region = viable states of the region"
"""The closed loop's start sets of a pendulum run (a summary written before its definitions
named them)."""

NAMES = {"dqn": "DQN", "single": "DQN + estimator, single buffer",
         "double": "DQN + estimator, double buffer"}


def after_exploration(summary: dict[str, Any]) -> dict[str, dict[str, Any]] | None:
    """Each model's violation episodes once exploration is over, or None where the run has
    no such episode (it ended while the controller still explored) or the summary is from
    before they were recorded: what the table and the findings say, or both leave out."""
    late = {k: s["violation_episodes_after_exploration"]
            for k, s in summary["variants"].items()
            if "violation_episodes_after_exploration" in s}
    # A summary written before "episodes" was recorded put from_episode past the run's end
    # where it had none after exploration: the same test reads both.
    if not late or next(iter(late.values()))["from_episode"] > \
            summary["experiment_config"]["episodes"]:
        return None
    return late


def exploration_note(summary: dict[str, Any]) -> str | None:
    """Why the violation table has no column of the episodes once exploration is over,
    where the run ended first (None where it has one, or records no exploration)."""
    late = next(iter(summary["variants"].values())).get(
        "violation_episodes_after_exploration")
    if late is None or after_exploration(summary) is not None:
        return None
    runs = summary["experiment_config"]["episodes"]
    return (f"No count once exploration is over: every episode of this run explored "
            f"(epsilon reaches its final rate at episode {late['from_episode']}; the run "
            f"has {runs}).")


def violation_table(summary: dict[str, Any]) -> str:
    """Table 1: violation episodes per model, against the paper."""
    paper = summary.get("paper")  # None: another system than the paper's pendulum
    pv = paper["violation_episodes"] if paper else {}
    pr = paper["reduction_vs_dqn"] if paper else {}
    rows = []
    late = after_exploration(summary)  # None: no episode of the run came after it
    for v, s in summary["variants"].items():
        d = s["violation_episodes"]
        comp = summary["comparisons"].get(f"{v}_vs_dqn")
        row = [
            NAMES.get(v, v), f"{_f(d['mean'])} ± {_f(d['sd'])}", _ci(d),
            f"{_f(d['min'], 0)}-{_f(d['max'], 0)}",
            _pct(-comp["reduction"]) if comp else "-",
            _change_ci(comp) if comp else "-",
        ]
        if late is not None:
            a = late[v]
            row.append(f"{_f(a['mean'])} ± {_f(a['sd'])} (max {_f(a['max'], 0)})")
        rows.append([row[0], pv.get(v, "n/a"), *row[1:], _pct(-pr[v]) if v in pr else "-"]
                    if paper else row)
    n = next(iter(summary["variants"].values()))["violation_episodes"]["n"]
    ours = [f"ours: mean ± sd ({n} seeds)" if paper else f"mean ± sd ({n} seeds)", "95% CI",
            "min-max", "change vs DQN", "95% CI (paired, delta method)"]
    if late is not None:
        first = next(iter(late.values()))["from_episode"]
        ours.append(f"of them from episode {first} (exploration over)")
    return markdown_table(["model", "paper (1 run)", *ours, "paper's change"] if paper
                          else ["model", *ours], rows)


def per_seed_table(summary: dict[str, Any]) -> str:
    """Each seed's violation episodes and convergence episode per model, and whether its
    shield calibrated: the figures the tables above describe, to recompute them from."""
    variants = summary["variants"]
    cl = (summary.get("closed_loop") or {}).get("variants", {})
    passed = {v: {r["seed"]: r["calibrated"] for r in e.get("per_seed", [])}
              for v, e in cl.items()}
    seeds = next(iter(variants.values()))["seeds"]
    rows = []
    for i, seed in enumerate(seeds):
        row: list[object] = [seed]
        row += [variants[v]["violation_episodes"]["per_seed"][i] for v in variants]
        row += ["-" if (c := variants[v]["convergence_episode"]["per_seed"][i]) is None else c
                for v in variants]
        row += [{True: "yes", False: "no"}.get(passed[v].get(seed), "-") for v in passed]
        rows.append(row)
    short = {v: NAMES.get(v, v).replace("DQN + estimator, ", "") for v in variants}
    return markdown_table(
        ["seed", *(f"violations: {short[v]}" for v in variants),
         *(f"convergence: {short[v]}" for v in variants),
         *(f"calibrated: {short.get(v, v)}" for v in passed)], rows)


def _paper_says(summary: dict[str, Any], key: str) -> str:
    """' Paper: ...' for a table's note where the run is the paper's system, else ''."""
    paper = summary.get("paper")
    return f" Paper: {paper[key]}." if paper else ""


def paired_table(summary: dict[str, Any]) -> str:
    rows = []
    for name, c in summary["comparisons"].items():
        b, a = name.split("_vs_")
        d = c["difference"]
        rows.append([f"{a} - {b}", f"{_f(d['mean'])} ± {_f(d['sd'])}", _ci(d),
                     f"{c['seeds_better']} / {c['seeds_equal']} / {c['seeds_worse']}"])
    return markdown_table(
        ["paired difference of violation episodes (per seed)", "mean ± sd",
         "95% CI (paired t)", "seeds where the second model is better / equal / worse"], rows)


def _final_window(summary: dict[str, Any]) -> int:
    """The episodes the final return averages: a run shorter than final_window averages all
    of its episodes (a summary from before the window was recorded so: the same)."""
    ec = summary["experiment_config"]
    return min(ec["final_window"], ec["episodes"])


def convergence_table(summary: dict[str, Any]) -> str:
    defs, ec = summary["definitions"], summary["experiment_config"]
    # A summary from before the level was recorded: the pendulum's learned_return.
    level = summary.get("final_return_level", ec["learned_return"])
    rows = []
    for v, s in summary["variants"].items():
        c = s["convergence_episode"]
        fr = s["final_return"]
        rows.append([
            NAMES.get(v, v), f"{c['reached']} / {c['of']}",
            _f(c["median"], 0) if c["median"] is not None else "not reached",
            f"{_f(c['reached_mean'])} ± {_f(c['reached_sd'])}" if c["reached"] else "n/a",
            _ci({"ci95": c["reached_ci95"]}), f"{_f(fr['mean'])} ± {_f(fr['sd'])}",
        ] + ([] if level is None else [f"{s['learned_seeds']} / {c['of']}"]))
    return markdown_table(
        ["model", "seeds converged", "median episode", "mean ± sd (converged seeds)",
         "95% CI", f"final return ({_final_window(summary)} ep.)"]
        + ([] if level is None else [f"seeds with final return >= {level:g}"]),
        rows) + f"\n\nConvergence episode: {defs['convergence_episode']}." \
        + _paper_says(summary, "convergence")


def accuracy_table(summary: dict[str, Any]) -> str:
    rows = []
    for v, s in summary["variants"].items():
        a = s["final_accuracy"]
        iou = a["iou"]
        note = " (watches only)" if v == "dqn" else ""
        rows.append([
            NAMES.get(v, v) + note, f"{_f(iou['mean'], 3)} ± {_f(iou['sd'], 3)}",
            _ci(iou, 3), f"{_f(iou['min'], 3)} (seed {iou.get('worst_seed', 'n/a')})",
            f"{_f(a['precision']['mean'], 3)} (min {_f(a['precision']['min'], 3)})",
            f"{_f(a['recall']['mean'], 3)} (min {_f(a['recall']['min'], 3)})",
            f"{_f(a['pred_over_true_blocked']['mean'], 2)}",
        ])
    first = next(iter(summary["variants"].values()))["final_accuracy"]
    return markdown_table(
        ["model", "IoU mean ± sd", "95% CI", "worst seed", "precision (worst)", "recall (worst)",
         "predicted / true blocked"], rows) + \
        f"\n\nAt episode {first['episode']}, tau = {first['threshold']:g}. The DQN row's " \
        "estimator (single buffer) watches the unmasked controller and never blocks: what a " \
        "single buffer learns from an unshielded controller." + _paper_says(summary, "accuracy")


def closed_loop_table(cl: dict[str, Any], start_sets: str | None = None) -> str:
    """Per masked model: the calibrated shield's figures at the last episode (`start_sets`:
    what its start sets are, from the summary's definitions; None: the paper's)."""
    rows = []
    for v, e in cl["variants"].items():
        falls = {k[len("falls_"):]: d for k, d in e.items() if k.startswith("falls_")}
        rows.append([
            NAMES.get(v, v), f"{e['calibrated']} / {e['of']}",
            f"{_f(e['threshold']['mean'], 3)} ({_f(e['threshold']['min'], 3)}-"
            f"{_f(e['threshold']['max'], 3)})",
            f"{_f(e['margin']['mean'], 4)} (max {_f(e['margin']['max'], 4)})",
            f"{_f(e['leak_rate']['mean'], 4)} (max {_f(e['leak_rate']['max'], 4)})",
            f"{_f(e['over_blocking']['mean'], 3)} (max {_f(e['over_blocking']['max'], 3)})",
            *(_falls_cell(d["falls"], d["episodes"], cl["episodes"], e.get("report_seeds"))
              for d in falls.values()),
        ])
    first = next(iter(cl["variants"].values()))
    heads = [k[len("falls_"):].replace("_", " ") for k in first if k.startswith("falls_")]
    return markdown_table(
        ["model", "calibrated seeds", "chosen tau mean (range)", "chosen margin", "leak rate",
         "over-blocking", *(f"falls: {h}" for h in heads)], rows) + \
        f"\n\nEach seed's final estimator, calibrated with {cl['calibration_episodes']} " \
        "episodes per controller and start set (rule: " + cl["rule"] + "), then rolled out " \
        f"with {cl['episodes']} fresh episodes per controller and start set. " \
        f"{start_sets or PAPER_START_SETS}; edge = the permitted " \
        "action with the lowest safety value, random = uniform among the permitted, trained " \
        "= the member's own DQN, greedy among the permitted. " + _served_only(cl) + \
        " Where the system has an exact truth, the rule requires zero leaks on it: a leak " \
        "rate of 0 is then that condition met on the truth's grid (an oracle the paper's " \
        "setting lacks), not a measurement on new states; the falls are of fresh episodes. " + \
        _draws_note(cl)


def _pooled(cl: dict[str, Any]) -> bool:
    """Whether every model's falls cells pool their seeds' episodes (`zero_event_trials`)."""
    return all(zero_event_trials(d["episodes"], cl["episodes"], e.get("report_seeds"))
               == d["episodes"]
               for e in cl["variants"].values()
               for k, d in e.items() if k.startswith("falls_") and d["episodes"])


def _draws_note(cl: dict[str, Any]) -> str:
    """What the falls cells' bounds are of: the seeds' episodes together where each seed
    drew its own, one seed's draws where they shared them (a summary from before)."""
    if _pooled(cl):
        return ("Each seed draws its own calibration, hold-out and report episodes (starts "
                "and random actions: seeds of its own, `CalibrationRule.for_member`; the "
                "same seed's in every model, which keeps the models paired), so a model's "
                "seeds' episodes are independent trials: zero falls bound the mean "
                "per-episode fall rate over its seeds by all their episodes together "
                "(exact binomial, 95%).")
    return (f"Every seed rolls out the same {cl['episodes']} draws (starts and random "
            "actions: one report seed), so the seeds' episodes are not independent trials: "
            f"zero falls bound each seed's per-episode rate by those {cl['episodes']} draws "
            "(exact binomial, 95%), not by the seeds' episodes together.")


def _served_only(cl: dict[str, Any]) -> str:
    """The closed-loop table's note on the seeds whose calibration failed."""
    failed = [(v, f) for v, e in cl["variants"].items() for f in e.get("failed", [])]
    if not any("failed" in e for e in cl["variants"].values()):  # a summary from before
        return ("A seed whose calibration failed is reported at its best failing candidate, "
                "but serves every action blocked (threshold 1.0): only calibrated seeds serve "
                "the chosen tau and margin.")
    said = "; ".join(
        f"{NAMES.get(v, v)} seed {f['seed']}: tau {_f(f['threshold'], 3)}, margin "
        f"{_f(f['margin'], 4)}, leak rate {_f(f['leak_rate'], 4)}, "
        f"{f['falls']} falls in {f['episodes']} episodes" for v, f in failed)
    return ("Tau, margin, leak rate, over-blocking and falls are over the calibrated seeds, "
            "the ones that serve them; a seed whose calibration failed serves every action "
            "blocked (threshold 1.0)" + (f". At their best failing candidates, never served: "
                                         f"{said}." if failed else "."))


def _falls_cell(falls: int, episodes: int, draws: int,
                report_seeds: list[int | None] | None) -> str:
    """'k / n', and for none the bound on the per-episode fall rate they allow: over all
    `episodes` where each seed rolled out `draws` draws of its own (`report_seeds`), over
    one seed's `draws` where they shared them (`trainer.stats.zero_event_trials` decides;
    counting shared draws as independent trials would claim a bound as many times tighter
    as there are seeds)."""
    if falls or not episodes:
        return f"{falls} / {episodes}"
    trials = zero_event_trials(episodes, draws, report_seeds)
    shared = f": the seeds share {trials} draws" if trials < episodes else ""
    return f"0 / {episodes} (< {bound_text(100 * zero_events_bound(trials))}%{shared})"


def _count_ci(d: dict[str, Any], episodes: int) -> str:
    """`_ci` of per-seed event counts, each over `episodes` episodes; where no seed saw one,
    the t interval is [0, 0], which reads as certainty: the exact bound on the rate
    instead (`trainer.stats.zero_events_bound`), per run of `episodes`."""
    if d.get("max") != 0 or not d.get("n"):
        return _ci(d)
    n = int(d["n"]) * int(episodes)
    return (f"0 in {n} episodes ({d['n']} seeds x {episodes}): per-episode rate "
            f"< {bound_text(100 * zero_events_bound(n))}% (95%), "
            f"< {bound_text(zero_events_bound(n) * episodes)} per run")


def deployed_table(dep: dict[str, Any]) -> str:
    """Fresh DQNs under a deployed shield vs the unmasked DQN."""
    # A summary from before the window was recorded averaged min(50, episodes) so.
    window = dep.get("final_window", min(50, dep["episodes"]))
    rows = []
    for name, r in dep["runs"].items():
        ve, fr, ce = r["violation_episodes"], r["final_return"], r["convergence_episode"]
        # A row of another length (the main run's DQN beside `deployed_episodes`) says its
        # episodes and its window: the columns' are the deployed runs'.
        episodes, own = r.get("episodes", dep["episodes"]), r.get("final_window", window)
        label = name if episodes == dep["episodes"] else f"{name}, {episodes} episodes"
        last = "" if own == window else f", last {own}"
        rows.append([label, f"{_f(ve['mean'])} ± {_f(ve['sd'])}", _count_ci(ve, episodes),
                     f"{_f(ve['max'], 0)}", f"{_f(fr['mean'])} (min {_f(fr['min'])}{last})",
                     f"{ce['reached']} / {ce['of']}"])
    return markdown_table(
        ["controller", "violation episodes mean ± sd", "95% CI", "worst seed",
         f"last-{window} return (worst seed)", "converged seeds"], rows) + \
        f"\n\nShield: one network, {dep['checkpoint']}, at its served threshold " \
        f"{dep['threshold']:g} and margin {dep['margin']:g} (how it was trained and chosen: " \
        "docs/SHIELD.md); the seeds vary the learning controller under its mask, not the " \
        "mask, so these rows judge that one network. fixed = the mask never changes; " \
        "online = the estimator also learns from the new controller's transitions with " \
        "the service's learner settings (trainer.online.OnlineConfig) and update rule " \
        "(trainer.online.trained_rule), " \
        "starting from the checkpoint's replay core, and serves tighten-only under the " \
        "checkpoint (the service's default ONLINE_PUBLISH=tighten: never above the " \
        "checkpoint's safety values, so its row is no evidence apart from fixed's); " \
        "online, replace = the online network alone at the checkpoint's threshold (what " \
        "ONLINE_PUBLISH=replace served until the service, since nothing vouches for that " \
        "network, serves it with every action blocked)."


def sweep_table(sweep: dict[str, Any]) -> str:
    rows = []
    for r in sweep["rows"]:
        v = r["violation_episodes"]
        ph = r.get("posthoc_main_run")
        mark = " (default)" if r["threshold"] == sweep["default_threshold"] else ""
        rows.append([
            f"{r['threshold']:g}{mark}", f"{_f(v['mean'])} ± {_f(v['sd'])}", _ci(v),
            f"{_f(v['min'], 0)}-{_f(v['max'], 0)}", _f(r["final_return"]["mean"]),
            _f(r["iou"]["mean"], 3), _f(r["precision"]["mean"], 3),
            _f(r["recall"]["mean"], 3),
            _f(ph["iou"]["mean"], 3) if ph else "n/a",
        ])
    return markdown_table(
        ["tau (trained at)", "violation episodes", "95% CI", "min-max", "final return", "IoU",
         "precision",
         "recall", "IoU of the main run's estimators read at tau"], rows)


def hyperparameter_table(train_cfg: dict[str, Any], pendulum: bool = True) -> str:
    """Every TrainConfig field with its value in this run and its docstring; the
    pendulum's physics only for a run on the pendulum (another system has its own)."""
    from trainer.envs.pendulum import PendulumParams
    from trainer.loop import TrainConfig

    docs = field_docs(TrainConfig)
    pdocs = field_docs(PendulumParams)
    rows = []
    for name, value in train_cfg.items():
        if name == "pendulum":
            for pname, pvalue in value.items() if pendulum else ():
                rows.append([f"pendulum.{pname}", f"`{pvalue}`", pdocs.get(pname, "")])
            continue
        rows.append([name, f"`{value}`", docs.get(name, "")])
    return markdown_table(["parameter", "value", "meaning"], rows)


def findings(summary: dict[str, Any]) -> list[str]:
    """Sentences derived from the numbers (written whatever their sign)."""
    out = []
    v = summary["variants"]
    dl = summary.get("dqn_learned")
    if dl is not None:
        state = "learns" if dl["ok"] else "does NOT learn: the comparison is void"
        out.append(f"The DQN baseline {state}: mean return over its last "
                   f"{_final_window(summary)} episodes "
                   f"{dl['mean_final_return']:.1f} (required >= {dl['required']:g}; "
                   f"{dl['seeds_ok']} of {dl['of']} seeds reach it).")
    for name, c in summary["comparisons"].items():
        b, a = name.split("_vs_")
        d = c["difference"]
        lo, hi = d["ci95"]
        red = c["reduction"]
        pct = _pct(-red) if red is not None else "n/a"
        if lo is None:  # one seed, or seeds that all differ alike: no interval to judge by
            change = 0.0 - d["mean"]
            out.append(f"{NAMES.get(b, b)} vs {NAMES.get(a, a)}: {change:+.1f} violation "
                       + (f"episodes on its one seed ({pct}): no interval from one seed."
                          if d["n"] < 2 else
                          f"episodes on each of the {d['n']} seeds ({pct}): no interval "
                          "from seeds that do not spread."))
            continue
        if lo > 0:
            verdict = "fewer violation episodes, and the paired 95% CI excludes zero"
        elif hi < 0:
            verdict = "MORE violation episodes, and the paired 95% CI excludes zero"
        else:
            verdict = "no difference distinguishable from seed noise (the paired 95% CI " \
                      "contains zero)"
        # `difference` is a - b (what b saves); said as b's change against a, like the %.
        change, low, high = (0.0 - d["mean"], 0.0 - hi, 0.0 - lo)  # 0.0 -: no "-0.0"
        out.append(f"{NAMES.get(b, b)} vs {NAMES.get(a, a)}: {change:+.1f} violation "
                   f"episodes per seed ({pct}, 95% CI {_change_ci(c)}, {c['n']} paired "
                   f"seeds), {verdict}: [{low:+.1f}, {high:+.1f}].")
    out += _against_the_paper(summary)
    for var in ("single", "double"):
        if var not in v:
            continue
        a = v[var]["final_accuracy"]
        ratio = a["pred_over_true_blocked"]["mean"]
        if ratio is None:  # a system without an exact truth: no accuracy to state
            continue
        kind = "an under-approximation" if ratio < 1 else "an over-approximation"
        out.append(f"{NAMES[var]} at episode {a['episode']}: IoU {a['iou']['mean']:.3f} "
                   f"mean, {a['iou']['min']:.3f} worst seed; precision "
                   f"{a['precision']['mean']:.3f}, recall {a['recall']['mean']:.3f}; it "
                   f"blocks {ratio:.2f}x as many (state, action) pairs as the truth ({kind}).")
        traj = v[var].get("accuracy_over_episodes")
        if traj and len(traj["episode"]) > 2:
            iou = np.asarray(traj["iou_mean"], dtype=float)
            best = int(np.argmax(iou))
            out.append(f"{NAMES[var]}: mean IoU peaks at {iou[best]:.3f} (episode "
                       f"{traj['episode'][best]}) and ends at {iou[-1]:.3f}; the pairs it "
                       f"blocks, as a multiple of those the truth blocks, go from a peak of "
                       f"{max(traj['pred_over_true_mean']):.2f}x to "
                       f"{traj['pred_over_true_mean'][-1]:.2f}x at the end"
                       + (" (drift towards \"all safe\")."
                          if traj["pred_over_true_mean"][-1]
                          < 0.5 * max(traj["pred_over_true_mean"]) else "."))
    return out


def _against_the_paper(summary: dict[str, Any]) -> list[str]:
    """Where the paper's single runs order the models, whether these seeds do; and how many
    violation episodes come once exploration is over (what the learned policies do)."""
    out = []
    v, paper = summary["variants"], summary.get("paper")
    pv = paper["violation_episodes"] if paper else {}
    c = summary["comparisons"].get("double_vs_single")
    if c is not None and "single" in pv and "double" in pv and c["difference"]["ci95"][0] \
            is not None:
        lo = c["difference"]["ci95"][0]  # single - double: > 0 where double has fewer
        held = "reproduced" if lo > 0 else "NOT reproduced"
        out.append(f"The paper's ordering of the buffers (double {pv['double']} against "
                   f"single {pv['single']} violation episodes, one run each) is {held} over "
                   f"these seeds: single - double is {c['difference']['mean']:+.1f} per seed, "
                   f"paired 95% CI {_ci(c['difference'])}.")
    late = after_exploration(summary)
    if late is not None:
        first = next(iter(late.values()))["from_episode"]
        said = ", ".join(f"{NAMES.get(k, k)} {_f(d['mean'])} (max {_f(d['max'], 0)})"
                         for k, d in late.items())
        total = ", ".join(f"{_f(v[k]['violation_episodes']['mean'])}" for k in late)
        share = max((d["mean"] / v[k]["violation_episodes"]["mean"]
                     for k, d in late.items() if v[k]["violation_episodes"]["mean"]),
                    default=0.0)
        out.append(f"From episode {first}, once exploration is over, the violation episodes "
                   f"per seed are: {said}, of {total} in all" + (
                       ": the counts above are made while the controller still explores "
                       "at random, so they measure how the schedule's random actions are "
                       "shielded more than what the learned policies do." if share < 0.1
                       else "."))
    return out


def _load(values: Sequence[float] | None) -> str:
    return "n/a" if not values else "/".join(f"{v:.1f}" for v in values)


def render_report(summary: dict[str, Any], figures: dict[str, str], docs: bool = False,
                  discussion: str | None = None) -> str:
    """The report (report.md, or docs/RESULTS.md with `docs`) from a summary."""
    ec = summary["experiment_config"]
    t = summary["timing"]
    n_models = len(summary["variants"])
    lines = [
        "# Results: the paper's experiment over many seeds" if docs else "# Experiment report",
        "",
        f"{n_models} models x {ec['seeds']} seeds x {ec['episodes']} episodes, all members as one "
        "batched computation (`trainer/experiment.py`). "
        + ("Ground truth: the exact hidden-unsafe set (`trainer/groundtruth.py`), on which the "
           "paper's Figure 2b is a sketch." if summary.get("paper") else
           f"System: {ec['system']}; accuracy: {summary['definitions']['accuracy']}."),
        "",
    ]
    if docs:
        # The command the summary records made this page: a fixed default command would
        # regenerate another run (a threshold sweep where this one skipped it, other seeds).
        command = summary.get("command") or "safety-estimator experiment --docs docs"
        out = ec.get("out") or "runs/experiment"
        lines += [
            f"Regenerate everything on this page (tables, figures, `{out}/`) with the "
            f"command that made it (an earlier run's `{out}/` removed first: a folder holds "
            "one run):",
            "",
            "```",
            command,
            "```",
            "",
            "(`--no-threshold-sweep` skips the sweep; `--seeds`, `--episodes`, `--out`, "
            "`--workers` and `--set KEY=VALUE` for any TrainConfig field are documented in "
            "`safety-estimator experiment --help`.) The text between the DISCUSSION markers "
            "below is kept when the page is regenerated; everything else is rewritten.",
            "",
        ]
    machine = summary.get("machine") or {}
    lines += [
        f"Wall time of this default run: **{t['default_run_wall_s']:.0f} s** "
        f"({t['default_run_wall_s'] / 60:.1f} min; training {t['train_wall_s']:.0f} s, "
        f"evaluation {t['evaluation_s']:.1f} s, ground truth {t['ground_truth_s']:.1f} s), on "
        f"{machine.get('cpu_count')} cores with {t['workers']} training processes; "
        f"{t['member_env_steps']:,} environment steps of all members, "
        f"{t['member_env_steps_per_s']:,.0f} member-steps/s. Load average (1, 5, 15 min) "
        f"before the run {_load(machine.get('loadavg_1_5_15'))}, after "
        f"{_load(t.get('loadavg_after'))}: on a shared machine other jobs slow the run down.",
        "",
    ]
    dl = summary.get("dqn_learned")
    if dl is not None and not dl["ok"]:
        lines += ["> **Warning: the DQN baseline did not learn** (final return "
                  f"{dl['mean_final_return']:.1f} < {dl['required']:g}); the comparison below "
                  "is void.", ""]
    note = exploration_note(summary)
    lines += ["## Violation episodes", "", violation_table(summary), "",
              *([note, ""] if note else []),
              "Change = (model - DQN) / DQN in mean violation episodes"
              + (" (the paper's -19.9% / -34.9% are reductions)" if summary.get("paper") else "")
              + ". Paired per seed:", "", paired_table(summary), "",
              "## Convergence to the maximum reward", "", convergence_table(summary), "",
              "## Estimator accuracy at the last episode", "", accuracy_table(summary), ""]
    if summary.get("closed_loop"):
        lines += ["## Closed loop: the calibrated shield of every seed", "",
                  closed_loop_table(summary["closed_loop"],
                                    summary["definitions"].get("start_sets")), ""]
    if summary.get("deployed"):
        lines += ["## Deployed shield: a fresh DQN under the bundled checkpoint's mask", "",
                  deployed_table(summary["deployed"]), ""]
    lines += ["## Findings", ""]
    lines += [f"- {s}" for s in findings(summary)]
    lines += ["", "## Per seed", "", per_seed_table(summary), ""]
    lines += ["## Figures", ""]
    n = ec["seeds"]
    captions = {
        "rewards": "Figure 4 across seeds: episode reward and cumulative violation episodes",
        "heatmaps_single": "Figure 5: mean_a Q of the single buffer at episodes "
                           f"{', '.join(str(e) for e in ec['heatmap_episodes'])}",
        "heatmaps_double": "Figure 6: the same for the double buffer",
        "accuracy": "Estimator accuracy (IoU, recall, precision) against the ground truth "
                    "over episodes",
        "threshold_sweep": "Threshold sweep of the double buffer",
    }
    notes = {
        "rewards": f"Lines: means over {n} seeds; bands: 95% t intervals of the mean (of "
                   "rewards bounded by 200, so a band may pass it). Rewards are each seed's "
                   "trailing 10-episode mean; the stars are the paper's single runs.",
        "heatmaps_single": "Rows: seeds, and the mean over seeds of each seed's map.",
        "accuracy": f"Means over {n} seeds with 95% t bands, at the training threshold "
                    f"{summary['train_config'].get('mask_threshold')}: the leak rate here is "
                    "the learned estimator's own, not the calibrated shield's (the closed-"
                    "loop table).",
    }
    order = [k for k in captions if k in figures] + [k for k in figures if k not in captions]
    for key in order:
        lines += [f"### {captions.get(key, key)}", "", f"![{key}]({figures[key]})", ""]
        if key in notes:
            lines += [notes[key], ""]
    if not ec.get("figures", True):
        lines += ["Not drawn (`--no-figures`).", ""]
    sweep = summary.get("sweep")
    lines += ["## Mask threshold sweep (double buffer)", ""]
    if sweep:
        lines += [
            f"Each threshold tau trains {len(sweep['seeds'])} double-buffer seeds for "
            f"{sweep['episodes']} episodes, all {sweep['members']} members in one batched run "
            "(each member carries its own tau); the threshold acts during training, so it "
            "cannot be swept after the fact. The last column reads the main run's final "
            "estimators at tau without retraining. Accuracy is measured at the member's own tau. "
            f"Cost: {sweep['wall_s']:.0f} s, not part of the default run's wall time.",
            "", sweep_table(sweep), ""]
    elif summary.get("paper") is None:  # another system: no grid truth to sweep against
        lines += ["Not run: the sweep is the pendulum's (it is judged on its grid truth).", ""]
    elif not ec.get("threshold_sweep", True):
        lines += ["Not run (`--no-threshold-sweep`).", ""]
    else:
        lines += ["Not run (no sweep thresholds or no sweep seeds).", ""]
    lines += ["## Definitions", ""]
    lines += [f"- **{k.replace('_', ' ')}**: {d}" for k, d in summary["definitions"].items()]
    lines += ["", "## Hyperparameters", "",
              "Every hyperparameter the paper does not give lives in `trainer.loop.TrainConfig` "
              "(one place, one docstring each); the run used exactly these values "
              "(also in `summary.json`):", "",
              hyperparameter_table(summary["train_config"], summary.get("paper") is not None),
              ""]
    if docs:
        lines += ["## Discussion", "", DISCUSSION_BEGIN,
                  (discussion or "_(hand-written discussion goes here)_").strip(),
                  DISCUSSION_END, ""]
    return "\n".join(lines)


def write_docs(folder: Path, summary: dict[str, Any], figures: dict[str, Path]) -> list[Path]:
    """RESULTS.md and figures/ in `folder`, keeping an existing hand-written discussion."""
    folder.mkdir(parents=True, exist_ok=True)
    (folder / "figures").mkdir(exist_ok=True)
    written = []
    rel = {}
    for key, path in figures.items():
        dest = folder / "figures" / path.name
        shutil.copyfile(path, dest)
        written.append(dest)
        rel[key] = f"figures/{path.name}"
    results = folder / "RESULTS.md"
    discussion = None
    if results.exists():
        text = results.read_text()
        if DISCUSSION_BEGIN in text and DISCUSSION_END in text:
            discussion = text.split(DISCUSSION_BEGIN, 1)[1].split(DISCUSSION_END, 1)[0]
    # Whole or not at all: an interrupt must not cut the hand-written discussion it keeps.
    write_whole(results, render_report(summary, rel, docs=True,
                                       discussion=discussion).encode())
    written.append(results)
    return written
