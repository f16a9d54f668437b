"""Tests of the inverse pendulum (trainer/envs/pendulum.py): Gymnasium API, dynamics, episodes."""

from __future__ import annotations

import math
import warnings

import gymnasium
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

import trainer.envs  # noqa: F401  (registers ENV_ID)
from trainer.envs.pendulum import (
    ACTION_NAMES,
    ENV_ID,
    InversePendulumEnv,
    PendulumParams,
    VectorPendulum,
    angular_acceleration,
    dynamics,
)

PARAMS = PendulumParams()
PUSH_LEFT, PUSH_RIGHT = 0, 1


def stabilising(obs: np.ndarray) -> int:
    """A PD-like policy that keeps the bar upright from the default start range."""
    return PUSH_LEFT if obs[0] + 0.3 * obs[1] > 0 else PUSH_RIGHT


# ------------------------------------------------------------------ Gymnasium API


@pytest.mark.filterwarnings("ignore:.*alternative render modes")  # no spec when made directly
def test_check_env_passes() -> None:
    check_env(InversePendulumEnv())


def test_registered_env_passes_check_env_without_warnings() -> None:
    env = gymnasium.make(ENV_ID)
    assert isinstance(env.unwrapped, InversePendulumEnv)
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # made through the registry: no spec warning either
        check_env(env.unwrapped)
    obs, info = env.reset(seed=3)
    assert env.observation_space.contains(obs)
    assert info == {"location": "Upright", "output": 1}
    obs, reward, terminated, truncated, info = env.step(PUSH_RIGHT)
    assert env.observation_space.contains(obs) and reward == 1.0
    assert not terminated and not truncated


def test_spaces_and_action_names() -> None:
    env = InversePendulumEnv()
    assert env.action_space == gymnasium.spaces.Discrete(2)
    assert ACTION_NAMES == ("push_left", "push_right")
    assert env.observation_space.shape == (2,) and env.observation_space.dtype == np.float32


def test_invalid_action_is_refused() -> None:
    env = InversePendulumEnv()
    env.reset(seed=0)
    with pytest.raises(ValueError, match="action must be 0 or 1"):
        env.step(2)


# ------------------------------------------------------------------ dynamics


def test_equilibrium_angle_value_and_zero_acceleration() -> None:
    eq = PARAMS.equilibrium_angle()
    assert round(eq, 3) == 0.201
    # tan(theta) = 2|F| / (m |g|) = 4 / 19.62
    assert eq == pytest.approx(math.atan(4.0 / 19.62), abs=1e-12)
    # Pushing against the tilt exactly balances gravity there, on both sides.
    assert float(angular_acceleration(eq, PUSH_LEFT, PARAMS)) == pytest.approx(0.0, abs=1e-12)
    assert float(angular_acceleration(-eq, PUSH_RIGHT, PARAMS)) == pytest.approx(0.0, abs=1e-12)


def test_beyond_equilibrium_gravity_wins_inside_force_wins() -> None:
    # theta > 0: the restoring force is push_left. Beyond 0.201 the bar still
    # accelerates away from upright (alpha > 0), inside it is pulled back.
    assert float(angular_acceleration(0.21, PUSH_LEFT, PARAMS)) > 0.0
    assert float(angular_acceleration(0.19, PUSH_LEFT, PARAMS)) < 0.0
    # Mirror image: theta < 0, the restoring force is push_right.
    assert float(angular_acceleration(-0.21, PUSH_RIGHT, PARAMS)) < 0.0
    assert float(angular_acceleration(-0.19, PUSH_RIGHT, PARAMS)) > 0.0
    # Pushing with the tilt always accelerates away.
    assert float(angular_acceleration(0.05, PUSH_RIGHT, PARAMS)) > 0.0


def test_angular_acceleration_hand_computed() -> None:
    # alpha = (F d cos(theta) + m g (d/2) sin(theta)) / (m d^2 / 3)
    want = (2.0 * 1.0 * math.cos(0.1) + 2.0 * 9.81 * 0.5 * math.sin(0.1)) / (2.0 / 3.0)
    assert want == pytest.approx(4.454061, abs=1e-6)
    assert float(angular_acceleration(0.1, PUSH_RIGHT, PARAMS)) == pytest.approx(want, rel=1e-12)
    want_left = (-2.0 * math.cos(0.1) + 9.81 * math.sin(0.1)) / (2.0 / 3.0)
    assert float(angular_acceleration(0.1, PUSH_LEFT, PARAMS)) == pytest.approx(want_left, 1e-12)
    # At rest upright only the force acts: alpha = +-F d / I = +-3.
    assert float(angular_acceleration(0.0, PUSH_RIGHT, PARAMS)) == pytest.approx(3.0)
    assert float(angular_acceleration(0.0, PUSH_LEFT, PARAMS)) == pytest.approx(-3.0)


def test_euler_step_hand_computed() -> None:
    alpha = (2 * 1 * math.cos(0.1) + 2 * 9.81 * 0.5 * math.sin(0.1)) / (2 / 3)
    theta1, omega1 = dynamics(np.float64(0.1), np.float64(0.2), np.int64(1), PARAMS)
    assert float(theta1) == pytest.approx(0.1 + 0.1 * 0.2, rel=1e-12)  # 0.12
    assert float(omega1) == pytest.approx(0.2 + 0.1 * alpha, rel=1e-12)  # 0.6454061
    assert float(omega1) == pytest.approx(0.645406, abs=1e-6)
    # The vectorised pendulum applies the same step.
    vec = VectorPendulum([0])
    vec.states[:] = [[0.1, 0.2]]
    out = vec.step(np.array([PUSH_RIGHT]))
    np.testing.assert_allclose(out["next_states"], [[0.12, 0.2 + 0.1 * alpha]], rtol=1e-12)


def test_env_step_follows_dynamics_from_its_start_state() -> None:
    env = InversePendulumEnv()
    obs, _ = env.reset(seed=11)
    theta, omega = float(obs[0]), float(obs[1])
    obs1, *_ = env.step(PUSH_RIGHT)
    alpha = (2.0 * math.cos(theta) + 9.81 * math.sin(theta)) / (2.0 / 3.0)
    np.testing.assert_allclose(obs1, [theta + 0.1 * omega, omega + 0.1 * alpha], rtol=1e-5)


# ------------------------------------------------------------------ episodes


def test_reset_is_deterministic_and_within_start_range() -> None:
    a, b = InversePendulumEnv(), InversePendulumEnv()
    for seed in range(50):
        obs_a, info = a.reset(seed=seed)
        obs_b, _ = b.reset(seed=seed)
        np.testing.assert_array_equal(obs_a, obs_b)
        assert np.all(np.abs(obs_a) <= 0.15)
        assert info["location"] == "Upright" and info["output"] == 1
    starts = {tuple(a.reset(seed=s)[0]) for s in range(50)}
    assert len(starts) == 50  # different seeds, different starts
    # A bigger start range is honoured.
    wide = InversePendulumEnv(PendulumParams(start_range=0.3))
    obs = np.array([wide.reset(seed=s)[0] for s in range(200)])
    assert np.all(np.abs(obs) <= 0.3) and np.abs(obs).max() > 0.15


def test_reward_and_termination_on_fall() -> None:
    env = InversePendulumEnv()
    obs, _ = env.reset(seed=1)
    rewards, thetas = [], []
    for _ in range(200):
        obs, reward, terminated, truncated, info = env.step(PUSH_RIGHT)  # push it over
        rewards.append(reward)
        thetas.append(float(obs[0]))
        if terminated or truncated:
            break
    assert terminated and not truncated
    assert rewards[-1] == 0.0 and all(r == 1.0 for r in rewards[:-1])
    assert len(rewards) > 1
    assert thetas[-1] >= 0.35 and all(abs(t) < 0.35 for t in thetas[:-1])
    assert info == {"location": "Fallen", "output": -1}


def test_truncated_at_200_steps_not_terminated() -> None:
    env = InversePendulumEnv()
    for seed in range(3):
        obs, _ = env.reset(seed=seed)
        total, steps = 0.0, 0
        while True:
            obs, reward, terminated, truncated, info = env.step(stabilising(obs))
            total += reward
            steps += 1
            if terminated or truncated:
                break
        assert steps == 200 and truncated and not terminated
        assert total == 200.0
        assert info["location"] == "Upright"


def test_vector_pendulum_agrees_with_env_step_for_step() -> None:
    seeds = [0, 5, 17]
    params = PendulumParams(max_steps=30)  # short episodes: several truncations and falls
    envs = [InversePendulumEnv(params) for _ in seeds]
    obs = [env.reset(seed=s)[0] for env, s in zip(envs, seeds, strict=True)]
    vec = VectorPendulum(seeds, params)
    rng = np.random.default_rng(0)
    n_term = n_trunc = 0
    for t in range(300):
        np.testing.assert_array_equal(np.array(obs), vec.states.astype(np.float32))
        # Mostly stabilising, sometimes random, so both endings occur.
        actions = np.array([
            stabilising(o) if rng.random() < 0.85 or t % 60 < 30 else int(rng.integers(2))
            for o in obs
        ])
        out = vec.step(actions)
        done = np.zeros(len(seeds), dtype=bool)
        for k, env in enumerate(envs):
            o, reward, terminated, truncated, info = env.step(int(actions[k]))
            np.testing.assert_array_equal(o, out["next_states"][k].astype(np.float32))
            assert reward == out["rewards"][k]
            assert terminated == bool(out["terminated"][k])
            assert truncated == bool(out["truncated"][k])
            assert info["output"] == out["g_next"][k]
            assert info["location"] == vec.monitor.locations[out["next_locations"][k]]
            obs[k] = o
            if terminated or truncated:
                done[k] = True
                n_term += terminated
                n_trunc += truncated
                obs[k], _ = env.reset()  # the env's generator continues, as the member's does
        vec.reset(done)
    assert n_term > 0 and n_trunc > 0


def test_the_monitor_reads_the_observation_the_controller_gets() -> None:
    # Theta lands 4e-9 above the 0.35 limit in float64, which the float32 observation
    # rounds below it: the env's location must be the one the service's monitor gives for
    # the observation, or the transition a client builds from what it sees is refused as
    # mislabelled (and a real fall would be lost with its batch).
    import orjson

    from service.validation import Validator
    from trainer.system import pendulum_spec
    from trainer.transitions import wire_record

    env = InversePendulumEnv()
    env.reset(seed=0)
    env._state = np.array([0.3, 0.5 + 4e-8])
    obs = env._obs()
    nobs, _, _, _, info = env.step(0)
    assert env._state[0] > 0.35 > float(nobs[0])  # the case this test is about
    v = Validator(pendulum_spec(), max_batch=16, max_transitions=16)
    record = wire_record(obs.tolist(), "Upright", 0, nobs.tolist(), info["location"])
    assert len(v.transitions_json(orjson.dumps([record]), None)) == 1


def test_the_batched_trainer_labels_a_step_as_the_env_does_at_the_float32_limit() -> None:
    # The same step as above, taken by the batched trainer's pendulums: before, they read
    # the float64 state, called it a fall the env does not, and the stored float32 row was
    # refused as mislabelled where the online learner seeded its buffers from the core.
    from trainer.system import pendulum_spec
    from trainer.transitions import Transitions

    env = InversePendulumEnv()
    env.reset(seed=0)
    env._state = np.array([0.3, 0.5 + 4e-8])
    vec = VectorPendulum([0])
    vec.states[0] = [0.3, 0.5 + 4e-8]
    _, _, terminated, _, info = env.step(0)
    out = vec.step(np.array([0]))
    assert vec.states[0, 0] > 0.35  # the case this test is about
    assert bool(out["terminated"][0]) is terminated is False
    assert vec.monitor.locations[out["next_locations"][0]] == info["location"] == "Upright"
    row = Transitions(states=np.array([[0.3, 0.5 + 4e-8]]), locations=np.array([0]),
                      actions=np.array([0]), next_states=out["next_states"],
                      next_locations=out["next_locations"]).stored()
    bad = pendulum_spec().domain.outside_transitions(
        row.states, row.locations, row.actions, row.next_states, row.next_locations)
    assert bad is None or not bad.any()
