"""A controller loop that drives the inverse pendulum through the service's HTTP API.

Every step it asks for the action mask of (state, location), takes its
preferred action if allowed (a hand-written rule, with some random
exploration) or the safest allowed one, steps the simulator, and posts the
transitions in batches, each with a batch id so that a retry after a lost
answer is stored once. The service learns from them online; the model
version in the mask answers shows when a new snapshot is published.

The service failing never stops the loop: the plant does not wait. A step
whose mask cannot be had fails closed (every action blocked: the controller's
own safe mode acts, never a random or preferred action the service did not
vouch for), and the transitions go by `trainer.outbox.Outbox`'s rule, as
`SafetyMask`'s do: a batch that could not be posted is kept, under its id, and
posted again when the next batch is full; what the service refused is dropped,
a batch too large for it is split, and at most MAX_UNSENT batches wait.

    safety-estimator serve &                 # with SAFETY_ESTIMATOR_WRITE_TOKEN=secret
    python examples/controller_loop.py --token secret --steps 2000
"""

from __future__ import annotations

import argparse
import contextlib
import logging
import sys
import uuid
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from service import DEFAULT_URL, token_problem
from service.client import (
    MAX_TIMEOUT_S,
    Ack,
    Mask,
    SafetyClient,
    ServiceError,
    ServiceTimeout,
    ServiceUnreachable,
    transition,
)
from trainer.arguments import seed_arg
from trainer.envs.pendulum import ACTION_NAMES, STATE_NAMES, InversePendulumEnv
from trainer.outbox import Batch, Outbox, token_refusal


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
    unmasked: int = 0
    """Steps whose mask could not be had (the service down, slow or refusing): failed
    closed, every action blocked, the controller's own safe mode (`safe_mode`) acted."""
    versions: list[int] = field(default_factory=list)
    """Model version of every mask answer, in order."""
    acks: list[Ack] = field(default_factory=list)
    outbox: Outbox | None = None
    """The transitions on their way to the service (`trainer.outbox.Outbox`)."""

    @property
    def unsent(self) -> deque[tuple[str, Batch]]:
        """Batches (id, transitions) not taken yet, oldest first: posted again, under their
        id, when the next batch is full (`outbox.flush()` posts them later the same way)."""
        return deque() if self.outbox is None else self.outbox.unsent

    @property
    def dropped(self) -> int:
        """Transitions given up: refused by the service, or beyond MAX_UNSENT batches."""
        return 0 if self.outbox is None else self.outbox.dropped

    @property
    def post_error(self) -> Exception | None:
        """Why the last post that left batches unsent failed (None once they went)."""
        return None if self.outbox is None else self.outbox.error


LOOP_STREAMS = 0x6C6F6F70  # "loop": any nonzero tag beside the seed
"""The tag that makes a run's streams its own (`plant_and_policy`)."""


def plant_and_policy(seed: int) -> tuple[int, np.random.SeedSequence]:
    """The env's reset seed and the policy's seed sequence of a run of `seed`: two children
    of (seed, a tag), the reset seed at 2**63 or above.

    A bare seed's stream is the wrong one for either: the env's ``reset(seed=s)`` draws
    its start from ``default_rng(s)``, the stream a training member of seed s starts from
    (trainer seeds are below 2**63, `trainer.arguments.seed_problem`), and a policy
    drawing from ``default_rng(s)`` too explores by the numbers its start state was made
    of. Later episodes go on from the env's own generator (``reset()``), so that runs of
    other seeds share no episode, as they did when episode k was reset with seed + 1 + k.
    """
    plant, policy = np.random.SeedSequence([seed, LOOP_STREAMS]).spawn(2)
    return (1 << 63) | int(plant.generate_state(1, np.uint64)[0]), policy


def upright_rule(theta: float, omega: float) -> int:
    """Push against the tilt, with some damping: 0 = push_left, 1 = push_right."""
    return 0 if theta + 0.3 * omega > 0 else 1


def safe_mode(theta: float, omega: float) -> int:
    """The controller's own action where no mask can be had: its hand-written rule, no
    exploration. A deployed controller puts its plant's safe stop or hold here."""
    return upright_rule(theta, omega)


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
    """Run `steps` control steps against the service behind `client`, whatever it answers
    (`on_step(step, answer)`: the mask, None where none could be had). What could not be
    posted is in the stats' `unsent`, why in `post_error`."""
    env = InversePendulumEnv()
    plant, policy = plant_and_policy(seed)
    rng = np.random.default_rng(policy)
    stats = LoopStats()
    run_id = uuid.uuid4().hex[:8]
    obs, info = env.reset(seed=plant)
    location = info["location"]
    ids = (f"loop-{run_id}-{n:06d}" for n in range(1 << 62))  # one per batch, in order
    outbox = stats.outbox = Outbox(client, batch_size, new_id=lambda: next(ids),
                                   on_taken=stats.acks.append)
    vouched: bool | None = None  # of the last answer: said again at each change to False
    masked = True  # whether the last step had a mask: an outage is said once, at its start

    for step in range(steps):
        state = obs.tolist()
        try:
            answer: Mask | None = client.mask(state, location)
            if step == 0 and answer.vouched is None and client.model().get("vouched") is False:
                say_nothing_vouches(client.base_url, answer)  # a service whose answers do not say
        except ServiceError as e:  # no mask: fail closed, the controller's own safe mode acts
            answer = None
            stats.unmasked += 1
            if masked:
                print(f"WARNING: no mask from the service at {client.base_url} ({e}): every "
                      "action is blocked and the controller's own safe mode acts until one "
                      "comes", file=sys.stderr)
            masked = False
            action = safe_mode(state[0], state[1])
        else:
            if not masked:
                print(f"masks again from the service at {client.base_url}, after "
                      f"{stats.unmasked} steps without in all", file=sys.stderr)
            masked = True
            stats.versions.append(answer.model_version)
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
        full = outbox.add([transition(state, location, action, obs.tolist(),
                                      info["location"])])
        location = info["location"]
        stats.steps += 1
        if full:  # a batch is full: one try to post what waits (the outbox says a failure)
            outbox.try_post()
        if terminated or truncated:
            stats.episodes += 1
            stats.falls += bool(terminated)
            obs, info = env.reset()  # the env's own generator goes on (`plant_and_policy`)
            location = info["location"]
        if on_step is not None:
            on_step(step, answer)
    # What stays unsent is in stats.unsent, and why in stats.post_error (main says both);
    # a refusal was said when its batch was dropped.
    with contextlib.suppress(Exception):
        outbox.flush()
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
    parser.add_argument("--seed", type=seed_arg, default=0,
                        help="seed of the plant and the policy")
    parser.add_argument("--timeout", type=float, default=10.0,
                        help="seconds one call to the service may take, retries included")
    args = parser.parse_args(argv)
    # The outbox says its failures through logging (`trainer.outbox`): on stderr.
    logging.basicConfig(level=logging.WARNING, format="WARNING: %(message)s")
    for flag, value, ok, want in (("--steps", args.steps, args.steps >= 1, ">= 1"),
                                  ("--batch", args.batch, args.batch >= 1, ">= 1"),
                                  ("--epsilon", args.epsilon, 0 <= args.epsilon <= 1,
                                   "in [0, 1]"),
                                  ("--timeout", args.timeout,
                                   0 < args.timeout < MAX_TIMEOUT_S,
                                   f"in (0, {MAX_TIMEOUT_S:g}) seconds"),
                                  # The client refuses one of spaces alone, as a ValueError.
                                  ("--token", repr(args.token),
                                   not args.token or bool(args.token.strip()),
                                   "the service's token, not blank")):
        if not ok:
            parser.error(f"{flag} must be {want}, got {value}")
    # One no service can hold, said without it (the client's rule, which it raises).
    problem = token_problem(args.token.strip()) if args.token else None
    if problem:
        parser.error(f"--token: {problem}")
    try:
        with SafetyClient(args.url, token=args.token, timeout=args.timeout) as client:
            other = another_system(client.model()["spec"])
            if other:
                parser.exit(1, f"the service at {args.url} serves {other}; this example "
                               "drives the pendulum (inverse_pendulum)\n")
            stats = run(client, args.steps, args.batch, args.seed, args.epsilon)
            try:
                learner: dict[str, Any] | None = client.learner()
            except ServiceError:  # the run is done: its summary is said all the same
                learner = None
    except ServiceError as e:  # before the first step: nothing to control against
        parser.exit(1, failure(args.url, e) + "\n")
    versions = (f"model version {stats.versions[0]} -> {stats.versions[-1]}"
                if stats.versions else "no mask answered")
    print(f"{stats.steps} steps, {stats.episodes} episodes ended, {stats.falls} falls, "
          f"{stats.overridden} actions overridden by the mask, {stats.unvouched} steps on "
          f"a mask nothing vouches for, {stats.unmasked} without a mask (failed closed); "
          f"{versions}; " + (f"learner: {learner['updates']} updates, "
                             f"{learner['transitions_logged']} transitions logged"
                             if learner is not None else "learner: no answer") +
          f"; {stats.dropped} transitions dropped")
    if stats.unsent:
        kept = sum(len(rows) for _, rows in stats.unsent)
        assert stats.post_error is not None  # what left them unsent
        parser.exit(1, f"{kept} transitions not taken ({len(stats.unsent)} batches, each "
                       f"under its batch id): {failure(args.url, stats.post_error)}\n")


def failure(url: str, e: Exception) -> str:
    """What a failed call says to the operator, with what to do about it."""
    if not isinstance(e, ServiceError):  # not the service's answer: what the post raised
        return f"posting to the service at {url} failed: {type(e).__name__}: {e}"
    if isinstance(e, ServiceUnreachable):  # no service there, or no HTTP
        return (f"cannot reach the service at {url}: {e} (start it with "
                "`safety-estimator serve`, or pass --url)")
    if isinstance(e, ServiceTimeout):  # it took the call and did not answer in time
        return (f"the service at {url} did not answer in time: {e} (a loaded or stalled "
                "service; --timeout gives it longer)")
    hint = TOKEN_HINTS.get(token_refusal(e))  # the one rule of what a refusal means
    if hint is None:
        return f"the service at {url} refused: {e}"
    # The service's detail says why; the client's hint (`e.hint`, its `token=`) is said
    # here in the loop's terms, --token: the cause once, then what the operator does.
    return f"the service at {url} refused: HTTP {e.status}: {e.detail} ({hint})"


TOKEN_HINTS = {
    "insufficient_scope": "pass the write token with --token: it reads too",
    "invalid_token": "pass the service's write token, SAFETY_ESTIMATOR_WRITE_TOKEN, with "
                     "--token: it reads too",
    "invalid_request": "the loop sends one, its --token's: a proxy between that adds its own "
                       "or changes the loop's must pass the loop's as it is",
    "writes_off": "once the service has a write token (SAFETY_ESTIMATOR_WRITE_TOKEN), pass "
                  "it with --token; a proxy before the service may refuse so too",
}
"""What the operator does about each kind of refused token (`trainer.outbox.token_refusal`),
after the service's detail, which says why."""


if __name__ == "__main__":
    main()
