"""sb3-contrib's MaskablePPO on the inverse pendulum, shielded by the bundled estimator.

Needs the `sb3` extra (`pip install ".[sb3]"`). Three runs of the same budget:

* no wrapper: MaskablePPO with every action allowed (a plain PPO);
* `SafetyMask` with the estimator in process (`load_estimator()`, its served
  threshold and margin);
* `SafetyMask` asking a running service (`--url`), one `POST /v1/masks` per step.

Each prints falls, episodes and environment steps per second.

    python examples/maskable_ppo.py --steps 20000
    python examples/maskable_ppo.py --steps 20000 --url http://127.0.0.1:8000
"""

from __future__ import annotations

import argparse
import time
from typing import Any

import gymnasium as gym
import numpy as np

import trainer  # noqa: F401  (registers the envs)
from trainer import load_estimator
from trainer.wrappers import EstimatorSource, MaskSource, SafetyMask

ENV_ID = "safety_estimator/InversePendulum-v0"


class CountFalls(gym.Wrapper):
    """Falls and episodes of an unshielded env (termination = the monitor's -1 here)."""

    def __init__(self, env: gym.Env) -> None:
        super().__init__(env)
        self.falls = self.episodes = 0

    def step(self, action: Any) -> tuple[Any, float, bool, bool, dict[str, Any]]:
        obs, r, term, trunc, info = self.env.step(action)
        if term or trunc:
            self.episodes += 1
            self.falls += int(term)
        return obs, r, term, trunc, info

    def action_masks(self) -> np.ndarray:
        return np.ones(int(self.env.action_space.n), dtype=bool)


def run(source: MaskSource | None, steps: int, seed: int) -> dict[str, float]:
    """Train MaskablePPO for `steps` env steps; returns falls, episodes, steps/s."""
    from sb3_contrib import MaskablePPO

    env = gym.make(ENV_ID)
    wrapped = CountFalls(env) if source is None else SafetyMask(env, source)
    model = MaskablePPO("MlpPolicy", wrapped, n_steps=512, batch_size=128, seed=seed,
                        verbose=0, device="cpu")
    t0 = time.perf_counter()
    model.learn(total_timesteps=steps)
    wall = time.perf_counter() - t0
    return {"falls": wrapped.falls, "episodes": wrapped.episodes, "steps": steps,
            "steps_per_s": steps / wall, "wall_s": wall}


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--steps", type=int, default=20_000)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--url", help="also run against this service")
    args = p.parse_args()
    runs: dict[str, MaskSource | None] = {
        "no wrapper": None, "SafetyMask, in process": EstimatorSource(load_estimator())}
    if args.url:
        from service.client import SafetyClient
        from service.shield import ServiceMaskSource

        runs["SafetyMask, over HTTP"] = ServiceMaskSource(SafetyClient(args.url))
    for name, source in runs.items():
        r = run(source, args.steps, args.seed)
        print(f"{name}: {r['falls']} falls in {r['episodes']} episodes, "
              f"{r['steps_per_s']:.0f} steps/s")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
