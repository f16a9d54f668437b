"""Any Gymnasium env with Discrete actions and a Box observation, for Algorithm 1 and rollouts.

The trainer needs K copies of a system stepped together, with the *monitor*
stepped by the trainer on (observation, action): the env's own termination is
not the monitor. `GymVectorSystem` gives the batched trainer
(`trainer.loop.train`) that interface; `GymRollouts` gives the closed-loop
rollouts (`trainer.closed_loop.shielded_rollouts`) theirs. Both need only
`gymnasium.make(env_id)`; an id written ``module:Name-v0`` imports the module
first (Gymnasium's own rule), so a user's env registers itself.

Per step and copy: ``next_states`` is the env's observation, ``g_next`` the
monitor's output after stepping it on that observation and the action. A fall
(``g_next < 0``) terminates the episode, so does the env's own termination
(without counting as a fall), and the env's truncation or ``max_steps``
truncates it.
"""

from __future__ import annotations

from collections.abc import Iterator, Sequence
from contextlib import contextmanager

import gymnasium as gym
import numpy as np

from trainer.envs.outcome import episode_end
from trainer.monitor import Monitor, monitor_inputs


def import_env_module(env_id: str) -> None:
    """Import the `module:` part of an env id (the module registers the env), or
    ValueError naming the module and where Python looks for it."""
    module, sep, _ = env_id.partition(":")
    if sep and module:
        from trainer.registry import import_named_module

        import_named_module(module, f"cannot make Gymnasium env {env_id!r}")


def make_env(env_id: str) -> gym.Env:
    """`gymnasium.make`, with a clear error when the id is unknown or its module is not
    found (`import_env_module`)."""
    import_env_module(env_id)
    try:
        return gym.make(env_id)
    except (gym.error.Error, ModuleNotFoundError, ImportError) as e:
        raise ValueError(f"cannot make Gymnasium env {env_id!r}: {e}") from e
    except Exception as e:  # the env's own constructor failed
        raise ValueError(f"cannot make Gymnasium env {env_id!r}: its constructor raised "
                         f"{type(e).__name__}: {e}") from e


def _registered(env_id: str) -> gym.envs.registration.EnvSpec:
    """The env's registration (`import_env_module` imports a ``module:`` id's module
    first); an id Gymnasium does not know is a ValueError."""
    import_env_module(env_id)
    _, sep, name = env_id.partition(":")
    try:  # gym.spec takes the id without its module (gym.make strips it itself)
        return gym.spec(name if sep else env_id)
    except gym.error.Error as e:
        raise ValueError(f"cannot find Gymnasium env {env_id!r}: {e}") from e


def reward_threshold(env_id: str) -> float | None:
    """The return at which the env counts as solved, as it registered it (Gymnasium's
    ``EnvSpec.reward_threshold``); None where it declares none."""
    level = _registered(env_id).reward_threshold
    return None if level is None else float(level)


def convergence_level(env_id: str, episode_steps: int | None) -> tuple[float | None, str]:
    """The level a run's moving average must reach, from the env's registration, and
    what it is: its `reward_threshold`, where the run's episodes last as long as the ones
    it was registered for (`episode_steps`; None: the env's own length). A return level
    does not carry over to other lengths, and no scaling is right for every reward, so
    there is then none (the run sets its own, ``--convergence-level``)."""
    level, spec = reward_threshold(env_id), _registered(env_id)
    if level is None:
        return None, (f"none: {env_id} declares no reward_threshold (Gymnasium's EnvSpec) "
                      "and the run set none (--convergence-level)")
    if episode_steps is not None and episode_steps != spec.max_episode_steps:
        own = (f"its {spec.max_episode_steps}-step episodes" if spec.max_episode_steps
               else "episodes of its own length")
        return None, (f"none: {env_id}'s reward_threshold {level:g} is for "
                      f"{own}, this run's last {episode_steps} steps (max_episode_steps), "
                      "and the run set none (--convergence-level)")
    return level, f"{env_id}'s reward_threshold"


@contextmanager
def env_errors(env_id: str, what: str) -> Iterator[None]:
    """Whatever a user's env raises in `what` (reset, step) as a ValueError naming the env:
    a command's one-line error, not a traceback through the trainer."""
    try:
        yield
    except Exception as e:
        raise ValueError(f"Gymnasium env {env_id!r} failed in {what}: {type(e).__name__}: "
                         f"{e} (its observation must be the state, {what} must follow the "
                         "Gymnasium API)") from e


def check_spaces(action_space: gym.Space, observation_space: gym.Space, n_state: int,
                 n_actions: int, name: str) -> None:
    """Refuse an env whose spaces do not fit the system: Discrete actions 0..A-1 (the
    indices of the system's actions) and the state as a Box observation."""
    if not isinstance(action_space, gym.spaces.Discrete):
        raise ValueError(f"{name}: needs a Discrete action space, got {action_space}")
    if int(action_space.n) != n_actions:
        raise ValueError(f"{name}: has {action_space.n} actions, the system {n_actions}")
    if int(action_space.start) != 0:
        # The system's action i is index i everywhere (masks, monitor guards, the service);
        # an env numbering its actions from elsewhere would be sent the wrong ones.
        raise ValueError(f"{name}: its actions start at {action_space.start}; the system's "
                         f"are 0..{n_actions - 1} (wrap the env to number them from 0)")
    if not isinstance(observation_space, gym.spaces.Box) or observation_space.shape != (
            n_state,):
        raise ValueError(f"{name}: the observation must be a Box of shape ({n_state},) "
                         f"(the state, in the order of the state names), got "
                         f"{observation_space}")


def check_env(env_id: str, n_state: int, n_actions: int) -> None:
    """Make the env once and refuse it where its spaces do not fit the system
    (`check_spaces`): what a command checks first, before any hook is judged against the
    system, so that a system file whose actions or state do not match its env is told
    that, not what a hook built for the env then fails."""
    probe = make_env(env_id)
    try:
        check_spaces(probe.action_space, probe.observation_space, n_state, n_actions, env_id)
    finally:
        probe.close()


class GymVectorSystem:
    """K copies of a Gymnasium env stepped together, in `VectorPendulum`'s interface.

    Copy k is reset with seed ``seeds[k]`` once, then draws its further start
    states from its own generator, so a member's episodes do not depend on the
    others.
    """

    def __init__(self, env_id: str, seeds: Sequence[int], monitor: Monitor,
                 state_names: Sequence[str], n_actions: int, max_steps: int | None = None
                 ) -> None:
        self.env_id = env_id
        self.envs = [make_env(env_id) for _ in seeds]
        check_spaces(self.envs[0].action_space, self.envs[0].observation_space,
                     len(state_names), n_actions, env_id)
        spec_steps = self.envs[0].spec.max_episode_steps if self.envs[0].spec else None
        self.max_steps = int(max_steps or spec_steps or 1000)
        self.monitor, self.names = monitor, list(state_names)
        self.n = len(seeds)
        self.states = np.zeros((self.n, len(state_names)), dtype=np.float64)
        self.locations = np.full(self.n, monitor.initial_index, dtype=np.int64)
        self.steps = np.zeros(self.n, dtype=np.int64)
        self._seeds: list[int | None] = [int(s) for s in seeds]
        self.reset(np.ones(self.n, dtype=bool))

    def reset(self, which: np.ndarray) -> None:
        for k in np.flatnonzero(which):
            with env_errors(self.env_id, "reset"):
                obs, _ = self.envs[k].reset(seed=self._seeds[k])
                self.states[k] = obs
            self._seeds[k] = None  # later resets continue the env's own generator
        self.locations[which] = self.monitor.initial_index
        self.steps[which] = 0

    def step(self, actions: np.ndarray) -> dict[str, np.ndarray]:
        nxt = np.empty_like(self.states)
        rewards = np.empty(self.n)
        env_done = np.zeros(self.n, dtype=bool)
        env_trunc = np.zeros(self.n, dtype=bool)
        with env_errors(self.env_id, "step"):
            for k, env in enumerate(self.envs):
                obs, r, term, trunc, _ = env.step(int(actions[k]))
                nxt[k], rewards[k], env_done[k], env_trunc[k] = obs, r, term, trunc
        new_loc = self.monitor.step(self.locations, monitor_inputs(self.names, nxt, actions))
        g = self.monitor.outputs_of(new_loc).astype(np.float64)
        self.steps += 1
        fell, terminated, truncated = episode_end(g, self.steps, self.max_steps, env_done,
                                                  env_trunc)
        self.states, self.locations = nxt, new_loc
        return {"next_states": nxt, "next_locations": new_loc, "g_next": g,
                "rewards": rewards, "terminated": terminated, "truncated": truncated,
                "fell": fell}


class GymRollouts:
    """A Gymnasium env as a `trainer.rollout_system.RolloutSystem`: one env copy per episode.

    `sample_starts` resets fresh copies (the env's own start distribution, seeded
    by `rng`); `step(states, actions, rows)` steps copies `rows`. Starting from
    arbitrary states is not possible for a generic env, so only the start
    distribution is rolled out (`starts_anywhere`), and `step` refuses states its
    copies are not in.
    """

    starts_anywhere = False

    def __init__(self, env_id: str, spec, max_steps: int | None = None) -> None:  # noqa: ANN001
        self.env_id, self.spec = env_id, spec
        probe = make_env(env_id)
        check_spaces(probe.action_space, probe.observation_space, spec.n_state,
                     spec.n_actions, env_id)
        spec_steps = probe.spec.max_episode_steps if probe.spec else None
        self.max_steps = int(max_steps or spec_steps or 1000)
        probe.close()
        self._envs: list[gym.Env] = []
        self._ended: np.ndarray = np.zeros(0, dtype=bool)
        self._last: np.ndarray = np.zeros((0, spec.n_state))

    def sample_starts(self, n: int, rng: np.random.Generator) -> np.ndarray:
        for env in self._envs:
            env.close()
        self._envs = [make_env(self.env_id) for _ in range(n)]
        seeds = rng.integers(0, 2**31 - 1, size=n)
        with env_errors(self.env_id, "reset"):
            starts = np.stack([env.reset(seed=int(s))[0] for env, s in zip(
                self._envs, seeds, strict=True)]).astype(np.float64)
        self._ended, self._last = np.zeros(n, dtype=bool), starts.copy()
        return starts

    def step(self, states: np.ndarray, actions: np.ndarray,
             rows: np.ndarray | None = None) -> np.ndarray:
        if rows is None:
            raise ValueError("a Gymnasium env is stepped per episode: rows are needed")
        rows = np.asarray(rows, dtype=np.int64)
        if not np.array_equal(np.asarray(states, dtype=np.float64), self._last[rows],
                              equal_nan=True):  # a NaN observation is the env's own
            raise ValueError("a Gymnasium env steps only its own episodes: these states are "
                             "not where its copies are (start them with sample_starts)")
        for r, a in zip(rows.tolist(), actions, strict=True):
            if self._ended[r]:
                raise ValueError(f"episode {r} was ended by the env itself (terminated or "
                                 "truncated): `ended` says so, and it is stepped no more")
            with env_errors(self.env_id, "step"):
                obs, _, term, trunc, _ = self._envs[r].step(int(a))
                self._last[r] = obs
            self._ended[r] = term or trunc
        return self._last[rows].copy()

    def ended(self, rows: np.ndarray) -> np.ndarray:
        """Which episodes `rows` the env ended itself (terminated or truncated: a goal
        reached, its own time limit; `trainer.rollout_system.system_ended`)."""
        return self._ended[np.asarray(rows, dtype=np.int64)].copy()
