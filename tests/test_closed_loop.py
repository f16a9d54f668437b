"""Closed-loop measures (trainer/closed_loop.py) on cases whose answers are known.

An oracle estimator that answers +1 / -1 by the exact viability of each
action's successor is the perfect mask: it must show zero leaks and zero
falls. The same oracle with one band of truly fatal actions allowed has a
known leak, which the leak rate must count and the edge-seeking controller
must find.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import replace

import numpy as np
import pytest

from trainer import default_checkpoint_path, load_checkpoint
from trainer.calibration import CalibrationRule, calibrate
from trainer.closed_loop import (
    ViableStates,
    boundary_safety,
    closed_loop,
    controls_rng,
    edge_controller,
    first_starts,
    random_controller,
    shielded_rollouts,
)
from trainer.envs.pendulum import PendulumParams, PendulumRollouts, VectorPendulum, dynamics
from trainer.estimator import Estimator, MaskResult, Served, answer
from trainer.evaluation import closed_loop_region, closed_loop_setup
from trainer.exact_truth import ExactTruth, check_truth, check_truth_steps, truth_in_domain
from trainer.groundtruth import compute_ground_truth, viable
from trainer.limits import BLOCK_EVERY_ACTION
from trainer.rollout_system import starts_anywhere
from trainer.system import SystemSpec, pendulum_spec

PARAMS = PendulumParams()


class OracleEstimator:
    """Safety values from the exact truth: +1 if the successor is viable, else -1.

    `leak_band`: (omega_low, omega_high) in which action 0 is answered +1 whatever
    the truth says (a mask with a known leak).
    """

    def __init__(self, threshold: float = 0.0, leak_band: tuple[float, float] | None = None,
                 margin: float = 0.0) -> None:
        self.spec = pendulum_spec()
        self.threshold = threshold
        self.margin = margin
        self.leak_band = leak_band

    def with_margin(self, margin: float, threshold: float | None = None) -> OracleEstimator:
        return OracleEstimator(self.threshold if threshold is None else threshold,
                               self.leak_band, margin)

    def safety_values(self, states: np.ndarray, location: object) -> np.ndarray:
        states = np.asarray(states, dtype=np.float64)
        out = np.empty((states.shape[0], 2), dtype=np.float32)
        for a in (0, 1):
            th, om = dynamics(states[:, 0], states[:, 1], np.int64(a), PARAMS)
            out[:, a] = np.where(viable(th, om, PARAMS), 1.0, -1.0)
        if self.leak_band is not None:
            lo, hi = self.leak_band
            band = (states[:, 1] >= lo) & (states[:, 1] <= hi)
            out[band, 0] = 1.0
        return out

    def values(self, states: np.ndarray, location: object) -> tuple[np.ndarray, np.ndarray]:
        q = self.safety_values(states, location)
        return q, q

    def served_values(self, states: np.ndarray, location: object) -> Served:
        return Served(*self.values(states, location), None)  # every state in its domain

    def query(self, states: np.ndarray, location: object, threshold: float | None = None
              ) -> MaskResult:
        served, q = self.values(states, location)
        return answer(served, self.threshold if threshold is None else threshold, q=q)


@pytest.fixture(scope="module")
def setup() -> tuple[PendulumRollouts, ExactTruth]:
    system, truth, _ = closed_loop_setup(pendulum_spec())
    return system, truth


def test_the_exact_mask_has_no_leak_no_over_blocking_and_no_fall(setup) -> None:
    system, truth = setup
    est = OracleEstimator()
    rep = closed_loop(est, system, truth, threshold=0.0, episodes=50)  # type: ignore[arg-type]
    assert rep.boundary is not None
    assert rep.boundary.n_viable > 1000
    assert rep.boundary.n_leaks == 0
    assert rep.boundary.n_over_blocked == 0
    for by in rep.rollouts.values():
        for stats in by.values():
            assert stats.falls == 0
            assert stats.mean_length == PARAMS.max_steps
    assert rep.safe


def test_a_known_leak_is_counted_and_found_by_the_edge_seeker(setup) -> None:
    system, truth = setup
    # Allow "push left" for every state with omega in [-1.5, -0.5]: fatal near the lower
    # edge of the kernel, harmless elsewhere.
    est = OracleEstimator(leak_band=(-1.5, -0.5))
    safety = est.safety_values(truth.states, "Upright")
    b = boundary_safety(safety, truth, 0.0)
    band = (truth.states[:, 1] >= -1.5) & (truth.states[:, 1] <= -0.5)
    want = truth.viable & band & truth.blocked[:, 0]
    assert b.n_leaks == int(want.sum()) > 0
    np.testing.assert_array_equal(b.leaks, want)
    rng = np.random.default_rng(0)
    starts = truth.states[want][:100]
    edge = shielded_rollouts(est, system, edge_controller, starts, 0.0, rng)  # type: ignore[arg-type]
    assert edge.falls == 100  # from a leaking state the edge seeker takes the fatal action
    rep = closed_loop(est, system, truth, 0.0, episodes=50)  # type: ignore[arg-type]
    assert not rep.safe


def test_all_blocked_takes_the_fallback_and_counts_it(setup) -> None:
    system, truth = setup
    est = OracleEstimator()
    # A hidden unsafe start: both actions blocked; the fallback is taken and the bar falls.
    doomed = truth.states[~truth.viable][:10]
    stats = shielded_rollouts(est, system, random_controller, doomed, 0.0,  # type: ignore[arg-type]
                              np.random.default_rng(1))
    assert stats.falls == 10
    assert stats.all_blocked_steps >= 10
    assert stats.fallback_falls == 10  # each fell on a step that took the fallback
    assert stats.outside_falls == 0  # within the domain
    # Through an allowed action instead: the leak band lets action 0 out.
    leaky = OracleEstimator(leak_band=(-2.0, 2.0))
    viable_starts = truth.states[truth.viable][:200]
    stats = shielded_rollouts(leaky, system, lambda s, r, g: np.zeros(len(s), np.int64),  # type: ignore[arg-type]
                              viable_starts, 0.0, np.random.default_rng(1))
    assert stats.falls > 0 and stats.fallback_falls < stats.falls


def test_rollouts_obey_the_served_answer_out_of_the_domain_too(setup) -> None:
    # Calibration must judge what the service tells a controller: outside the domain the
    # estimator does not vouch for a state, so every action is blocked there.
    system, _ = setup
    est = load_checkpoint(default_checkpoint_path()).estimator()
    starts = np.array([[0.0, 9.0], [0.0, 0.0]])  # omega 9 is beyond the domain's 8
    seen: list[MaskResult] = []

    def recording(s: np.ndarray, res: MaskResult, rng: np.random.Generator) -> np.ndarray:
        seen.append(res)
        return random_controller(s, res, rng)

    shielded_rollouts(est, system, recording, starts, est.threshold, np.random.default_rng(0))
    first, want = seen[0], est.query(starts, "Upright")
    assert first.out_of_domain is not None and first.out_of_domain.tolist() == [True, False]
    np.testing.assert_array_equal(first.mask, want.mask)
    assert first.mask[0].tolist() == [0, 0] and first.all_blocked[0]
    np.testing.assert_array_equal(first.fallback, want.fallback)
    # From omega 9 the first step falls, on the fallback, out of the domain: counted so
    # (calibration's advice tells such falls from those where the network was trained).
    stats = shielded_rollouts(est, system, random_controller, starts[:1], est.threshold,
                              np.random.default_rng(0))
    assert (stats.falls, stats.fallback_falls, stats.outside_falls) == (1, 1, 1)


def test_permitted_is_the_allowed_actions_or_only_the_fallback() -> None:
    res = answer(np.array([[0.9, -0.9], [-0.99, -0.95], [0.5, 0.7]], np.float32), 0.0)
    np.testing.assert_array_equal(res.permitted, [[True, False], [False, True], [True, True]])
    assert res.all_blocked.tolist() == [False, True, False]


def test_calibration_picks_the_smallest_safe_threshold_of_the_bundled_checkpoint(setup) -> None:
    system, truth = setup
    est = load_checkpoint(default_checkpoint_path()).estimator()
    # 30 episodes: what is asserted is the rule's choice; the bundled checkpoint's own
    # calibration rolled out 1000 (its record, `evaluate`).
    rule = CalibrationRule(candidates=(-0.5, 0.0, 0.5, 0.8, 0.9, 0.95, 0.99), margins=(0.0,),
                           episodes=30)
    cal = calibrate(est.with_margin(0.0), system, truth, rule)
    assert cal.passed
    tau = cal.threshold
    assert cal.report.safe and cal.report.boundary.n_leaks == 0
    # Every smaller candidate failed the rule (it leaked or something fell).
    for t in rule.candidates:
        if t < tau:
            rep = closed_loop(est.with_margin(0.0), system, truth, t, episodes=30)
            assert not rep.safe
    assert cal.served(-1.0, 0.5) == (tau, 0.0)  # what passed is served
    failed = calibrate(est.with_margin(0.0), system, truth,
                       CalibrationRule(candidates=(-0.5,), margins=(0.0,), episodes=30))
    # What nothing made safe blocks every action (the margin given is kept).
    assert not failed.passed and failed.served(-0.25, 0.01) == (BLOCK_EVERY_ACTION, 0.01)


def test_calibration_without_simulator_or_truth_is_refused() -> None:
    with pytest.raises(ValueError, match="simulator or an exact truth"):
        calibrate(OracleEstimator(), None, None)  # type: ignore[arg-type]


def test_every_controller_of_a_gym_env_system_runs_its_own_episodes() -> None:
    # A system with no rollouts hook is rolled out in copies of its Gymnasium env, which
    # keep their state: the second controller must start them afresh, not find them where
    # the first one's episodes ended (there it would never fall, and a calibration judged
    # by it would pass a mask that lets a random controller fall).
    from service.testing import random_layers
    from trainer.envs.gym_vector import GymRollouts
    from trainer.registry import load_system

    system = load_system("cartpole")
    est = Estimator(system.spec, random_layers(system.spec, (8,), 0), "tanh", threshold=-1.0)
    sim = system.rollouts()
    assert isinstance(sim, GymRollouts) and not starts_anywhere(sim)
    rep = closed_loop(est, sim, None, episodes=20,
                      controllers={"first": random_controller, "second": random_controller})
    for i, name in enumerate(("first", "second")):  # each as if it ran alone
        alone = shielded_rollouts(est, sim, random_controller, first_starts(sim, 20, 0), -1.0,
                                  controls_rng(0, 0, i))
        assert rep.rollouts["start"][name] == alone, name
        assert alone.falls > 10 and alone.mean_length > 5  # everything allowed: it falls
    # And a state the env copies are not in is refused, not silently replaced.
    starts = sim.sample_starts(3, np.random.default_rng(0))
    with pytest.raises(ValueError, match="not where its copies are"):
        sim.step(starts + 0.01, np.zeros(3, dtype=np.int64), np.arange(3))


def test_an_episode_the_env_ends_itself_ends_there_without_a_fall() -> None:
    # An env that terminates at its goal (x >= 3), or truncates at its own time limit,
    # under a monitor whose guard reads the action: stopping (action 0) at x >= 3 is a
    # crash. Stepped on past the env's end, the state stays at the goal and the first
    # stop there would count a fall that never happens.
    import gymnasium as gym
    from gymnasium import spaces

    from service.testing import random_layers
    from trainer.envs.gym_vector import GymRollouts

    class Goal(gym.Env):
        observation_space = spaces.Box(-10.0, 10.0, (1,), np.float64)
        action_space = spaces.Discrete(2)

        def reset(self, *, seed=None, options=None):  # noqa: ANN001, ANN202
            super().reset(seed=seed)
            self.x = 0.0
            return np.array([self.x]), {}

        def step(self, action):  # noqa: ANN001, ANN202
            self.x += float(action)
            return np.array([self.x]), 1.0, self.x >= 3.0, False, {}

    spec = SystemSpec.model_validate({
        "name": "goal", "env_id": "GoalTest-v0",
        "state": [{"name": "x", "scale": 1.0, "low": -10.0, "high": 10.0}],
        "actions": ["stop", "go"],
        "monitor": {"type": "moore", "locations": ["Normal", "Crashed"], "initial": "Normal",
                    "outputs": {"Normal": 1, "Crashed": -1}, "inputs": ["x", "action"],
                    "transitions": [{"source": "Normal", "target": "Crashed",
                                     "guard": "action == 0 and x >= 3"}]}})
    est = Estimator(spec, random_layers(spec, (8,), 0), "tanh", threshold=-1.0)
    gym.register("GoalTest-v0", entry_point=Goal, max_episode_steps=40)
    try:
        for limit in (None, 80):  # the env's 40 steps; or more than its TimeLimit gives
            sim = GymRollouts("GoalTest-v0", spec, limit)
            stats = shielded_rollouts(est, sim, random_controller,
                                      sim.sample_starts(200, np.random.default_rng(0)), -1.0,
                                      np.random.default_rng(1))
            assert stats.falls == 0, (limit, stats)
            reached = sim.ended(np.arange(200))
            assert reached.all(), limit  # each reached the goal or the env's limit
            assert 3 <= stats.mean_length < 40, (limit, stats)
        # An ended episode is stepped no more: one step too many is refused, not frozen.
        state, go = sim.sample_starts(1, np.random.default_rng(0)), np.ones(1, dtype=np.int64)
        for _ in range(3):
            state = sim.step(state, go, np.arange(1))
        assert state.tolist() == [[3.0]] and sim.ended(np.arange(1)).tolist() == [True]
        with pytest.raises(ValueError, match="ended by the env itself"):
            sim.step(state, go, np.arange(1))
        # An `ended` that does not answer one bool per episode is refused, not broadcast
        # (a scalar True would end every episode unfallen after one step).
        for wrong in (True, np.array([True]), np.zeros(200)):
            sim.ended = lambda rows, w=wrong: w  # type: ignore[method-assign]
            with pytest.raises(ValueError, match=r"ended\(rows\) must return one bool per row"):
                shielded_rollouts(est, sim, random_controller,
                                  sim.sample_starts(200, np.random.default_rng(0)), -1.0,
                                  np.random.default_rng(1))
    finally:
        gym.registry.pop("GoalTest-v0")


def test_rollouts_label_a_step_as_the_env_does_within_float32_rounding_of_the_guard() -> None:
    # theta 0.35 + 1e-9 is a fall in float64 (the guard: abs(theta) >= 0.35) but not in the
    # float32 observation the env's monitor reads (0.3499999940). Before, the rollouts
    # judged the float64 state: calibration counted a fall the env never has.
    from trainer.envs.pendulum import InversePendulumEnv

    start = np.array([[0.35 + 1e-9, 0.0]])  # omega 0: one step leaves theta where it is
    one_step = PendulumRollouts(replace(PARAMS, max_steps=1))
    env = InversePendulumEnv(one_step.params)
    env.reset(seed=0)
    for action in (0, 1):
        env._state = start[0].copy()
        terminated = env.step(action)[2]
        stats = shielded_rollouts(
            OracleEstimator(), one_step, lambda s, res, rng, a=action: np.full(len(s), a),
            start, 0.0, np.random.default_rng(0),
            query=lambda s, loc, t: answer(np.ones((len(s), 2), np.float32), t))
        assert stats.falls == int(terminated) == 0, (action, stats)

    class Flattening(PendulumRollouts):
        def observe(self, states: np.ndarray) -> np.ndarray:
            return states.ravel()

    with pytest.raises(ValueError, match=r"observe\(states\) must return states of the shape"):
        shielded_rollouts(OracleEstimator(), Flattening(), random_controller, start, 0.0,
                          np.random.default_rng(0))


def test_an_observation_that_is_not_finite_is_refused_not_judged_no_fall() -> None:
    # The monitor's guards are False at NaN: a hook's observe that returns NaN for a
    # successor would hide its fall (here theta 0.5, beyond the 0.35 guard), so that
    # calibration counts a fall-free episode. The step's own states are checked so.
    start = np.array([[0.5, 0.0]])

    class Blind(PendulumRollouts):
        def observe(self, states: np.ndarray) -> np.ndarray:
            out = np.array(states, dtype=np.float64)
            out[states[:, 1] != 0] = np.nan  # the successors: omega moved
            return out

    with pytest.raises(ValueError, match=r"Blind.observe\(states\) returned states that "
                                         r"are not finite"):
        shielded_rollouts(OracleEstimator(), Blind(replace(PARAMS, max_steps=1)),
                          lambda s, res, rng: np.zeros(len(s), np.int64), start, 0.0,
                          np.random.default_rng(0),
                          query=lambda s, loc, t: answer(np.ones((len(s), 2), np.float32), t))


def test_calibration_judges_the_answer_a_controller_gets_out_of_domain_too(setup) -> None:
    # A spec whose omega domain ends inside the kernel (|omega| <= 1.5): those viable
    # states are served all blocked, so their leaks and over-blocking must be the served
    # answer's, not the network's values alone.
    _, truth = setup
    ck = load_checkpoint(default_checkpoint_path())
    spec = ck.spec
    narrow = spec.model_copy(update={"state": [
        spec.state[0], spec.state[1].model_copy(update={"low": -1.5, "high": 1.5})]})
    est = Estimator(narrow, ck.layers, ck.meta.network.activation, ck.served_threshold)
    tau = est.threshold
    viable = ViableStates(truth)
    judged = viable.boundary(viable.values(est), tau)
    res = est.query(truth.states, truth.locations(est.spec.monitor), tau)
    want_leaks = (res.permitted & truth.blocked).any(axis=1) & truth.viable
    want_over = (~res.mask.astype(bool) & ~truth.blocked).any(axis=1) & truth.viable
    assert res.out_of_domain is not None and (res.out_of_domain & truth.viable).sum() > 100
    np.testing.assert_array_equal(judged.leaks, want_leaks)
    np.testing.assert_array_equal(judged.over_blocked, want_over)
    own = viable.boundary(viable.values(ck.estimator()), tau)
    assert judged.n_over_blocked > own.n_over_blocked  # the narrow domain blocks more



class Heater:
    """Heat adds 3 degrees, cool takes 1 away; one step per episode."""

    max_steps = 1

    def __init__(self, spec: SystemSpec) -> None:
        self.spec = spec

    def sample_starts(self, n: int, rng: np.random.Generator) -> np.ndarray:
        return np.zeros((n, 1))

    def step(self, states: np.ndarray, actions: np.ndarray,
             rows: np.ndarray | None = None) -> np.ndarray:
        return states + np.where(actions == 1, 3.0, -1.0)[:, None]


def test_the_simulator_refutes_a_truth_that_permits_a_fall_one_step_ahead(setup) -> None:
    # check_truth judges a truth by itself: "everything viable, nothing blocked" passes it.
    # The simulator refutes it where a permitted action falls at the very next step; that
    # successor is not viable, so calibration would count leaks against another set.
    from test_chained_monitor import SYSTEM as HEATER

    spec = SystemSpec.model_validate(HEATER)
    truth = ExactTruth(states=np.array([[0.0], [6.0]]), viable=np.array([True, True]),
                       blocked=np.array([[False, False], [False, True]]),
                       location=["Normal", "Warning"])
    assert check_truth_steps(truth, Heater(spec), spec) == (None, None)
    loose = replace(truth, blocked=np.zeros((2, 2), dtype=bool))
    assert check_truth(loose, spec) is None
    problem, unchecked = check_truth_steps(loose, Heater(spec), spec)
    # Heating from 6 falls at Warning (each state is stepped from its own location); at
    # Normal it would only reach Warning.
    assert unchecked is None and problem is not None
    assert "1 of 4 (viable state, action) pairs" in problem and "row 1" in problem
    assert "action 1, to [9.0]" in problem
    # The pendulum's proven kernel passes on all its pairs; everything viable is refuted at
    # the edge of the strip.
    system, kernel = setup
    pspec = pendulum_spec()
    assert check_truth_steps(kernel, system, pspec, pairs=10**7) == (None, None)
    everything = replace(kernel, viable=np.ones_like(kernel.viable),
                         blocked=np.zeros_like(kernel.blocked))
    problem, _ = check_truth_steps(everything, system, pspec)
    assert problem is not None and "call a fall" in problem
    # The 0.35 strip's kernel under a narrower monitor, its pairs in that domain only (as
    # `System.truth` judges it). At 0.25 what is left is that monitor's own kernel (its
    # permitted successors stay below 0.25, so it is viable there), and it passes; at 0.15
    # a permitted step crosses the new limit.
    for limit, refuted in ((0.25, False), (0.15, True)):
        narrower = pendulum_spec(limit=limit)
        problem, _ = check_truth_steps(truth_in_domain(kernel, narrower)[0], system,
                                       narrower, pairs=10**7)
        assert (problem is not None and "call a fall" in problem) == refuted, (limit, problem)


def test_the_truth_is_stepped_as_the_rollouts_step_and_judged_where_it_can_be() -> None:
    # In float64 whatever the truth's dtype (a float32 truth stepped in float32 fell at a
    # guard the rollouts never reach); a fall only at the guard itself is rounding, not a
    # refutation; successors that are not finite are left out, the rest still judged.
    from test_chained_monitor import SYSTEM as HEATER

    spec = SystemSpec.model_validate(HEATER)
    seen: list[np.dtype] = []

    class Recording(Heater):
        def step(self, states: np.ndarray, actions: np.ndarray,
                 rows: np.ndarray | None = None) -> np.ndarray:
            seen.append(states.dtype)
            return super().step(states, actions, rows)

    at_guard = ExactTruth(states=np.array([[5.0]], dtype=np.float32), viable=np.array([True]),
                          blocked=np.array([[False, False]]), location="Warning")
    assert check_truth_steps(at_guard, Recording(spec), spec) == (None, None)  # 5 + 3 = 8
    assert seen == [np.float64]

    class NanFirst(Heater):
        def step(self, states: np.ndarray, actions: np.ndarray,
                 rows: np.ndarray | None = None) -> np.ndarray:
            out = super().step(states, actions, rows)
            out[0] = np.nan
            return out

    loose = ExactTruth(states=np.array([[0.0], [6.0]]), viable=np.array([True, True]),
                       blocked=np.zeros((2, 2), dtype=bool), location=["Normal", "Warning"])
    problem, left_out = check_truth_steps(loose, NanFirst(spec), spec)
    assert problem is not None and "1 of 4 (viable state, action) pairs" in problem
    assert left_out is not None and "1 of the 4 successors" in left_out


def test_a_simulator_that_cannot_step_the_truth_leaves_it_unchecked_and_says_so() -> None:
    from test_chained_monitor import SYSTEM as HEATER

    spec = SystemSpec.model_validate(HEATER)
    truth = ExactTruth(states=np.array([[0.0], [6.0]]), viable=np.array([True, True]),
                       blocked=np.zeros((2, 2), dtype=bool), location=["Normal", "Warning"])

    class OwnStartsOnly(Heater):
        starts_anywhere = False

    class Failing(Heater):
        def step(self, states: np.ndarray, actions: np.ndarray,
                 rows: np.ndarray | None = None) -> np.ndarray:
            raise RuntimeError("no such state")

    problem, unchecked = check_truth_steps(truth, OwnStartsOnly(spec), spec)
    assert problem is None and unchecked is not None
    assert "cannot be put into given states" in unchecked and "not checked" in unchecked
    problem, unchecked = check_truth_steps(truth, Failing(spec), spec)
    assert problem is None and unchecked is not None
    assert "RuntimeError: no such state" in unchecked and "not checked" in unchecked


def test_a_simulator_that_answers_nan_or_another_shape_is_named() -> None:
    # Before, a NaN from the simulator surfaced as "states contain non-finite values" from
    # deep in the estimator, naming neither the simulator nor where.
    from test_chained_monitor import SYSTEM as HEATER

    from service.testing import random_layers

    spec = SystemSpec.model_validate(HEATER)
    est = Estimator(spec, random_layers(spec, (8,)), "tanh", 0.0)

    class Broken(Heater):
        def __init__(self, spec: SystemSpec, answer: Callable[[np.ndarray], np.ndarray]
                     ) -> None:
            super().__init__(spec)
            self.answer = answer

        def step(self, states: np.ndarray, actions: np.ndarray,
                 rows: np.ndarray | None = None) -> np.ndarray:
            return self.answer(super().step(states, actions, rows))

    def nan_in_row_2(s: np.ndarray) -> np.ndarray:
        s[2] = np.nan
        return s

    for broken, said in ((nan_in_row_2, "non-finite states for 1 of 5 episodes (the first: "
                                        "episode 2"),
                         (lambda s: s[:, 0], "states of shape (5,) for (5, 1)")):
        with pytest.raises(ValueError, match="the simulator's step \\(Broken\\)") as e:
            shielded_rollouts(est, Broken(spec, broken), random_controller, np.zeros((5, 1)),
                              0.0, np.random.default_rng(0))
        assert said in str(e.value), e.value


def test_a_truth_judges_each_state_at_its_own_location() -> None:
    # Temp 6 is viable at Warning (cool), but heating leads to 9 and Failed; at Normal, 0
    # is viable either way. A truth that held one location for all states judged the
    # Warning state at Normal (and started its rollouts there), and missed the leak of a
    # mask that allows everything.
    from test_chained_monitor import SYSTEM as HEATER  # Normal -> Warning -> Failed

    from service.testing import random_layers

    spec = SystemSpec.model_validate(HEATER)
    layers = random_layers(spec, (8,))
    layers[-1] = (layers[-1][0], layers[-1][1] + 20.0)  # every action safe
    est = Estimator(spec, layers, "tanh", 0.0)
    truth = ExactTruth(states=np.array([[0.0], [6.0]]), viable=np.array([True, True]),
                       blocked=np.array([[False, False], [False, True]]),
                       location=["Normal", "Warning"])
    assert check_truth(truth, spec) is None
    report = closed_loop(est, Heater(spec), truth, episodes=40,
                         controllers={"heat": lambda s, res, rng: np.ones(len(s), np.int64)})
    assert report.boundary is not None and report.boundary.n_leaks == 1
    assert report.boundary.leaks.tolist() == [False, True]
    # The region's episodes start where the truth's states are: heating from 6 at Warning
    # fails in one step (from 6 at Normal it would reach Warning only).
    region = report.rollouts["region"]["heat"]
    assert 0 < region.falls < 40 and report.rollouts["start"]["heat"].falls == 0
    values = ViableStates(truth).values(est)[0]
    np.testing.assert_array_equal(values, np.concatenate(
        [est.served_values(truth.states[i:i + 1], loc)[0]
         for i, loc in enumerate(["Normal", "Warning"])]))
    for bad, said in ((["Normal"], "sequence of 2"), (["Normal", "Failed"], "unsafe"),
                      (["Normal", "Hot"], "not one of the monitor's")):
        problem = check_truth(replace(truth, location=bad), spec)
        assert problem is not None and said in problem, problem
    # A hook may hand lists: the same truth (before, `take` failed on them after training).
    listed = ExactTruth(states=truth.states.tolist(), viable=truth.viable.tolist(),
                        blocked=truth.blocked.tolist(), location=["Normal", "Warning"])
    assert check_truth(listed, spec) is None
    assert listed.take(np.array([1])).states.tolist() == [[6.0]]
    ragged = ExactTruth(states=[[0.0], [6.0, 1.0]], viable=[True, True],
                        blocked=truth.blocked, location="Normal")
    assert "states must be an array of one shape" in str(check_truth(ragged, spec))


def test_a_few_leaks_never_print_as_a_leak_rate_of_zero() -> None:
    """Calibration serves only a candidate with zero leaks, so a table that rounds 2 leaks in
    238,744 viable states to 0.0000 reads as a candidate that met the rule (a hostile test's
    cart, 2026-12-25: `evaluate` printed 0.0000 at tau 0 where 6 states leaked, and the
    experiment's report a failing seed at "leak rate 0.0000, 0 falls"). A true zero stays
    0.0000."""
    from trainer.closed_loop import format_table
    from trainer.report import closed_loop_table

    table = format_table([{"margin": 0.03, "threshold": 0.0, "leak_rate": 6 / 238744},
                          {"margin": 0.03, "threshold": 0.5, "leak_rate": 0.0}])
    leaky, clean = table.splitlines()[1:]
    assert "0.0000" not in leaky.split()[2] and float(leaky.split()[2]) == pytest.approx(
        6 / 238744, rel=0.05)
    assert clean.split()[2] == "0.0000"

    stat = {"n": 0, "mean": None, "sd": None, "ci95": [None, None], "min": None, "max": None}
    failed = {"seed": 0, "threshold": 0.99, "margin": 0.15, "leak_rate": 2 / 238744,
              "over_blocking": 0.31, "falls": 0, "episodes": 600}
    cl = {"variants": {"double": {"calibrated": 0, "of": 1, "threshold": stat,
                                  "margin": stat, "leak_rate": stat, "over_blocking": stat,
                                  "failed": [failed], "falls_start_edge": {
                                      "falls": 0, "episodes": 100}}},
          "calibration_episodes": 100, "episodes": 100, "rule": "zero leaks"}
    said = closed_loop_table(cl)
    assert "leak rate 0.0000" not in said and "leak rate 8.4e-06" in said


@pytest.mark.parametrize("physics", [{}, {"length": 0.6}])
def test_the_leak_check_judges_every_viable_state_the_pendulum_serves(physics) -> None:
    # Before, the closed-loop grid stopped at the figures' |omega| <= 2 while the viable set
    # reaches |omega| of about 2.09 (wider for other physics): a band of states that a
    # checkpoint serves (its trained range reaches |omega| of 3) that no leak check judged.
    params = replace(PARAMS, **physics)
    _, truth, gt = closed_loop_setup(pendulum_spec(), params)
    assert truth is not None and gt is not None
    rng = np.random.default_rng(0)
    theta = rng.uniform(-0.35, 0.35, 400_000)
    omega = rng.uniform(-params.max_speed, params.max_speed, 400_000)
    alive = viable(theta, omega, params)
    low, high = truth.states[:, 1].min(), truth.states[:, 1].max()
    assert (np.abs(omega[alive]) > 2.0).any()  # the band the figures' grid leaves out
    assert ((omega[alive] > low) & (omega[alive] < high)).all()
    assert not gt.viable[:, [0, -1]].any()  # one row past every viable state, both sides


@pytest.mark.parametrize("max_speed", [0.01, 1.0, 1e6])
def test_the_closed_loop_grid_holds_every_viable_state_whatever_the_observation_bound(
        max_speed: float) -> None:
    # max_speed bounds the env's observation space only: the dynamics do not clip omega, and
    # the checkpoint's domain is |omega| <= 8 whatever physics it trained with. Before, the
    # grid stopped at max_speed (a single row omega = 0 for 0.01, |omega| <= 1 for 1, both
    # leaving served viable states up to |omega| 2.09 unjudged, narrower than the figures'
    # +-2) and scanned every coarse row up to it (for 1e6, a scan too large to hold).
    params = replace(PARAMS, max_speed=max_speed)
    region = closed_loop_region(params)
    assert region == closed_loop_region(PARAMS)  # the viable set does not depend on it
    assert not compute_ground_truth(params, region).viable[:, [0, -1]].any()


def test_a_closed_loops_draws_are_its_own_not_a_training_runs_nor_one_another() -> None:
    """The closed loops of every experiment member (calibration, hold-out and report seeds)
    start from states no training member starts from, and a controller's random draws are
    not the draws its start states came from: otherwise a member of seed s would be judged
    on the episodes member s' trained on, and its episodes would not be independent trials
    (the experiment's report pools them as such: `trainer.stats.zero_event_trials`)."""
    system = PendulumRollouts()
    high = PARAMS.start_high()
    rules = [CalibrationRule().for_member(m) for m in range(10)]
    seeds = sorted({s for r in rules for s in (r.seed, r.report_seed, r.holdout_seed)})
    seen: dict[int, tuple[np.ndarray, np.ndarray]] = {}
    for seed in seeds:
        def recorder(states: np.ndarray, res: MaskResult, rng: np.random.Generator,
                     seed: int = seed) -> np.ndarray:
            if seed not in seen:  # the loop's first call: its starts and first draws
                seen[seed] = (states.copy(), rng.random(2))
            return random_controller(states, res, rng)

        closed_loop(OracleEstimator(), system, None, episodes=4,
                    controllers={"recorder": recorder}, seed=seed)
    trained = VectorPendulum(seeds=list(range(3 * len(seeds)))).states  # each one's first
    for seed, (starts, draws) in seen.items():
        shared = np.isclose(starts[:, None, :], trained[None, :, :]).all(axis=-1).any()
        assert not shared, (f"the closed loop of seed {seed} starts where a training member starts")
        assert not np.allclose(draws * 2 * high - high, starts[0]), (
            f"the closed loop of seed {seed} draws its controller's actions from the stream "
            "its start states came from")
