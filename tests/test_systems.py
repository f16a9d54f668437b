"""Systems as data: the tank and its exact truth, system files, the SafetyMask wrappers."""

from __future__ import annotations

import json
import warnings
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

import trainer  # noqa: F401  (registers the envs)
from service.shield import ServiceMaskSource
from trainer import load_estimator
from trainer.closed_loop import closed_loop
from trainer.envs.tank import TankEnv, TankParams, TankRollouts, tank_dynamics, tank_truth
from trainer.estimator import MaskResult, Served, answer
from trainer.registry import BUNDLED, bundled_path, load_system, parse_system
from trainer.wrappers import EstimatorSource, SafetyMask, SafetyMaskVector

# --- the tank ------------------------------------------------------------------


def test_tank_truth_is_the_greatest_fixed_point_of_viability() -> None:
    p = TankParams()
    t = tank_truth(p)
    index = {tuple(s): i for i, s in enumerate(t.states)}
    for i, s in enumerate(t.states):
        succ = [tank_dynamics(s[None], np.array([a]), p)[0] for a in range(3)]
        ok = [tuple(n) in index and t.viable[index[tuple(n)]] for n in succ]
        assert t.blocked[i].tolist() == [not o for o in ok]
        assert t.viable[i] == any(ok)
    # Hand-checked corners: full inflow just below the top cannot be stopped; at rest in the
    # middle everything is fine.
    assert not t.viable[index[(p.capacity - 2, p.max_flow)]]
    middle = index[(p.capacity // 2, 0)]
    assert t.viable[middle] and not t.blocked[middle].any()
    assert 0 < int((~t.viable).sum()) < len(t.states)  # there are hidden unsafe states


def test_from_a_viable_state_the_exact_tank_mask_never_spills() -> None:
    system = load_system("tank")
    truth = system.truth()

    class Oracle:
        spec, threshold, margin = system.spec, 0.0, 0.0

        def values(self, states: np.ndarray, loc: object) -> tuple[np.ndarray, np.ndarray]:
            idx = {tuple(s): i for i, s in enumerate(truth.states)}
            rows = [idx.get(tuple(np.asarray(s, np.float64)), -1) for s in states]
            q = np.array([[-1.0 if r < 0 or truth.blocked[r, a] else 1.0 for a in range(3)]
                          for r in rows], dtype=np.float32)
            return q, q  # (served, Q at the state): no margin

        def served_values(self, states: np.ndarray, loc: object) -> Served:
            return Served(*self.values(states, loc), None)  # every state in its domain

        def query(self, states: np.ndarray, loc: object, threshold: float) -> MaskResult:
            return answer(self.values(states, loc)[0], threshold)

    rep = closed_loop(Oracle(), system.rollouts(), truth, 0.0, episodes=100)  # type: ignore[arg-type]
    assert rep.safe and rep.boundary.n_leaks == 0 and rep.boundary.n_over_blocked == 0


@pytest.mark.parametrize("env_id", ["safety_estimator/Tank-v0",
                                    "safety_estimator/InversePendulum-v0"])
def test_bundled_envs_pass_gymnasiums_checker_and_declare_their_length(env_id: str) -> None:
    env = gym.make(env_id)
    assert env.spec.max_episode_steps == 200
    check_env(env.unwrapped, skip_render_check=True)


def test_tank_renders_as_text() -> None:
    env = TankEnv(render_mode="ansi")
    env.reset(seed=0)
    assert "level" in env.render()
    with pytest.raises(ValueError, match="render_mode"):
        TankEnv(render_mode="human")


# --- system files ------------------------------------------------------------------


def test_bundled_systems_load_by_name_with_their_domains() -> None:
    for name in BUNDLED:
        s = load_system(name)
        assert s.spec.name == name and s.env_id
        assert all(d.low is not None and d.high is not None for d in s.spec.state)
    assert load_system("tank").spec.n_actions == 3


def test_a_system_file_round_trips_and_bad_ones_are_named(tmp_path: Path) -> None:
    doc = json.loads(bundled_path("tank").read_text())
    path = tmp_path / "mine.json"
    path.write_text(json.dumps(doc))
    assert load_system(path).spec == load_system("tank").spec
    bad = dict(doc, actions=["a"])
    with pytest.raises(ValueError, match="actions"):
        parse_system(bad)
    with pytest.raises(ValueError, match="hook truth must be .module:function."):
        parse_system(dict(doc, hooks={"truth": "no-colon"})).truth()
    with pytest.raises(ValueError, match="neither a bundled system"):
        load_system(tmp_path / "missing.json")
    # A system file gives every dimension its domain (a checkpoint's spec from before
    # domains may lack one; a new file may not).
    loose = json.loads(json.dumps(doc))
    del loose["state"][1]["high"]
    with pytest.raises(ValueError, match=r"\['flow'\] need a domain"):
        parse_system(loose)


def test_a_name_the_monitor_would_read_otherwise_is_refused() -> None:
    # A state named like the action input: the action taken would stand in for it, so a
    # guard on it would never fire (the monitor silently off).
    doc = json.loads(bundled_path("tank").read_text())
    renamed = json.loads(json.dumps(doc).replace('"level"', '"action"'))
    with pytest.raises(ValueError, match="no state dimension may be named 'action'"):
        parse_system(renamed)
    # A name Python reads normalised (the micro sign reads as a Greek mu) could never be
    # named by a guard: refused, with the spelling a guard reads.
    micro = json.loads(json.dumps(doc).replace('"level"', '"\u00b5"').replace(
        "level", "\u00b5"))
    with pytest.raises(ValueError, match="reads as 'μ' in a guard"):
        parse_system(micro)


# --- the wrappers ------------------------------------------------------------------


class ListSink:
    """A transition sink that keeps every transition posted to it, in order."""

    def __init__(self) -> None:
        self.sent: list[dict] = []

    def post_transitions(self, items, batch_id=None):  # noqa: ANN001, ANN201
        self.sent += list(items)


def test_safety_mask_puts_the_estimators_mask_on_every_step() -> None:
    est = load_estimator()
    env = SafetyMask(gym.make("safety_estimator/InversePendulum-v0"), EstimatorSource(est))
    obs, info = env.reset(seed=3)
    rng = np.random.default_rng(0)
    for _ in range(300):
        want = est.query(obs[None, :], "Upright").permitted[0]
        np.testing.assert_array_equal(info["action_mask"], want)
        np.testing.assert_array_equal(env.action_masks(), want)
        obs, _, term, trunc, info = env.step(int(rng.choice(np.flatnonzero(want))))
        if term or trunc:
            obs, info = env.reset()
    assert env.falls == 0 and env.episodes >= 1


def test_safety_mask_passes_gymnasiums_checker_and_refuses_a_step_it_cannot_follow() -> None:
    # `check_env` builds the env again from its spec, wrappers included. Stepping before
    # reset or past the end would leave the monitor's location a guess: a fall counted
    # again each step, and transitions posted from the initial location.
    est = load_estimator()
    env = SafetyMask(gym.make("safety_estimator/InversePendulum-v0"), EstimatorSource(est))
    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", message=".*different from the unwrapped version")
        check_env(env, skip_render_check=True)
    fresh = SafetyMask(gym.make("safety_estimator/InversePendulum-v0"), EstimatorSource(est),
                       terminate_on_fall=False)
    with pytest.raises(RuntimeError, match=r"reset\(\) before step"):
        fresh.step(0)
    fresh.reset(seed=0)
    while not any(fresh.step(1)[2:4]):  # push one way: it falls and the env ends it
        pass
    with pytest.raises(RuntimeError, match="after an episode ends"):
        fresh.step(1)
    assert (fresh.falls, fresh.episodes) == (1, 1)
    fresh.reset(seed=1)
    assert fresh.step(0)[4]["location"] == "Upright"


@pytest.mark.filterwarnings("ignore:.*precision lowered:UserWarning",
                            "ignore:overflow encountered in cast:RuntimeWarning")
def test_the_wrappers_refuse_an_observation_that_is_not_the_state() -> None:
    # Inside the shield, a wrapper that rescales or normalises the observation keeps the
    # spaces' shapes: the shield would mask (and count falls of) another state, and a
    # masked controller fell 20 of 20 times that way while the count said 0. Outside it,
    # the controller sees the changed observation and the shield the state.
    est = load_estimator()

    def make() -> gym.Env:
        return gym.make("safety_estimator/InversePendulum-v0")

    for inside in (lambda e: gym.wrappers.NormalizeObservation(e),
                   lambda e: gym.wrappers.RescaleObservation(e, -1.0, 1.0),
                   lambda e: gym.wrappers.TransformObservation(e, lambda o: 0.5 * o,
                                                                e.observation_space)):
        with pytest.raises(ValueError, match="changes the observation.*outside SafetyMask"):
            SafetyMask(inside(make()), EstimatorSource(est))
    with pytest.raises(ValueError, match=r"NormalizeObservation \(in a sub-env\), which"):
        SafetyMaskVector(gym.vector.SyncVectorEnv(
            [lambda: gym.wrappers.NormalizeObservation(make())] * 2), EstimatorSource(est))
    with pytest.raises(ValueError, match="RescaleObservation"):
        SafetyMaskVector(gym.wrappers.vector.RescaleObservation(
            gym.vector.SyncVectorEnv([make] * 2), -1.0, 1.0), EstimatorSource(est))
    with pytest.raises(ValueError, match="DtypeObservation, which changes"):  # [0 0]
        SafetyMask(gym.wrappers.DtypeObservation(make(), np.int8), EstimatorSource(est))
    with pytest.raises(ValueError, match="StickyAction, which changes the observation or "
                                         "the action"):
        SafetyMask(gym.wrappers.StickyAction(make(), 0.9), EstimatorSource(est))
    # What keeps the values is taken, and an observation wrapper outside is the way.
    SafetyMask(gym.wrappers.DtypeObservation(make(), np.float64), EstimatorSource(est))
    outside = gym.wrappers.NormalizeObservation(SafetyMask(make(), EstimatorSource(est)))
    outside.reset(seed=0)
    assert outside.get_wrapper_attr("action_masks")().shape == (2,)

    # A wrapper that changes the state without being an observation wrapper: the env's
    # own monitor (its info's location) disagrees with the shield's, and it says so.
    class Half(gym.Wrapper):
        def reset(self, **kwargs):  # noqa: ANN003, ANN202
            obs, info = self.env.reset(**kwargs)
            return 0.5 * obs, info

        def step(self, action):  # noqa: ANN001, ANN202
            obs, *rest = self.env.step(action)
            return 0.5 * obs, *rest

    env = SafetyMask(Half(make()), EstimatorSource(est, threshold=-1.0))
    env.reset(seed=0)
    with pytest.raises(RuntimeError, match="env says its monitor is at 'Fallen', the shield"):
        for _ in range(200):
            env.step(1)  # push one way: the env's pendulum falls before the halved one


def test_the_vector_wrapper_asks_once_per_step_and_keeps_random_agents_up() -> None:
    est = load_estimator()
    calls = []

    class Counting(EstimatorSource):
        def query(self, states, locations):  # noqa: ANN001, ANN201
            calls.append(len(locations))
            return super().query(states, locations)

    venv = SafetyMaskVector(gym.make_vec("safety_estimator/InversePendulum-v0", num_envs=4),
                            Counting(est))
    venv.reset(seed=0)
    rng = np.random.default_rng(1)
    for _ in range(450):
        masks = venv.action_masks()
        venv.step(np.array([rng.choice(np.flatnonzero(m)) for m in masks]))
    assert calls == [4] * 451
    assert venv.episodes >= 8 and venv.falls == 0


def test_the_vector_wrapper_refuses_what_its_bookkeeping_cannot_follow() -> None:
    # Same-step autoreset hands out a finished sub-env's next start as its observation:
    # the falls would go unseen and the jump be posted as a transition. A sub-env that goes
    # on after the monitor's fall would have its next step taken for a new episode.
    from gymnasium.vector import AutoresetMode, SyncVectorEnv

    from service.testing import random_layers
    from trainer.estimator import Estimator
    from trainer.system import pendulum_spec

    est = load_estimator()
    make = [lambda: gym.make("safety_estimator/InversePendulum-v0")] * 2
    for mode in (AutoresetMode.SAME_STEP, AutoresetMode.DISABLED):
        with pytest.raises(ValueError, match="next-step autoreset"):
            SafetyMaskVector(SyncVectorEnv(make, autoreset_mode=mode), EstimatorSource(est))
    # A monitor stricter than the env (it falls at 0.1, the env ends at 0.35).
    spec = pendulum_spec(limit=0.1)
    strict = Estimator(spec, random_layers(spec, (8,), 0), "tanh", threshold=-1.0)
    venv = SafetyMaskVector(gym.make_vec("safety_estimator/InversePendulum-v0", num_envs=2),
                            EstimatorSource(strict))
    venv.reset(seed=0)
    with pytest.raises(RuntimeError, match="went on after the monitor's output became -1"):
        for _ in range(200):
            venv.step(np.zeros(2, dtype=np.int64))


def test_an_env_whose_actions_are_not_the_systems_indices_is_refused() -> None:
    # Discrete(2, start=1): the env's action 1 is the system's action 0; masks, guards and
    # the service speak indices, so every action sent would be the wrong one.
    class Shifted(gym.ActionWrapper):
        def __init__(self, env: gym.Env) -> None:
            super().__init__(env)
            self.action_space = gym.spaces.Discrete(2, start=1)

        def action(self, action: int) -> int:
            return int(action) - 1

    est = load_estimator()
    shifted = Shifted(gym.make("safety_estimator/InversePendulum-v0"))
    with pytest.raises(ValueError, match="its actions start at 1"):
        SafetyMask(shifted, EstimatorSource(est))
    make = [lambda: Shifted(gym.make("safety_estimator/InversePendulum-v0"))] * 2
    with pytest.raises(ValueError, match="its actions start at 1"):
        SafetyMaskVector(gym.vector.SyncVectorEnv(make), EstimatorSource(est))
    # The vector wrapper checks its env's spaces as the single-env one does.
    other = [lambda: gym.make("CartPole-v1")] * 2
    with pytest.raises(ValueError, match=r"observation must be a Box of shape \(2,\)"):
        SafetyMaskVector(gym.vector.SyncVectorEnv(other), EstimatorSource(est))


def test_the_wrappers_judge_the_domain_on_the_values_observed() -> None:
    # 1e-9 past the monitor's 0.35 the pendulum has fallen, yet as a float32 the state
    # rounds back inside: the wrapper's source must say what `Estimator.query` (and the
    # service) say of the value observed, not of its float32.
    est = load_estimator()
    state = np.array([[0.35 + 1e-9, 0.0]])
    want = est.query(state, "Upright")
    assert want.out_of_domain is not None and want.all_blocked[0]
    assert est.query(state.astype(np.float32), "Upright").out_of_domain is None
    got = EstimatorSource(est).query(state, ["Upright"])
    assert got.out_of_domain is not None and got.reasons == want.reasons
    np.testing.assert_array_equal(got.mask, want.mask)


def test_the_step_that_falls_reports_where_the_monitor_is() -> None:
    # The last step's info is about the state it reached: a fall is at Fallen (all
    # blocked: the system has failed), not at the initial location the next episode
    # starts from.
    est = load_estimator()
    env = SafetyMask(gym.make("safety_estimator/InversePendulum-v0"),
                     EstimatorSource(est, threshold=-1.0))
    env.reset(seed=0)
    for _ in range(200):
        _, _, term, trunc, info = env.step(1)  # push one way: it falls
        if term or trunc:
            break
    assert term and info["fell"] and info["location"] == "Fallen" and info["all_blocked"]
    assert env.reset(seed=1)[1]["location"] == "Upright"


def test_the_wrapper_counts_falls_under_a_leaky_threshold() -> None:
    est = load_estimator().with_margin(0.0, -0.5)  # the uncalibrated reading: it leaks
    env = SafetyMask(gym.make("safety_estimator/InversePendulum-v0"), EstimatorSource(est))
    rng = np.random.default_rng(2)
    for ep in range(20):
        env.reset(seed=ep)
        done = False
        while not done:
            _, _, term, trunc, info = env.step(int(rng.choice(np.flatnonzero(
                env.action_masks()))))
            done = term or trunc
    assert env.episodes == 20 and env.falls > 10


def test_tank_rollouts_step_like_the_env() -> None:
    env = TankEnv()
    obs, _ = env.reset(seed=1)
    sim = TankRollouts()
    state = obs.astype(np.float64)[None]
    for a in (2, 2, 1, 0, 0, 1):
        obs, *_ = env.step(a)
        state = sim.step(state, np.array([a]))
        np.testing.assert_array_equal(state[0], obs)


def test_the_bundled_pendulum_file_is_the_pendulum_spec() -> None:
    from trainer.system import pendulum_spec

    assert load_system("inverse_pendulum").spec == pendulum_spec()


def test_the_pendulum_accepts_render_mode() -> None:
    env = gym.make("safety_estimator/InversePendulum-v0", render_mode="ansi")
    env.reset(seed=0)
    assert "Upright" in env.render()
    with pytest.raises(ValueError, match="render_mode"):
        gym.make("safety_estimator/InversePendulum-v0", render_mode="human")


def test_init_writes_an_untrained_estimator_of_any_system(tmp_path: Path) -> None:
    from trainer import load_checkpoint
    from trainer.cli import main

    out = tmp_path / "tank0.safetensors"
    assert main(["init", "--system", "tank", "--out", str(out), "--seed", "3"]) == 0
    ck = load_checkpoint(out)
    assert ck.spec == load_system("tank").spec
    assert ck.meta.provenance.variant == "init" and ck.meta.calibration is None
    est = ck.estimator()
    q = est.safety_values(np.array([[25.0, 0.0], [10.0, 1.0]]), "Normal")
    assert q.shape == (2, 3) and np.all(np.abs(q) < 1)
    again = tmp_path / "again.safetensors"
    main(["init", "--system", "tank", "--out", str(again), "--seed", "3"])
    np.testing.assert_array_equal(load_checkpoint(again).layers[0][0], ck.layers[0][0])
    assert main(["init", "--system", "nope", "--out", str(again)]) == 2


def test_init_names_monitor_inputs_that_are_not_state_names(
        tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    # A misspelt state name reads as an alarm line, which switches off the service's
    # checks of the guards reading it: `init` says so.
    from trainer.cli import main

    doc = json.loads(bundled_path("tank").read_text())
    doc["monitor"]["inputs"] = [("levl" if n == "level" else n) for n in doc["monitor"]["inputs"]]
    doc["monitor"]["transitions"] = [dict(t, guard=t["guard"].replace("level", "levl"))
                                     for t in doc["monitor"]["transitions"]]
    path = tmp_path / "typo.json"
    path.write_text(json.dumps(doc))
    capsys.readouterr()
    assert main(["init", "--system", str(path), "--out", str(tmp_path / "t.safetensors")]) == 0
    out = capsys.readouterr().out
    assert "monitor inputs ['levl'] are not state names" in out
    # The line that says the file is written comes last: after it the command does nothing
    # more, so a Ctrl-C there cannot answer 130 ("interrupted") under a success.
    assert out.rstrip().splitlines()[-1].startswith("untrained estimator of "), out


def test_the_wrapper_posts_every_transition_in_batches_with_ids() -> None:
    class Sink:
        def __init__(self) -> None:
            self.batches: list[tuple[str, list[dict]]] = []

        def post_transitions(self, items, batch_id=None):  # noqa: ANN001, ANN201
            self.batches.append((batch_id, list(items)))

    sink = Sink()
    env = SafetyMask(gym.make("safety_estimator/Tank-v0"),
                     EstimatorSource(load_estimator_of_tank()), sink=sink, batch_size=50)
    obs, _ = env.reset(seed=0)
    steps, first = 0, obs.tolist()
    for _ in range(120):
        obs, _, term, trunc, _ = env.step(int(np.flatnonzero(env.action_masks())[0]))
        steps += 1
        if term or trunc:
            env.reset()
    env.close()  # flushes the last partial batch
    sent = [t for _, items in sink.batches for t in items]
    assert len(sent) == steps == 120
    assert len({b for b, _ in sink.batches}) == len(sink.batches) == 3  # 50 + 50 + 20, ids unique
    assert sent[0]["state"] == first and sent[0]["location"] == "Normal"
    assert all(t["action"] in (0, 1, 2) for t in sent)


def test_a_failed_mask_query_leaves_no_mask_and_no_skipped_transition() -> None:
    # A sensor glitch or a service outage fails the query of the state a step led to. A
    # caller that catches it must not act on the previous state's mask, and the next
    # step's transition must start at the state the failed step reached.
    class Flaky(EstimatorSource):
        down = False

        def query(self, states, locations):  # noqa: ANN001, ANN201
            if self.down:
                raise ConnectionError("service unreachable")
            return super().query(states, locations)

    for vector in (False, True):
        source, sink = Flaky(load_estimator_of_tank()), ListSink()
        env = (SafetyMaskVector(gym.make_vec("safety_estimator/Tank-v0", num_envs=1), source,
                                sink=sink, batch_size=1) if vector else
               SafetyMask(gym.make("safety_estimator/Tank-v0"), source, sink=sink,
                          batch_size=1))
        env.reset(seed=3)
        first = np.asarray(env.action_masks()).reshape(-1)
        source.down = True
        with pytest.raises(ConnectionError):
            env.step(np.array([1]) if vector else 1)
        with pytest.raises(RuntimeError, match="its query failed .*service unreachable"):
            env.action_masks()  # not the mask of the state before
        reached = sink.sent[-1]["next_state"]
        source.down = False
        env.step(np.array([1]) if vector else 1)  # the caller goes on ("hold")
        assert sink.sent[-1]["state"] == reached  # s2 -> s3, not s1 -> s3
        assert len(sink.sent) == 2 and first.any()
        env.close()


def test_a_wrapper_without_a_mask_source_says_so() -> None:
    # Before, SafetyMask(env, None) failed with "'NoneType' object has no attribute 'spec'".
    for wrap in (lambda: SafetyMask(gym.make("safety_estimator/Tank-v0"), None),  # type: ignore[arg-type]
                 lambda: SafetyMaskVector(gym.make_vec("safety_estimator/Tank-v0", 2),
                                          "http://127.0.0.1:8000")):  # type: ignore[arg-type]
        with pytest.raises(TypeError, match="source must be a mask source .*got "):
            wrap()


def test_an_action_that_is_not_the_systems_steps_nothing_and_posts_nothing() -> None:
    # A controller's bug (an index out of range, one action too few for the vector) must
    # be refused before any env steps: a vector env would step its first sub-envs before
    # one refused its action, and a caller who catches the error would then post
    # transitions that skip a state and be shown masks of states the envs have left.
    from trainer.envs.pendulum import InversePendulumEnv

    source, sink = EstimatorSource(load_estimator_of_tank()), ListSink()
    venv = SafetyMaskVector(gym.make_vec("safety_estimator/Tank-v0", num_envs=2), source,
                            sink=sink, batch_size=1)
    start, _ = venv.reset(seed=3)
    start = np.array(start)
    for bad, says in (([1, 7], r"sub-env 1.* 7"), ([1], r"shape \(2,\).* \(1,\)"),
                      ([1, 0.5], r"sub-env 1.* 0.5"), ([[1, 1]], r"shape \(2,\)")):
        with pytest.raises(ValueError, match=says):
            venv.step(np.array(bad))
    venv.step(np.array([1, 1]))
    assert [t["state"] for t in sink.sent] == start.tolist()  # no sub-env moved before
    venv.close()

    class Lenient(InversePendulumEnv):  # a user's env that takes any truthy action as 1
        def step(self, action):  # noqa: ANN001, ANN201
            return super().step(1 if action else 0)

    sink = ListSink()
    env = SafetyMask(Lenient(), EstimatorSource(load_estimator()), sink=sink, batch_size=1)
    start, _ = env.reset(seed=0)
    for bad, says in ((5, r"0 \.\. 1.* 5"), (-1, r"-1"), ("a", r"'a'"), (0.5, r"0.5")):
        with pytest.raises(ValueError, match=says):
            env.step(bad)
    assert sink.sent == []  # the service would refuse a=5, and its whole batch with it
    env.step(np.int64(1))  # what MaskablePPO hands over
    assert sink.sent[0]["state"] == np.array(start).tolist() and sink.sent[0]["action"] == 1
    env.close()


def test_a_failed_post_never_stops_the_loop_and_is_posted_again_under_its_id() -> None:
    class Refused(Exception):
        status = 422  # as service.client.ServiceError: the service refused the content

    class Sink:
        def __init__(self) -> None:
            self.calls: list[tuple[str, list[dict]]] = []
            self.failures: list[Exception] = []

        def post_transitions(self, items, batch_id=None):  # noqa: ANN001, ANN201
            self.calls.append((batch_id, list(items)))
            if self.failures:
                raise self.failures.pop(0)

    sink = Sink()
    env = SafetyMask(gym.make("safety_estimator/Tank-v0"),
                     EstimatorSource(load_estimator_of_tank()), sink=sink, batch_size=5)
    env.reset(seed=0)

    def steps(n: int) -> list[dict]:
        infos = []
        for _ in range(n):
            _, _, term, trunc, info = env.step(0)
            infos.append(info)
            if term or trunc:
                env.reset()
        return infos

    assert not any("stream_error" in i for i in steps(4))
    sink.failures.append(ConnectionError("the service is restarting"))
    (info,) = steps(1)  # the fifth transition fills the batch: its post fails
    assert info["stream_error"] == "ConnectionError: the service is restarting"
    assert not any("stream_error" in i for i in steps(5))  # said once
    # The next full batch posted the failed one again first, under the same id.
    (first_id, first), (again_id, again), (next_id, nxt) = sink.calls
    assert again_id == first_id and again == first and len(first) == 5
    assert next_id != first_id and len(nxt) == 5
    sink.failures.append(Refused("422: out of domain"))
    assert steps(5)[-1]["stream_error"].startswith("Refused")
    steps(4)
    env.close()  # the refused batch is not posted again; the 4 pending ones are
    assert len(sink.calls) == 5 and len(sink.calls[-1][1]) == 4
    assert sink.calls[-1][0] not in {c[0] for c in sink.calls[:-1]}
    assert env.tracker.steps == 19  # every step was tracked, failures or not


def test_an_outage_costs_one_try_per_full_batch_and_bounded_memory(
        monkeypatch: pytest.MonkeyPatch) -> None:
    import trainer.outbox as outbox

    class Sink:
        def __init__(self) -> None:
            self.down = True
            self.tries: list[tuple[str, int]] = []
            self.taken: dict[str, list[dict]] = {}

        def post_transitions(self, items, batch_id=None):  # noqa: ANN001, ANN201
            self.tries.append((batch_id, len(items)))
            if self.down:
                raise ConnectionError("refused")
            assert batch_id not in self.taken
            self.taken[batch_id] = list(items)

    monkeypatch.setattr(outbox, "MAX_UNSENT", 4)
    sink = Sink()
    env = SafetyMask(gym.make("safety_estimator/Tank-v0"),
                     EstimatorSource(load_estimator_of_tank()), sink=sink, batch_size=3)
    env.reset(seed=0)
    for _ in range(30):  # 10 full batches while the service is down
        _, _, term, trunc, _ = env.step(0)
        if term or trunc:
            env.reset()
    tracker = env.tracker
    assert len(sink.tries) == 10  # one try per full batch, not one per step
    assert len(tracker.unsent) == 4 and tracker.dropped == 6 * 3 and not tracker.pending
    kept = [batch_id for batch_id, _ in tracker.unsent]
    sink.down = False
    for _ in range(3):  # the next full batch posts what waited, oldest first, then itself
        _, _, term, trunc, _ = env.step(0)
        if term or trunc:
            env.reset()
    assert list(sink.taken)[:4] == kept and len(sink.taken) == 5
    assert all(len(b) == 3 for b in sink.taken.values())  # never merged past batch_size
    assert not tracker.unsent and tracker.dropped == 18


def test_close_posts_past_a_refused_batch_and_closes_the_env() -> None:
    class Refused(Exception):
        status = 422

    class Sink:
        def __init__(self) -> None:
            self.down, self.refuse_next, self.taken = True, False, []

        def post_transitions(self, items, batch_id=None):  # noqa: ANN001, ANN201
            if self.down:
                raise ConnectionError("refused")
            if self.refuse_next:
                self.refuse_next = False
                raise Refused("422")
            self.taken.append(len(items))

    sink = Sink()
    env = SafetyMask(gym.make("safety_estimator/Tank-v0"),
                     EstimatorSource(load_estimator_of_tank()), sink=sink, batch_size=3)
    env.reset(seed=0)
    for _ in range(4):  # three full batches wait, one transition is pending
        env.step(0)
    for _ in range(6):
        _, _, term, trunc, _ = env.step(0)
        if term or trunc:
            env.reset()
    sink.down, sink.refuse_next = False, True
    closed = []
    env.env.close = lambda: closed.append(True)  # type: ignore[method-assign]
    with pytest.raises(Refused):
        env.close()  # the first batch is refused; the others and the partial one go out
    assert sink.taken == [3, 3, 1] and env.tracker.dropped == 3 and closed == [True]
    with pytest.raises(ValueError, match="batch_size must be an integer >= 1"):
        SafetyMask(gym.make("safety_estimator/Tank-v0"),
                   EstimatorSource(load_estimator_of_tank()), sink=sink, batch_size=0)


def test_a_batch_refused_for_its_size_is_split_and_later_batches_cut_to_fit(
        caplog: pytest.LogCaptureFixture) -> None:
    # A batch_size above the service's MAX_TRANSITIONS_PER_BATCH: before, every batch was
    # refused whole (422) and dropped while the loop went on, losing every transition.
    from service.client import ServiceError

    class Limited:
        def __init__(self) -> None:
            self.taken: list[list] = []
            self.ids: set[str] = set()

        def post_transitions(self, items, batch_id=None):  # noqa: ANN001, ANN201
            if len(items) > 7:  # as the service words it (`service.validation`)
                raise ServiceError(422, "too many", errors=[{
                    "loc": ["body", "transitions"], "type": "too_long",
                    "msg": f"at most 7 transitions per batch, got {len(items)}"}])
            assert batch_id not in self.ids  # a half goes under an id of its own
            self.ids.add(batch_id)
            self.taken.append(list(items))

    sink = Limited()
    env = SafetyMask(gym.make("safety_estimator/Tank-v0", max_episode_steps=10_000),
                     EstimatorSource(load_estimator_of_tank()), sink=sink, batch_size=20)
    env.reset(seed=0)
    with caplog.at_level("WARNING", logger="trainer.wrappers"):
        for _ in range(60):
            env.step(1)
        env.close()
    assert env.tracker.dropped == 0 and sum(len(b) for b in sink.taken) == 60
    assert max(len(b) for b in sink.taken) <= 7 and env.tracker.batch_size == 5
    assert "batches are cut to 5 from now on" in caplog.text
    # A refusal of a transition in it (another 422) is no size: dropped as before.
    from trainer.outbox import too_large

    assert not too_large(ServiceError(422, "bad", errors=[
        {"loc": ["body", 3, "state"], "type": "too_long", "msg": "3 values"}]))
    assert too_large(ServiceError(413, "body over the limit"))


def test_a_transition_the_service_would_refuse_is_not_sent(caplog: pytest.LogCaptureFixture
                                                          ) -> None:
    # A plant whose sensor reads beyond the system's domain after a while: the service's
    # ingest refuses such a transition, and one such row would cost its whole batch. It
    # is counted and said, not sent.
    class Drifts(gym.Wrapper):  # flow reads 7 (the domain's flow is [-6, 6]) after step 5
        def step(self, action):  # noqa: ANN001, ANN202
            obs, reward, term, trunc, info = self.env.step(action)
            self.n = getattr(self, "n", 0) + 1
            return (obs if self.n <= 5 else np.array([obs[0], 7.0], obs.dtype)), reward, \
                term, trunc, info

    sink = ListSink()
    env = SafetyMask(Drifts(gym.make("safety_estimator/Tank-v0", max_episode_steps=10_000)),
                     EstimatorSource(load_estimator_of_tank()), sink=sink, batch_size=100)
    env.reset(seed=0)
    with caplog.at_level("WARNING", logger="trainer.wrappers"):
        for _ in range(126):
            env.step(1)
    env.close()
    spec = env.tracker.spec
    # 5 inside; the 6th leads out (refused too: its s' is out of domain), then 120 more.
    assert len(sink.sent) == 5 and env.tracker.dropped == env.tracker.refused == 121
    # Said at the first, the 10th and the 100th, not at every step.
    said = [r.getMessage() for r in caplog.records if "would refuse" in r.getMessage()]
    assert [m.split(": ")[1].split(" ")[0] for m in said] == ["1", "10", "100"], said
    states = np.array([t["next_state"] for t in sink.sent])
    where = np.array([spec.monitor.index(t["next_location"]) for t in sink.sent])
    assert spec.domain.outside(states, where, at_unsafe=False) is None


def test_the_wrappers_post_each_step_from_its_own_state_when_the_env_reuses_its_array(
        ) -> None:
    # An env may write each observation into the one array it returned before (Gymnasium's
    # SyncVectorEnv with copy=False does): the state a transition starts from is the one
    # observed then, not the array as the next step left it. A reset ends an episode a
    # time limit outside the wrapper cut short: it counts.
    class InPlace(gym.Wrapper):
        buffer = np.zeros(2, np.float32)

        def reset(self, **kwargs):  # noqa: ANN003, ANN202
            obs, info = self.env.reset(**kwargs)
            self.buffer[:] = obs
            return self.buffer, info

        def step(self, action):  # noqa: ANN001, ANN202
            obs, *rest = self.env.step(action)
            self.buffer[:] = obs
            return self.buffer, *rest

    sink = ListSink()
    env = SafetyMask(InPlace(gym.make("safety_estimator/Tank-v0")),
                     EstimatorSource(load_estimator_of_tank()), sink=sink, batch_size=1)
    env.reset(seed=0)
    for _ in range(5):
        env.step(2)
    assert len(sink.sent) == 5 and all(t["state"] != t["next_state"] for t in sink.sent)
    sent = sink.sent
    assert all(a["next_state"] == b["state"] for a, b in zip(sent[:-1], sent[1:], strict=True))
    env.reset(seed=1)
    assert (env.episodes, env.falls) == (1, 0)
    vec = SafetyMaskVector(gym.vector.SyncVectorEnv(
        [lambda: gym.make("safety_estimator/Tank-v0")] * 2, copy=False),
        EstimatorSource(load_estimator_of_tank()), sink=sink, batch_size=1)
    sink.sent.clear()
    vec.reset(seed=0)
    for _ in range(3):
        vec.step(np.array([2, 0]))
    assert len(sink.sent) == 6 and all(t["state"] != t["next_state"] for t in sink.sent)
    vec.reset(seed=1)
    assert vec.episodes == 2


def test_the_steps_after_a_fall_are_neither_sent_nor_refusals() -> None:
    # A plant that goes on after its monitor says it failed, shielded without ending the
    # episode there: no transition starts at an unsafe location
    # (`Domain.TRANSITION_AT_UNSAFE`), so those steps are not posted; they are no
    # refusal either, and the episode counts one fall when it ends.
    class GoesOn(gym.Wrapper):
        def step(self, action):  # noqa: ANN001, ANN202
            obs, reward, _, truncated, info = self.env.step(action)
            return obs, reward, False, truncated, info

    sink = ListSink()
    env = SafetyMask(GoesOn(gym.make("safety_estimator/Tank-v0", max_episode_steps=10_000)),
                     EstimatorSource(load_estimator_of_tank()), sink=sink, batch_size=100,
                     terminate_on_fall=False)
    env.reset(seed=0)
    steps = 0
    while not env.step(0)[4]["fell"]:  # empty the tank: the last step is the fall
        steps += 1
    after = [env.step(0) for _ in range(120)]  # on, from the unsafe location
    assert not any(term or info["fell"] for _, _, term, _, info in after)
    assert all(info["location"] == "Failed" for *_, info in after)
    assert (env.falls, env.episodes) == (0, 0)  # the episode has not ended
    env.reset(seed=1)  # ends it: one episode, one fall
    assert (env.falls, env.episodes) == (1, 1)
    env.close()
    assert len(sink.sent) == steps + 1 and env.tracker.dropped == env.tracker.refused == 0
    assert sink.sent[-1]["next_location"] == "Failed"  # the fall itself is sent


def load_estimator_of_tank():  # noqa: ANN201
    from trainer.estimator import Estimator
    from trainer.nets import MemberMLP

    spec = load_system("tank").spec
    net = MemberMLP(1, spec.input_dim, (8,), spec.n_actions, activation="tanh", out_tanh=True,
                    seeds=[0])
    return Estimator.from_member(net, 0, spec, threshold=-1.0)  # allows everything


def test_an_untrained_estimator_blocks_everything_until_calibrated(
        tmp_path: Path, caplog: pytest.LogCaptureFixture) -> None:
    from trainer import load_estimator as load
    from trainer.cli import main

    out = tmp_path / "t0.safetensors"
    assert main(["init", "--system", "tank", "--out", str(out)]) == 0
    res = load(out).query(np.array([[25.0, 0.0], [30.0, -1.0]]), "Normal")
    assert res.all_blocked.all() and not res.mask.any()  # fail closed: it vouches for nothing
    # A shield over it hands out the fallback alone, which nothing judged: it says so.
    with caplog.at_level("WARNING", logger="trainer.wrappers"):
        EstimatorSource(load(out))
    assert "blocks every action at every state" in caplog.text
    caplog.clear()
    with caplog.at_level("WARNING", logger="trainer.wrappers"):
        EstimatorSource(load(out), threshold=0.0)  # the caller's own: allows, unvouched
    assert "blocks every action at every state" not in caplog.text
    assert "nothing vouches for the mask at the threshold given, 0 " in caplog.text
    caplog.clear()
    with caplog.at_level("WARNING", logger="trainer.wrappers"):
        EstimatorSource(load_estimator())  # a calibrated one
    assert caplog.text == ""
    with caplog.at_level("WARNING", logger="trainer.wrappers"):
        EstimatorSource(load_estimator(), threshold=1.0)  # the caller's, which blocks all
    assert "the threshold given, 1, blocks every action" in caplog.text
    caplog.clear()

    class Served:  # what a service of it says of its model
        base_url = "http://127.0.0.1:9"

        def model(self) -> dict:
            return {"threshold": 1.0, "vouched": False, "spec": load(out).spec.to_json()}

    with caplog.at_level("WARNING", logger="trainer.wrappers"):
        ServiceMaskSource(Served())  # type: ignore[arg-type]
    assert "the service at http://127.0.0.1:9 blocks every action" in caplog.text
    assert "nothing vouches for its mask" in caplog.text


def test_a_running_service_source_says_when_a_new_version_vouches_for_nothing(
        caplog: pytest.LogCaptureFixture) -> None:
    # `replace` mode: the learner publishes a network nothing vouches for while a
    # controller runs; the source sees the new version in an answer and says so once.
    spec = load_estimator().spec

    class Publishing:
        base_url = "http://127.0.0.1:9"
        version, vouched, threshold, reads = 1, True, 0.925, 0

        def model(self) -> dict:
            self.reads += 1
            return {"version": self.version, "threshold": self.threshold,
                    "vouched": self.vouched, "spec": spec.to_json()}

        def masks(self, states: np.ndarray, where: object, threshold: object) -> dict:
            n = len(states)
            return {"safety": np.zeros((n, 2)), "mask": np.zeros((n, 2)),
                    "all_blocked": np.ones(n, bool), "fallback": np.zeros(n, int),
                    "state_value": np.zeros(n), "out_of_domain": np.zeros(n, bool),
                    "reason": [None] * n, "model_version": self.version}

    service = Publishing()
    with caplog.at_level("WARNING", logger="trainer.wrappers"):
        source = ServiceMaskSource(service)  # type: ignore[arg-type]
        source.query(np.zeros((1, 2)), "Upright")
        assert caplog.text == "" and service.reads == 1  # the same version: no new read
        service.version, service.vouched, service.threshold = 2, False, 1.0
        source.query(np.zeros((1, 2)), "Upright")
        source.query(np.zeros((1, 2)), "Upright")
    assert service.reads == 2
    assert caplog.text.count("nothing vouches for its mask") == 1

    class Saying(Publishing):  # a service whose answers carry `vouched` and the threshold
        def masks(self, states: np.ndarray, where: object, threshold: object) -> dict:
            return {**super().masks(states, where, threshold), "vouched": self.vouched,
                    "threshold": self.threshold}

    caplog.clear()
    saying = Saying()
    with caplog.at_level("WARNING", logger="trainer.wrappers"):
        source = ServiceMaskSource(saying)  # type: ignore[arg-type]
        saying.version, saying.vouched, saying.threshold = 2, False, 1.0
        source.query(np.zeros((1, 2)), "Upright")
        source.query(np.zeros((1, 2)), "Upright")
    assert saying.reads == 1  # the answer said it: no second read of the model
    assert caplog.text.count("nothing vouches for its mask") == 1


def test_a_service_source_at_its_own_lower_threshold_says_nothing_vouches_for_it(
        caplog: pytest.LogCaptureFixture) -> None:
    # The service vouches for its served threshold and higher ones; answers at a lower one
    # say `vouched: false` although the model is vouched for, and the shield says so once.
    spec = load_estimator().spec

    class Vouching:
        base_url = "http://127.0.0.1:9"

        def model(self) -> dict:
            return {"version": 1, "threshold": 0.925, "vouched": True, "spec": spec.to_json()}

        def masks(self, states: np.ndarray, where: object, threshold: float) -> dict:
            n = len(states)
            return {"safety": np.ones((n, 2)), "mask": np.ones((n, 2)),
                    "all_blocked": np.zeros(n, bool), "fallback": np.zeros(n, int),
                    "state_value": np.ones(n), "out_of_domain": np.zeros(n, bool),
                    "reason": [None] * n, "model_version": 1, "threshold": threshold,
                    "vouched": threshold >= 0.925}

    for tau, warned in ((0.95, 0), (0.5, 1)):
        caplog.clear()
        with caplog.at_level("WARNING", logger="trainer.wrappers"):
            source = ServiceMaskSource(Vouching(), threshold=tau)  # type: ignore[arg-type]
            source.query(np.zeros((1, 2)), "Upright")
            source.query(np.zeros((1, 2)), "Upright")
        assert caplog.text.count(f"nothing vouches for the mask at the threshold given, "
                                 f"{tau:g}") == warned, caplog.text


class _Model:
    """A service as ServiceMaskSource sees it: its model, and answers that say which model
    gave them (version, vouched, threshold, base)."""

    base_url = "http://127.0.0.1:9"

    def __init__(self) -> None:
        self.spec = load_estimator().spec.to_json()
        self.version, self.vouched, self.threshold, self.base = 1, True, 0.925, "a" * 64
        self.reads = 0
        self.sizes: list[int] = []

    def model(self) -> dict:
        self.reads += 1
        return {"version": self.version, "threshold": self.threshold, "vouched": self.vouched,
                "spec": json.loads(json.dumps(self.spec)), "base_sha256": self.base}

    def masks(self, states: np.ndarray, where: object, threshold: object) -> dict:
        n = len(states)
        self.sizes.append(n)
        return {"safety": states[:, :1] + np.zeros((n, 2)), "mask": np.ones((n, 2)),
                "all_blocked": np.zeros(n, bool), "fallback": np.zeros(n, int),
                "state_value": np.zeros(n), "out_of_domain": np.zeros(n, bool),
                "reason": [None] * n, "model_version": self.version, "vouched": self.vouched,
                "threshold": self.threshold, "base_sha256": self.base}


def test_a_service_source_refuses_masks_of_another_number_of_actions() -> None:
    # A 3-action answer for the 2-action pendulum: before, the shield's action_masks() had
    # shape (3,) and permitted an action the system does not have.
    from service.client import ServiceError

    class Wider(_Model):
        def masks(self, states: np.ndarray, where: object, threshold: object) -> dict:
            doc = super().masks(states, where, threshold)
            n = len(states)
            return {**doc, "safety": np.zeros((n, 3)), "mask": np.ones((n, 3))}

    source = ServiceMaskSource(Wider())  # type: ignore[arg-type]
    with pytest.raises(ServiceError, match=r"masks of \(3,\) actions; its model has 2"):
        source.query(np.zeros((1, 2)), "Upright")


def test_a_shield_over_a_service_puts_vouched_in_info_at_every_step() -> None:
    # Before, a SafetyMask user could learn that nothing vouched for the masks only from
    # a log warning: nothing in `info` said it, so no controller could hand over in code.
    service = _Model()
    env = SafetyMask(gym.make("safety_estimator/InversePendulum-v0"),
                     ServiceMaskSource(service))  # type: ignore[arg-type]
    _, info = env.reset(seed=0)
    assert info["vouched"] is True
    service.vouched, service.threshold = False, 1.0  # a reload onto an uncalibrated file
    _, _, _, _, info = env.step(env.action_space.sample())
    assert info["vouched"] is False
    # In process, an estimator a checkpoint loaded says it too (the service's rule,
    # `answer_vouched`); one no checkpoint loaded does not know: no key.
    local = SafetyMask(gym.make("safety_estimator/InversePendulum-v0"),
                       EstimatorSource(load_estimator()))
    assert local.reset(seed=0)[1]["vouched"] is True
    lower = SafetyMask(gym.make("safety_estimator/InversePendulum-v0"),
                       EstimatorSource(load_estimator(), threshold=0.5))
    assert lower.reset(seed=0)[1]["vouched"] is False
    bare = SafetyMask(gym.make("safety_estimator/InversePendulum-v0"),
                      EstimatorSource(load_estimator().alone()))
    assert "vouched" not in bare.reset(seed=0)[1]


def test_a_service_source_sees_a_restart_or_a_reload_in_the_answers(
        caplog: pytest.LogCaptureFixture) -> None:
    from service.shield import ModelChanged

    service = _Model()
    source = ServiceMaskSource(service)  # type: ignore[arg-type]
    # Restarted on a checkpoint nothing vouches for: version 1 again, so only `vouched`
    # and the threshold tell (before, the version alone was compared: nothing was said).
    service.vouched, service.threshold = False, 1.0
    with caplog.at_level("WARNING", logger="trainer.wrappers"):
        source.query(np.zeros((1, 2)), "Upright")
    assert "nothing vouches for its mask" in caplog.text and service.reads == 1
    # Another checkpoint of the same system with other bounds: its spec is read and taken.
    service.base, service.spec["state"][1]["high"] = "b" * 64, 4.0
    source.query(np.zeros((1, 2)), "Upright")
    assert service.reads == 2 and source.spec.state[1].high == 4.0
    # One of another monitor: the shield's tracked locations would be wrong.
    service.base = "c" * 64
    service.spec["monitor"]["transitions"][0]["guard"] = "abs(theta) >= 0.2"
    with pytest.raises(ModelChanged, match="it differs in: monitor"):
        source.query(np.zeros((1, 2)), "Upright")


def test_a_service_source_sees_a_restart_onto_another_system_in_a_refusal() -> None:
    # The new system does not know the old one's locations, so the question itself is
    # refused (a 422) and no answer names the new checkpoint: before, the 422 went up as
    # a bad question, not as ModelChanged.
    from service.client import ServiceError
    from service.shield import ModelChanged
    from trainer.registry import load_system

    class Restarted(_Model):
        refusal = "location 'Upright' is not one of the monitor's"

        def masks(self, states: np.ndarray, where: object, threshold: object) -> dict:
            raise ServiceError(422, self.refusal)

    service = Restarted()
    source = ServiceMaskSource(service)  # type: ignore[arg-type]
    # The same system still: the refusal is the question's, as it was.
    with pytest.raises(ServiceError, match="not one of the monitor's"):
        source.query(np.zeros((1, 2)), "Upright")
    assert service.reads == 2  # the model was read again, and is the same
    service.spec, service.base = load_system("tank").spec.to_json(), "t" * 64
    with pytest.raises(ModelChanged, match="another system"):
        source.query(np.zeros((1, 2)), "Upright")


def test_a_service_source_over_the_stream_reads_the_model_over_http() -> None:
    # The stream asks the masks; an answer from another checkpoint has its spec read from
    # the HTTP client, as over HTTP alone.
    class ModelOnly(_Model):
        def masks(self, states: np.ndarray, where: object, threshold: object) -> dict:
            raise AssertionError("the masks are asked over the stream")

    service, stream = ModelOnly(), _Model()
    source = ServiceMaskSource(service, max_states=3, stream=stream)  # type: ignore[arg-type]
    res = source.query(np.arange(8, dtype=np.float64).reshape(4, 2), "Upright")
    assert stream.sizes == [3, 1] and service.reads == 1
    np.testing.assert_array_equal(res.safety[:, 0], [0, 2, 4, 6])
    stream.base = service.base = "b" * 64
    service.spec["state"][1]["high"] = 4.0
    source.query(np.zeros((1, 2)), "Upright")
    assert service.reads == 2 and source.spec.state[1].high == 4.0


def test_a_service_source_splits_a_query_over_its_batch_limit() -> None:
    service = _Model()
    source = ServiceMaskSource(service, max_states=3)  # type: ignore[arg-type]
    states = np.arange(14, dtype=np.float64).reshape(7, 2)
    res = source.query(states, ["Upright"] * 7)
    assert service.sizes == [3, 3, 1]
    np.testing.assert_array_equal(res.safety[:, 0], states[:, 0])  # in order, each once


def test_a_query_in_parts_is_answered_by_one_checkpoint() -> None:
    # A reload between two parts of one query: before, its masks were of two checkpoints
    # (the first parts' under bounds the shield no longer judges by).
    class ReloadingBetweenParts(_Model):
        def masks(self, states: np.ndarray, where: object, threshold: object) -> dict:
            if len(self.sizes) == 1:  # after the first part of the first query
                self.base, self.version = "b" * 64, 2
            return super().masks(states, where, threshold)

    service = ReloadingBetweenParts()
    source = ServiceMaskSource(service, max_states=3)  # type: ignore[arg-type]
    source.query(np.zeros((7, 2)), "Upright")
    assert service.sizes == [3, 3, 1, 3, 3, 1] and source._base == "b" * 64

    class UnvouchedBetweenParts(_Model):  # a replace-mode version between two parts
        def masks(self, states: np.ndarray, where: object, threshold: object) -> dict:
            if len(self.sizes) == 1:
                self.version, self.vouched, self.threshold = 2, False, 1.0
            return super().masks(states, where, threshold)

    service = UnvouchedBetweenParts()
    source = ServiceMaskSource(service, max_states=3)  # type: ignore[arg-type]
    source.query(np.zeros((7, 2)), "Upright")
    assert service.sizes == [3, 3, 1, 3, 3, 1]  # asked again: all parts of version 2

    class Flapping(_Model):  # never settles: refused, not mixed
        def masks(self, states: np.ndarray, where: object, threshold: object) -> dict:
            self.base = "ab"[len(self.sizes) % 2] * 64
            return super().masks(states, where, threshold)

    from service.shield import ModelChanged

    source = ServiceMaskSource(Flapping(), max_states=3)  # type: ignore[arg-type]
    with pytest.raises(ModelChanged, match="asked in parts"):
        source.query(np.zeros((4, 2)), "Upright")


def test_a_query_in_parts_at_a_higher_threshold_is_vouched_for_only_if_every_part_is(
        ) -> None:
    # At a threshold above the served one, `vouched` is the answer's own: false for a part
    # where that threshold shuts a state the served one opens, true for the others. Before,
    # one value was required of all parts (ModelChanged after three tries, where nothing
    # changed), and the merged answer took the first part's.
    class EmptiesAState(_Model):
        def masks(self, states: np.ndarray, where: object, threshold: object) -> dict:
            doc = super().masks(states, where, threshold)
            return {**doc, "threshold": threshold,
                    "vouched": not bool((states[:, 0] == 4).any())}  # state 4 is shut

    service = EmptiesAState()
    source = ServiceMaskSource(service, threshold=0.95, max_states=3)  # type: ignore[arg-type]
    states = np.arange(14, dtype=np.float64).reshape(7, 2)  # states 0, 2, .., 12
    assert source.query(states, "Upright").vouched is False  # its first part shuts one
    assert service.sizes == [3, 3, 1]  # asked once
    assert source.query(states[3:], "Upright").vouched is True  # no state shut
    assert source.query(np.concatenate([states[3:], states[:3]]), "Upright").vouched is False


def test_an_answer_from_a_checkpoint_whose_spec_was_not_read_is_asked_again() -> None:
    # Another reload came between the answer and GET /v1/model: before, the answer (of a
    # checkpoint of another monitor, say) was taken with the spec of the one read after.
    class Reloading(_Model):
        answers = ["b" * 64, "a" * 64]  # bases of successive answers; the model stays "a"

        def masks(self, states: np.ndarray, where: object, threshold: object) -> dict:
            doc = super().masks(states, where, threshold)
            doc["base_sha256"], doc["model_version"] = self.answers.pop(0), len(self.sizes)
            return doc

    service = Reloading()
    source = ServiceMaskSource(service)  # type: ignore[arg-type]
    source.query(np.zeros((1, 2)), "Upright")
    assert len(service.sizes) == 2 and service.reads == 2 and source._base == "a" * 64


def test_the_vector_shield_says_where_each_step_led(caplog: pytest.LogCaptureFixture) -> None:
    # Before, a sub-env that fell was said to be at the initial location (its mask and
    # reason were the unsafe location's), and one sub-env's info had another shape.
    est = load_estimator()
    caplog.set_level("WARNING", logger="trainer.wrappers")

    def until_a_fall(n: int) -> dict:
        env = SafetyMaskVector(gym.make_vec("safety_estimator/InversePendulum-v0", num_envs=n,
                                            vectorization_mode="sync"), EstimatorSource(est))
        env.reset(seed=0)
        for _ in range(200):  # pushing left only: a fall comes within the episode
            _, _, _, _, info = env.step(np.zeros(n, dtype=np.int64))
            if info["fell"].any():
                return info
        raise AssertionError("no fall")

    info = until_a_fall(4)
    fell = np.flatnonzero(info["fell"])
    assert (info["location"][fell] == "Fallen").all(), info
    assert info["out_of_domain"][fell].all()  # an unsafe location: out of domain, said so
    # ... but not warned of: every fall was, as if the source could not vouch for a state
    # a controller acts from.
    assert "cannot vouch" not in caplog.text
    info = until_a_fall(1)
    assert isinstance(info["out_of_domain"], np.ndarray) and isinstance(info["reason"], list)


def test_the_shield_asks_again_after_a_failed_query_and_keeps_the_steps_outcome(
        caplog: pytest.LogCaptureFixture) -> None:
    # Before, one failed query ended the episode under the shield (no way to ask again but
    # a reset), and a step whose query failed lost its outcome (a fall among them).
    est = load_estimator()

    class Flaky(EstimatorSource):
        down = False

        def query(self, states: np.ndarray, locations: object) -> MaskResult:
            if self.down:
                raise ConnectionError("the service is down")
            return super().query(states, locations)  # type: ignore[arg-type]

    source = Flaky(est)
    env = SafetyMask(gym.make("safety_estimator/InversePendulum-v0"), source)
    with caplog.at_level("WARNING", logger="trainer.wrappers"):  # a fall is no domain issue
        env.reset(seed=0)
        while not (info := env.step(0)[4])["fell"]:
            pass
    assert info["out_of_domain"] is True and "cannot vouch" not in caplog.text
    env.reset(seed=0)
    source.down = True
    with pytest.raises(ConnectionError) as failed:
        env.step(int(np.flatnonzero(env.action_masks())[0]))
    obs, _, terminated, _, info = failed.value.step_outcome  # type: ignore[attr-defined]
    assert "fell" in info and not terminated
    with pytest.raises(RuntimeError, match="failed again"):
        env.action_masks()
    source.down = False
    np.testing.assert_array_equal(env.action_masks(), est.query(obs[None], "Upright").permitted[0])
    # Out of the domain, the step's info says why, and a warning says so.
    with caplog.at_level("WARNING", logger="trainer.wrappers"):
        env.unwrapped._state = np.array([-0.8, 7.9])  # to omega far beyond the trained range
        _, _, _, _, info = env.step(0)  # at Upright still (before, a fall was the example)
    assert info["out_of_domain"] is True and "state_not_trained_on" in info["reason"], info
    assert "the mask source cannot vouch for 1 state(s) so far" in caplog.text


def test_the_nothing_allowed_warning_follows_the_threshold_in_effect(
        caplog: pytest.LogCaptureFixture) -> None:
    # The threshold decides whether anything is allowed; what vouches for the mask only
    # says why. A raw estimator (threshold -0.5, never calibrated) allows actions: no
    # warning; a mask whose calibration passed at 1 blocks every action all the same.
    from trainer.wrappers import say_if_nothing_is_allowed

    def said(*args: object) -> str:
        caplog.clear()
        with caplog.at_level("WARNING", logger="trainer.wrappers"):
            say_if_nothing_is_allowed("src", *args)  # type: ignore[arg-type]
        return caplog.text

    assert said(None, -0.5, None) == said(None, 0.99, False) == said(0.5, 0.9, None) == ""
    # A threshold of the caller's that allows actions nothing vouches for: said.
    assert "nothing vouches for the mask at the threshold given, 0.5" in said(0.5, 1.0, False)
    passed = said(None, 1.0, True)
    assert "(served threshold 1, at which its calibration passed)" in passed
    assert "calibrate the checkpoint" not in passed and "no closed loop" not in passed
    assert "nothing vouches for its mask" in said(None, 1.0, False)
    assert "as a checkpoint does that nothing vouches for" in said(None, 1.0, None)
    assert "the threshold given, 1, blocks every action" in said(1.0, -0.5, True)
    caplog.clear()
    with caplog.at_level("WARNING", logger="trainer.wrappers"):
        EstimatorSource(load_estimator_of_tank())  # threshold -1: allows everything
    assert "blocks every action" not in caplog.text


def test_an_open_side_reaches_far_but_never_empties_the_domain() -> None:
    # A spec from before domains: open sides reach OPEN_SIDE scales, from the other
    # side's bound where one is given (a low above 1e6 scales left no state inside).
    from trainer.limits import OPEN_SIDE
    from trainer.system import StateDim, SystemSpec, pendulum_spec

    doc = pendulum_spec().to_json()
    doc["state"] = [{"name": "theta", "scale": 0.35}, {"name": "omega", "scale": 2.0,
                                                       "low": 3e6}]
    domain = SystemSpec.model_validate(doc).domain
    reach = 2.0 * OPEN_SIDE
    inside = domain.outside(np.array([[0.0, 3.5e6], [0.0, 3e6 + reach]]), 0)
    assert inside is None
    out = domain.outside(np.array([[0.0, 3e6 + reach * 1.01], [0.0, 2.9e6],
                                   [0.35 * OPEN_SIDE * 1.01, 3.5e6]]), 0)
    assert out is not None and out.tolist() == [True, True, True]
    assert StateDim(name="x", scale=1.0).low is None  # open sides stay open in the spec


def test_a_systems_truth_is_computed_once_and_only_for_its_own_spec() -> None:
    # One run asks for the truth at load, after training and in calibration: the hook
    # runs once. A checkpoint's spec that differs in bounds (a file from before domains)
    # is the same system, but a truth hook builds from the spec it is given: not shared.
    from trainer.registry import system_of

    tank = load_system("tank")
    truth = tank.truth()
    assert truth is not None and tank.truth() is truth
    assert system_of(tank.spec, tank).truth() is truth
    doc = tank.spec.to_json()
    doc["state"][0]["high"] = doc["state"][0]["high"] + 1.0
    widened = type(tank.spec).model_validate(doc)
    other = system_of(widened, tank)
    assert other.hooks == tank.hooks and other.memo is not tank.memo and not other.memo
