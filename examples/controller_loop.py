"""A controller loop that drives the inverse pendulum through the service's HTTP API.

Every step it asks for the action mask of (state, location), takes its
preferred action if allowed (a hand-written rule, with some random
exploration) or the safest allowed one, steps the simulator, and posts the
transitions in batches, each with a batch id so that a retry after a lost
answer is stored once. The service learns from them online; the model
version in the mask answers shows when a new snapshot is published.

    safety-estimator serve &                 # with SAFETY_ESTIMATOR_WRITE_TOKEN=secret
    python examples/controller_loop.py --token secret --steps 2000
"""

from __future__ import annotations

import argparse
import sys
import uuid
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from service import DEFAULT_URL
from service.client import (
    MAX_TIMEOUT_S,
    Ack,
    SafetyClient,
    ServiceError,
    ServiceTimeout,
    ServiceUnreachable,
    transition,
)
from trainer.envs.pendulum import ACTION_NAMES, STATE_NAMES, InversePendulumEnv


@dataclass
class LoopStats:
    """What happened during a run."""

    steps: int = 0
    episodes: int = 0
    falls: int = 0
    overridden: int = 0
    """Steps where the preferred action was blocked and another one was taken."""
    unvouched: int = 0
    """Steps answered by a model nothing vouches for: every action blocked, the fallback
    (the network's guess) taken."""
    versions: list[int] = field(default_factory=list)
    """Model version of every mask answer, in order."""
    acks: list[Ack] = field(default_factory=list)


def upright_rule(theta: float, omega: float) -> int:
    """Push against the tilt, with some damping: 0 = push_left, 1 = push_right."""
    return 0 if theta + 0.3 * omega > 0 else 1


def say_nothing_vouches(url: str, answer: Any) -> None:
    """Said at the start and wherever the answers turn unvouched within a run (a version
    the learner publishes under ONLINE_PUBLISH=replace, a reload, a restart)."""
    print(f"WARNING: from model version {answer.model_version}, nothing vouches for the "
          f"mask the service at {url} serves (vouched false; threshold {answer.threshold}): "
          "every action is blocked, and each step takes the fallback, the network's guess, "
          "which no closed loop judged safe. A deployed controller should hand over to its "
          "own safe mode here; calibrate the checkpoint (`safety-estimator calibrate`).",
          file=sys.stderr)


def another_system(spec: dict[str, Any]) -> str | None:
    """What the served spec is, where it is not the pendulum this loop simulates (its state
    names, actions and initial location); None where it is."""
    states = [d["name"] for d in spec["state"]]
    monitor = spec["monitor"]
    if (states, list(spec["actions"]), monitor["initial"]) == (
            list(STATE_NAMES), list(ACTION_NAMES), "Upright"):
        return None
    return (f"system {spec.get('name')!r} (state {states}, actions {spec['actions']}, "
            f"initial location {monitor['initial']!r})")


def run(client: SafetyClient, steps: int = 1000, batch_size: int = 50, seed: int = 0,
        epsilon: float = 0.2, on_step: Callable[[int, Any], None] | None = None) -> LoopStats:
    """Run `steps` control steps against the service behind `client`."""
    env = InversePendulumEnv()
    rng = np.random.default_rng(seed)
    stats = LoopStats()
    run_id = uuid.uuid4().hex[:8]
    obs, info = env.reset(seed=seed)
    location = info["location"]
    pending: list[dict[str, Any]] = []
    vouched: bool | None = None  # of the last answer: said again at each change to False

    def flush() -> None:
        if pending:
            batch_id = f"loop-{run_id}-{len(stats.acks):06d}"
            stats.acks.append(client.post_transitions(pending, batch_id=batch_id))
            pending.clear()

    for step in range(steps):
        state = obs.tolist()
        answer = client.mask(state, location)
        stats.versions.append(answer.model_version)
        if step == 0 and answer.vouched is None and client.model().get("vouched") is False:
            say_nothing_vouches(client.base_url, answer)  # a service whose answers do not say
        if answer.vouched is False:
            stats.unvouched += 1
            if vouched is not False:
                say_nothing_vouches(client.base_url, answer)
        vouched = answer.vouched
        preferred = (int(rng.integers(2)) if rng.random() < epsilon
                     else upright_rule(state[0], state[1]))
        action = answer.choose(preferred)
        stats.overridden += action != preferred
        obs, _reward, terminated, truncated, info = env.step(action)
        pending.append(transition(state, location, action, obs.tolist(), info["location"]))
        location = info["location"]
        stats.steps += 1
        if len(pending) >= batch_size:
            flush()
        if terminated or truncated:
            stats.episodes += 1
            stats.falls += bool(terminated)
            obs, info = env.reset(seed=seed + 1 + stats.episodes)
            location = info["location"]
        if on_step is not None:
            on_step(step, answer)
    flush()
    return stats


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0],
                                     formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    parser.add_argument("--url", default=DEFAULT_URL, help="the service")
    parser.add_argument("--token", default=None,
                        help="the service's write token (SAFETY_ESTIMATOR_WRITE_TOKEN, which "
                             "the service needs set to take transitions)")
    parser.add_argument("--steps", type=int, default=1000, help="control steps (>= 1)")
    parser.add_argument("--batch", type=int, default=50, help="transitions per POST (>= 1)")
    parser.add_argument("--epsilon", type=float, default=0.2,
                        help="random action rate, in [0, 1]")
    parser.add_argument("--seed", type=int, default=0, help="seed of the plant and the policy")
    parser.add_argument("--timeout", type=float, default=10.0,
                        help="seconds one call to the service may take, retries included")
    args = parser.parse_args(argv)
    for flag, value, ok, want in (("--steps", args.steps, args.steps >= 1, ">= 1"),
                                  ("--batch", args.batch, args.batch >= 1, ">= 1"),
                                  ("--epsilon", args.epsilon, 0 <= args.epsilon <= 1,
                                   "in [0, 1]"),
                                  ("--timeout", args.timeout,
                                   0 < args.timeout < MAX_TIMEOUT_S,
                                   f"in (0, {MAX_TIMEOUT_S:g}) seconds")):
        if not ok:
            parser.error(f"{flag} must be {want}, got {value}")
    try:
        with SafetyClient(args.url, token=args.token, timeout=args.timeout) as client:
            other = another_system(client.model()["spec"])
            if other:
                parser.exit(1, f"the service at {args.url} serves {other}; this example "
                               "drives the pendulum (inverse_pendulum)\n")
            stats = run(client, args.steps, args.batch, args.seed, args.epsilon)
            learner = client.learner()
    except ServiceUnreachable as e:  # no service there, or no HTTP
        parser.exit(1, f"cannot reach the service at {args.url}: {e} (start it with "
                       "`safety-estimator serve`, or pass --url)\n")
    except ServiceTimeout as e:  # it took the call and did not answer in time
        parser.exit(1, f"the service at {args.url} did not answer in time: {e} (a loaded "
                       "or stalled service; --timeout gives it longer)\n")
    except ServiceError as e:  # e.g. 401/403: the write token; a 503 it cannot vouch
        hint = (" (pass the service's write token with --token; the service takes "
                "transitions only with SAFETY_ESTIMATOR_WRITE_TOKEN set)"
                if e.status in (401, 403) else "")
        parser.exit(1, f"the service at {args.url} refused: {e}{hint}\n")
    print(f"{stats.steps} steps, {stats.episodes} episodes ended, {stats.falls} falls, "
          f"{stats.overridden} actions overridden by the mask, {stats.unvouched} steps on "
          f"a mask nothing vouches for; model version "
          f"{stats.versions[0]} -> {stats.versions[-1]}; learner: {learner['updates']} updates, "
          f"{learner['transitions_logged']} transitions logged")


if __name__ == "__main__":
    main()
