"""Figures (matplotlib, Agg) and tables of the project's results."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import numpy as np

from trainer.groundtruth import GroundTruth


def _pyplot():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def plot_heatmaps(
    panels: Sequence[tuple[str, np.ndarray]], gt: GroundTruth, path: Path, title: str = ""
) -> Path:
    """mean_a Q over (theta, omega) for each panel, beside the ground truth (Figure 2b).

    Colours as in the paper: blue = +1 (safe), red = -1 (unsafe).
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


def t_quantile_975(df: int) -> float:
    """Two-sided 95% quantile of Student's t with `df` degrees of freedom.

    scipy is not a dependency: df 1..30 from the table (4 decimals), above it
    the Cornish-Fisher expansion around the normal quantile (error < 1e-4).
    """
    table = (12.7062, 4.3027, 3.1824, 2.7764, 2.5706, 2.4469, 2.3646, 2.3060, 2.2622,
             2.2281, 2.2010, 2.1788, 2.1604, 2.1448, 2.1314, 2.1199, 2.1098, 2.1009,
             2.0930, 2.0860, 2.0796, 2.0739, 2.0687, 2.0639, 2.0595, 2.0555, 2.0518,
             2.0484, 2.0452, 2.0423)
    if df < 1:
        return float("nan")
    if df <= len(table):
        return table[df - 1]
    z = 1.959964
    return z + (z**3 + z) / (4 * df) + (5 * z**5 + 16 * z**3 + 3 * z) / (96 * df**2)


def mean_band(values: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Mean over axis 0 and its 95% t confidence band (the band collapses for one seed)."""
    n = values.shape[0]
    mean = values.mean(axis=0)
    if n < 2:
        return mean, mean, mean
    half = t_quantile_975(n - 1) * values.std(axis=0, ddof=1) / np.sqrt(n)
    return mean, mean - half, mean + half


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
    fig, axes = plt.subplots(n_rows, n_cols, figsize=(2.6 * n_cols, 2.5 * n_rows),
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
    """Estimator accuracy against the ground truth over episodes: IoU, recall, precision.

    `curves[variant] = (episodes, {metric: (seeds, points)})`; mean and 95% band.
    """
    plt = _pyplot()
    metrics = ("iou", "recall", "precision")
    fig, axes = plt.subplots(1, len(metrics), figsize=(4.2 * len(metrics), 3.6), sharey=True)
    for ax, metric in zip(axes, metrics, strict=True):
        for variant, (episodes, values) in curves.items():
            st = _style(variant)
            mean, lo, hi = mean_band(values[metric])
            ls = "--" if variant == "dqn" else "-"
            label = st["label"] + (" (watches, never masks)" if variant == "dqn" else "")
            ax.plot(episodes, mean, color=st["color"], ls=ls, marker=".", label=label, lw=1.3)
            ax.fill_between(episodes, lo, hi, color=st["color"], alpha=0.2, lw=0)
        ax.set_title(metric, fontsize=10)
        ax.set_xlabel("episode")
        ax.set_ylim(0, 1.02)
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
