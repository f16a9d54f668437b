"""The boat's rollouts hooks: vectorised simulators that step arbitrary states with the
gusts of ``boat_env``.

- `rollouts` (``boat.json``): the step takes a keyword ``rng`` and draws its gusts from
  it alone, so calibration judges every candidate on the noise of its seed and the same
  command gives the same answer each run (docs/SYSTEMS.md, "Stochastic systems").
- `unseeded_rollouts` (``boat_unseeded.json``): the same boat drawing its gusts from a
  generator of its own. The project names it unrepeatable when it loads it, and each
  calibration then judges the candidates on other noise: the same command serves
  another margin another time. It is here to show that; use `rollouts`.

Both start from x in [-8, 8], v in [-0.3, 0.3] and run 100 steps. There is no truth
hook: no exact truth of the noise-free dynamics holds for every gust (a boat above a
waterfall, tests/test_stochastic_system.py), so the rollouts judge alone.
"""

import numpy as np
from boat_env import GUST, MAX_STEPS, step_many

from trainer.system import SystemSpec


class UnseededBoat:
    """Gusts from a generator of its own (``seed``: a fixed one, for `fall_rates.py`)."""

    max_steps = MAX_STEPS

    def __init__(self, spec: SystemSpec, seed: int | None = None) -> None:
        self.spec = spec
        self.rng = np.random.default_rng(seed)

    def sample_starts(self, n: int, rng: np.random.Generator) -> np.ndarray:
        return np.stack([rng.uniform(-8, 8, n), rng.uniform(-0.3, 0.3, n)], axis=1)

    def step(self, states: np.ndarray, actions: np.ndarray,
             rows: np.ndarray | None = None) -> np.ndarray:
        return step_many(np.asarray(states, float), actions,
                         self.rng.uniform(-GUST, GUST, len(states)))


class SeededBoat(UnseededBoat):
    """Gusts from the generator each step is handed (the rollouts' seed)."""

    def step(self, states: np.ndarray, actions: np.ndarray, rows: np.ndarray | None = None,
             rng: np.random.Generator | None = None) -> np.ndarray:
        if rng is None:
            raise ValueError("SeededBoat.step draws its gusts from `rng`: give it one")
        return step_many(np.asarray(states, float), actions, rng.uniform(-GUST, GUST, len(states)))


def rollouts(spec: SystemSpec) -> SeededBoat:
    """``hooks.rollouts`` of ``boat.json``."""
    return SeededBoat(spec)


def unseeded_rollouts(spec: SystemSpec) -> UnseededBoat:
    """``hooks.rollouts`` of ``boat_unseeded.json``."""
    return UnseededBoat(spec)
