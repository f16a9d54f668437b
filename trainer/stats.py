"""Statistics over seeds: descriptions, intervals, convergence and paired comparisons.

The paper reports one run per model; everything here treats a model's result
as a distribution over seeds (trainer/experiment.py says how seeds are paired).
Plain numpy: scipy is not a dependency.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import TYPE_CHECKING, Any

import numpy as np

if TYPE_CHECKING:
    from trainer.loop import TrainResult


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


def fixed(x: float, nd: int) -> str:
    """`x` with `nd` decimals, except that a nonzero `x` that would read as zero there gets
    two significant digits: the calibration rule is zero leaks, so a table that rounds two
    leaking states in 200,000 to 0.0000 shows a candidate that failed as one that met it."""
    text = f"{x:.{nd}f}"
    if x != 0 and float(text) == 0:
        return f"{x:.2g}"
    return text


def bound_text(x: float, digits: int = 2) -> str:
    """An upper bound `x` with `digits` significant digits, rounded up (trailing zeros
    dropped): rounded to the nearest, 0.0333% printed "< 0.033%", a bound the data do not
    give."""
    if not (math.isfinite(x) and x > 0):
        return f"{x:g}"
    e = math.floor(math.log10(x)) - (digits - 1)
    # round(..., 9) first: 0.25 / 0.01 is 25.000000000000004, which ceil would make 26.
    text = f"{math.ceil(round(x / 10.0**e, 9)) * 10.0**e:.{max(0, -e)}f}"
    return text.rstrip("0").rstrip(".") if "." in text else text


def zero_events_bound(n: int, confidence: float = 0.95) -> float:
    """Upper confidence bound on a per-trial rate when n trials saw no event.

    The exact binomial bound, 1 - (1 - confidence)^(1/n), about 3/n at 95% (the
    "rule of three"): what "0 falls in n shielded episodes" says about the fall
    rate a calibration cannot see.
    """
    if n < 1:
        raise ValueError(f"need at least one trial, got {n}")
    return float(1.0 - (1.0 - confidence) ** (1.0 / n))


def zero_event_trials(episodes: int, per_member: int,
                      draw_seeds: Sequence[int | None] | None) -> int:
    """The independent trials that `episodes` episodes pooled over members (`per_member`
    each) are, for `zero_events_bound` where none of them saw the event.

    All of them where every member rolled out draws of its own: one seed per member in
    `draw_seeds`, pairwise distinct (`trainer.calibration.CalibrationRule.for_member`), and
    as many members as the episodes say. Then P(no event) is the product of (1 - p) over
    members x episodes, at most (1 - mean p)^episodes, so the bound is on the members'
    mean per-episode rate. Otherwise (a seed said twice, or none recorded: a summary from
    before the members drew their own, when every member rolled out the same draws) the
    members' episodes are the same draws again, and what they bound is the rate of an
    event by any member on one draw, which no member's rate exceeds: `per_member` trials.
    """
    seeds = list(draw_seeds or ())
    own = (bool(seeds) and None not in seeds and len(set(seeds)) == len(seeds)
           and len(seeds) * per_member == episodes)
    return episodes if own else min(per_member, episodes)


def mean_band(values: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Mean over axis 0 and its 95% t confidence band (the band collapses for one seed)."""
    n = values.shape[0]
    mean = values.mean(axis=0)
    if n < 2:
        return mean, mean, mean
    half = t_quantile_975(n - 1) * values.std(axis=0, ddof=1) / np.sqrt(n)
    return mean, mean - half, mean + half


def spreads(sd: float, scale: float) -> bool:
    """Whether seeds spread enough for a t interval: a zero-width interval would read as
    certainty from what is only an absence of spread (seeds that all agree)."""
    return sd > 1e-12 * max(1.0, abs(scale))


def describe(values: Sequence[float] | np.ndarray) -> dict[str, Any]:
    """n, mean, sd (ddof 1), 95% t interval of the mean, min, max. No sd for one value (ddof
    1 has no degrees of freedom left) and no interval for under 2 values or values that do
    not spread (`spreads`)."""
    x = np.asarray(values, dtype=np.float64)
    n = int(x.size)
    if n == 0:
        return {"n": 0, "mean": None, "sd": None, "ci95": [None, None], "min": None, "max": None}
    mean = float(x.mean())
    sd = float(x.std(ddof=1)) if n > 1 else None
    ci: list[float | None] = [None, None]
    if sd is not None and spreads(sd, mean):
        half = t_quantile_975(n - 1) * sd / np.sqrt(n)
        ci = [mean - half, mean + half]
    return {"n": n, "mean": mean, "sd": sd, "ci95": ci, "min": float(x.min()),
            "max": float(x.max())}


def convergence_episode(rewards: np.ndarray, window: int, level: float | None) -> int | None:
    """Smallest E >= window with mean(rewards[E - window:E]) >= level (1-based), else None;
    None too where there is no level (an env that declares no reward threshold)."""
    r = np.asarray(rewards, dtype=np.float64)
    if level is None or r.size < window:
        return None
    ma = np.convolve(r, np.ones(window) / window, mode="valid")
    hit = np.flatnonzero(ma >= level - 1e-9)
    return int(hit[0]) + window if hit.size else None


def _paired(base: np.ndarray, other: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Two models' values per seed as float64, refused (ValueError) unless they are one
    value per seed each, for the same number of seeds: numpy would broadcast one seed's
    value against the other model's ten and compare seeds that were never paired."""
    base = np.asarray(base, dtype=np.float64)
    other = np.asarray(other, dtype=np.float64)
    if base.ndim != 1 or base.shape != other.shape:
        raise ValueError(f"paired values need one value per seed for each model, the same "
                         f"seeds: got shapes {base.shape} and {other.shape}")
    return base, other


def reduction_ci(base: np.ndarray, other: np.ndarray) -> list[float | None]:
    """95% interval of the relative reduction (mean(base) - mean(other)) / mean(base) over
    paired seeds: the delta method with Student's t.

    The ratio R = mean(d) / mean(base), d = base - other per seed, is linearised per seed
    as z_i = (d_i - R base_i) / mean(base), and R +- t(n - 1) sd(z) / sqrt(n). A percentile
    bootstrap of so few seeds is too narrow: with 10 seeds and the spread of
    docs/RESULTS.md it covered the true reduction about 90% of the time, this interval
    about 95% (docs/DESIGN_NOTES.md). [None, None] for under 2 seeds, a zero base mean, a
    value that is not finite, or seeds whose z do not spread at all (`spreads`).
    """
    base, other = _paired(base, other)
    n = base.size
    if n < 2 or not (np.isfinite(base).all() and np.isfinite(other).all()):
        return [None, None]
    base_mean = float(base.mean())
    if not base_mean:
        return [None, None]
    d = base - other
    ratio = float(d.mean()) / base_mean
    sd = float(((d - ratio * base) / base_mean).std(ddof=1))
    if not spreads(sd, ratio):
        return [None, None]
    half = t_quantile_975(n - 1) * sd / np.sqrt(n)
    return [ratio - half, ratio + half]


def paired_comparison(base: np.ndarray, other: np.ndarray) -> dict[str, Any]:
    """`base` vs `other` per seed (same seeds, same order): difference and relative reduction.

    reduction = (mean(base) - mean(other)) / mean(base), as the paper computes
    its -19.9% / -34.9%, with its paired delta-method interval (`reduction_ci`). The
    difference base - other gets the paired t interval.
    """
    base, other = _paired(base, other)
    base_mean = float(base.mean())
    reduction = (base_mean - float(other.mean())) / base_mean if base_mean else None
    return {"difference": describe(base - other), "reduction": reduction,
            "reduction_ci95": reduction_ci(base, other),
            "seeds_better": int(np.sum(other < base)), "seeds_equal": int(np.sum(other == base)),
            "seeds_worse": int(np.sum(other > base)), "n": int(base.size)}


def episode_arrays(
    result: TrainResult, episodes: int
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """rewards, violated, steps as (members, episodes) arrays; checks every episode is there."""
    k_n = len(result.members)
    rewards = np.full((k_n, episodes), np.nan)
    violated = np.zeros((k_n, episodes), dtype=bool)
    steps = np.zeros((k_n, episodes), dtype=np.int64)
    seen = np.zeros((k_n, episodes), dtype=bool)
    for r in result.records:
        rewards[r.member, r.episode] = r.reward
        violated[r.member, r.episode] = r.violated
        steps[r.member, r.episode] = r.steps
        seen[r.member, r.episode] = True
    if not seen.all():
        missing = int((~seen).sum())
        raise RuntimeError(f"training returned {missing} missing member-episodes")
    return rewards, violated, steps
