"""How an episode ends after a step: the one rule of every simulator and wrapped env."""

from __future__ import annotations

import numpy as np

from trainer.transitions import routes_to_unsafe


def episode_end(
    g_next: np.ndarray, steps: np.ndarray, max_steps: int,
    env_terminated: np.ndarray | bool = False, env_truncated: np.ndarray | bool = False,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(fell, terminated, truncated) after a step, for any batch shape.

    A monitor output of -1 is a fall, and a fall (or the env's own
    termination) terminates. Otherwise the episode is truncated, not
    terminated, once it has run `max_steps` steps (or the env truncates it):
    its last state is no failure, and its value is bootstrapped.
    """
    fell = routes_to_unsafe(np.asarray(g_next))
    terminated = fell | np.asarray(env_terminated)
    truncated = ~terminated & (np.asarray(env_truncated) | (np.asarray(steps) >= max_steps))
    return fell, terminated, truncated


def survival_reward(fell: np.ndarray) -> np.ndarray:
    """The paper's reward: 1 for a step that keeps the system safe, 0 for the one that falls."""
    return np.where(fell, 0.0, 1.0)
