"""`SafetyMask`: the estimator's mask on a Gymnasium env, in sb3-contrib's conventions.

The wrapper does what a controller using the shield must do by hand otherwise:

* it tracks the monitor's location, stepping the system's monitor on (observation,
  action), so the mask is asked for the right (s, l);
* it puts the mask in ``info["action_mask"]`` after every reset and step, and
  offers ``action_masks()``, which is what sb3-contrib's ``MaskablePPO`` calls
  (``sb3_contrib.common.maskable.utils.get_action_masks``);
* where every action is blocked it hands out the fallback alone (the rule of
  `trainer.estimator.MaskResult.permitted`), so a masked agent always has one
  permitted action;
* it counts falls (the monitor's output -1) and episodes;
* optionally it posts every transition to the service, in batches with ids, by
  the rule of `trainer.outbox.Outbox`. A failed post never stops the control
  loop: the step's ``info["stream_error"]`` says what failed, and the batch is
  posted again under its id, before the others, when the next batch is full (one
  try per full batch, so an outage does not stall every step); what the service
  refused is dropped, a batch too large for it split, and a bounded number of
  batches wait. A transition the service's ingest would refuse
  (a state out of the system's domain, a step after a fall, or a next location that is
  not the monitor's step, `Domain.outside_transitions`) is not sent,
  so it cannot cost its batch. ``close()`` posts what is left and raises if that
  fails. `dropped` counts what was given up.

The mask comes from a *mask source*: anything with ``query(states, locations) ->
MaskResult``. `EstimatorSource` wraps an in-process `Estimator`;
`service.shield.ServiceMaskSource` asks a running service (one ``POST /v1/masks``
per call). `SafetyMaskVector` does the same for a Gymnasium vector env with one
query per vector step.
"""

from __future__ import annotations

import logging
from collections import deque
from collections.abc import Sequence
from typing import Any, Protocol

import gymnasium as gym
import numpy as np

from trainer.envs.gym_vector import check_spaces
from trainer.estimator import Estimator, MaskResult
from trainer.limits import blocks_every_action, checked_threshold
from trainer.monitor import monitor_inputs
from trainer.outbox import Batch, Outbox, TransitionSink, checked_batch_size
from trainer.system import SystemSpec
from trainer.transitions import routes_to_unsafe, wire_record


class MaskSource(Protocol):
    """Where masks come from: an estimator in process, or a service."""

    spec: SystemSpec

    def query(self, states: np.ndarray, locations: str | Sequence[str]) -> MaskResult:
        """The answer for states (n, n_state) at one location name each, or at one name
        for all (a bare string is a name, never a sequence of one-letter names)."""
        ...


log = logging.getLogger(__name__)

def _vouched_info(res: MaskResult) -> dict[str, Any]:
    """``info["vouched"]`` where the source says whether anything vouches for the mask (a
    service, or an estimator a checkpoint loaded: False for a checkpoint nothing vouches
    for, after a reload onto one, for a replace-mode version, at a threshold of the
    caller's below the served one), so that a controller can hand over to its own safe
    mode in code, not only on the log's warning."""
    return {} if res.vouched is None else {"vouched": res.vouched}


def say_if_nothing_is_allowed(where: str, chosen: float | None, served: float,
                              vouched: bool | None = None) -> None:
    """Warn where a mask source blocks every action at every state (`blocks_every_action`
    at the threshold in effect: `chosen` by the caller, else the `served` one), so that a
    shielded controller is handed the fallback alone, the network's guess, and where
    nothing vouches for the mask at a `chosen` one that allows something. `vouched`:
    whether something vouches for the mask, where the source says (`GET /v1/model`'s
    `vouched` or an answer's, `Estimator.vouches` or an answer's); None where it does not
    (an estimator no checkpoint loaded)."""
    if chosen is not None:
        if blocks_every_action(chosen):
            log.warning("%s: the threshold given, %g, blocks every action at every state, so "
                        "a shielded controller is handed the fallback alone, the network's "
                        "guess", where, chosen)
        elif vouched is False:
            log.warning("%s: nothing vouches for the mask at the threshold given, %g (it is "
                        "below the served one, or above it where that blocks every action at "
                        "a state the served one allows some at, or nothing vouches for the "
                        "model): a shielded controller takes actions no closed loop judged "
                        "safe", where, chosen)
        return
    if not blocks_every_action(served):
        return
    if vouched:
        log.warning("%s blocks every action at every state (served threshold %g, at which its "
                    "calibration passed): a shielded controller is handed the fallback alone, "
                    "the network's least unsafe action, at every step", where, served)
        return
    why = ("nothing vouches for its mask (not calibrated, or its calibration failed)"
           if vouched is False else "as a checkpoint does that nothing vouches for (not "
           "calibrated, or its calibration failed)")
    log.warning("%s blocks every action at every state (served threshold %g): %s, so a "
                "shielded controller is handed the fallback alone, the network's guess, which "
                "no closed loop judged safe; calibrate the checkpoint before deploying it",
                where, served, why)


def checked_actions(actions: Any, n_actions: int, n: int | None, where: str) -> np.ndarray:
    """`actions` as int64 system action indices, or ValueError naming what is wrong: one
    action (`n` None: a scalar or a one-element array) or one per sub-env (`n`, shape
    (n,)), each an index 0 .. n_actions - 1 (a bool or a whole float is taken as its
    index). Checked before the env steps: a vector env steps its first sub-envs before
    one refuses its action, so the shield would go on from states they have left (its next
    transitions skipping a state); an env that takes any action would be stepped with one
    the shield then posts, and the service refuses that batch whole."""
    a = np.asarray(actions)
    if n is None:
        if a.size != 1:
            raise ValueError(f"{where}: the action must be one action index 0 .. "
                             f"{n_actions - 1}, got an array of shape {a.shape}")
    elif a.shape != (n,):
        raise ValueError(f"{where}: the actions must be one index 0 .. {n_actions - 1} per "
                         f"sub-env, shape ({n},), got shape {a.shape}")
    flat = a.reshape(-1)
    if a.dtype.kind in "biu":
        ok = (flat >= 0) & (flat < n_actions)
    elif a.dtype.kind == "f":
        with np.errstate(invalid="ignore"):
            ok = (flat >= 0) & (flat < n_actions) & (flat == np.floor(flat))
    else:  # strings, objects: nothing here is an action index
        ok = np.zeros(flat.shape, dtype=bool)
    if not ok.all():
        i = int(np.flatnonzero(~ok)[0])
        got = actions if n is None else flat[i].item()
        which = "the action" if n is None else f"sub-env {i}'s action"
        raise ValueError(f"{where}: {which} must be an index 0 .. {n_actions - 1} of the "
                         f"system's actions, got {got!r}")
    return flat.astype(np.int64)


class EstimatorSource:
    """An in-process estimator as a mask source (its served threshold and margin).

    It warns as `service.shield.ServiceMaskSource` does over a service of the same
    checkpoint: at the start with what vouches for the served mask (`Estimator.vouches`),
    then once per change of its answers' `vouched` (a threshold of the caller's below the
    served one, or above it where that blocks every action at a state the served one
    allows some at: `trainer.estimator.answer_vouched`)."""

    def __init__(self, estimator: Estimator, threshold: float | None = None) -> None:
        self.estimator = estimator
        self.spec = estimator.spec
        # Refused here, as the service refuses it, not at the first step.
        self.threshold = None if threshold is None else checked_threshold(threshold, "threshold")
        self._vouched = estimator.vouches
        say_if_nothing_is_allowed("the estimator", self.threshold, estimator.threshold,
                                  estimator.vouches)

    def query(self, states: np.ndarray, locations: str | Sequence[str]) -> MaskResult:
        res = self.estimator.query(np.asarray(states, np.float64), locations if isinstance(
            locations, str) else list(locations), self.threshold)
        if res.vouched is not None and res.vouched != self._vouched:
            self._vouched = res.vouched
            say_if_nothing_is_allowed("the estimator", self.threshold,
                                      self.estimator.threshold, res.vouched)
        return res


def check_source(source: object) -> None:
    """TypeError naming what a wrapper was given where it is no mask source."""
    if not (callable(getattr(source, "query", None)) and hasattr(source, "spec")):
        raise TypeError("source must be a mask source (a `spec` and `query(states, "
                        "locations)`: EstimatorSource(estimator), "
                        f"service.shield.ServiceMaskSource), got {type(source).__name__}")


class _Sparse:
    """A running count that is said at its first and on passing each power of ten: a
    controller that runs out of the domain for long would otherwise log every step."""

    def __init__(self) -> None:
        self.count = 0
        self.next_at = 1

    def add(self, n: int) -> bool:
        """Count `n` more; True where this is a time to say so (`next_at` moves on)."""
        self.count += n
        if n and self.count >= self.next_at:
            self.next_at = 10 ** len(str(self.count))  # the next power
            return True
        return False


class _Tracker:
    """The monitor's locations, falls and the transition batch of n parallel episodes."""

    def __init__(self, source: MaskSource, n: int, sink: TransitionSink | None,
                 batch_size: int) -> None:
        checked_batch_size(batch_size)  # said with or without a sink
        # The monitor is fixed for the tracker's life (a source whose model changes monitor
        # raises: `service.shield.ModelChanged`); the spec is read from the source at each
        # use, so a reload to other bounds judges transitions by them.
        self.source, self.monitor = source, source.spec.monitor
        self.locations = np.full(n, self.monitor.initial_index, dtype=np.int64)
        self.result: MaskResult | None = None
        """The mask at the current states; None before the first query and after a failed
        one, so that no earlier state's mask stands in for the current one."""
        self.query_error: str | None = None
        """Why the last query failed (None while it answered)."""
        self.sink = sink
        self.outbox = None if sink is None else Outbox(sink, batch_size, name="tracker")
        """The transitions on their way to `sink` (None: none are sent)."""
        self._refused = _Sparse()
        self._outside = _Sparse()
        self.stream_error: str | None = None
        """What failed when a step posted a batch (`take_error` hands it out once)."""
        self.falls = self.episodes = self.steps = 0

    @property
    def spec(self) -> SystemSpec:
        return self.source.spec

    @property
    def dropped(self) -> int:
        """Transitions given up: out of the domain the service takes (`refused`), refused by
        it, or beyond `trainer.outbox.MAX_UNSENT` batches."""
        return 0 if self.outbox is None else self.outbox.dropped

    @property
    def unsent(self) -> deque[tuple[str, Batch]]:
        """Batches (id, transitions), oldest first, not yet taken (`Outbox.unsent`)."""
        return deque() if self.outbox is None else self.outbox.unsent

    @property
    def pending(self) -> Batch:
        """Transitions not yet in a batch."""
        return [] if self.outbox is None else self.outbox.pending

    @property
    def batch_size(self) -> int | None:
        """Transitions per batch (cut smaller where the service refused one for its size)."""
        return None if self.outbox is None else self.outbox.batch_size

    @property
    def refused(self) -> int:
        """Of `dropped`: transitions not sent because the service would refuse them."""
        return self._refused.count

    @property
    def out_of_domain(self) -> int:
        """States answered out of the source's domain so far."""
        return self._outside.count

    def ask(self, obs: np.ndarray) -> MaskResult:
        names = [self.monitor.locations[i] for i in self.locations]
        self.result = None
        # The domain is judged on the values observed (float64, as the service judges what
        # it is sent); the network casts its input itself.
        try:
            self.result = self.source.query(
                np.asarray(obs, np.float64).reshape(len(names), -1), names)
        except Exception as e:
            self.query_error = f"{type(e).__name__}: {e}"
            raise
        self.query_error = None
        return self.result

    def step(self, obs: np.ndarray, actions: np.ndarray, next_obs: np.ndarray,
             live: np.ndarray | None = None) -> np.ndarray:
        """Advance the monitor; returns G(l') per episode and queues the transitions of the
        `live` episodes (all if None; a vector env's restarted sub-envs are not live)."""
        live = np.ones(len(self.locations), dtype=bool) if live is None else live
        nxt = np.asarray(next_obs, np.float64).reshape(len(self.locations), -1)
        new = self.monitor.step(self.locations, monitor_inputs(self.spec.state_names, nxt,
                                                               np.asarray(actions)))
        g = self.monitor.outputs_of(new)
        if self.outbox is not None:
            names = self.monitor.locations
            prev = np.asarray(obs, np.float64).reshape(len(self.locations), -1)
            # What the service's ingest would refuse is not sent: one such row would cost
            # the whole batch, falls included.
            bad = self.spec.domain.outside_transitions(prev, self.locations, actions, nxt,
                                                       new)
            # A step after a fall (`terminate_on_fall` off) is no transition at all
            # (`Domain.TRANSITION_AT_UNSAFE`): not sent, and no refusal to warn of.
            postable = live & ~self.monitor.unsafe_at(self.locations)
            skipped = int(np.count_nonzero(postable & bad)) if bad is not None else 0
            if skipped:
                self.outbox.dropped += skipped
                if self._refused.add(skipped):
                    log.warning("not posting transitions the service would refuse (out of "
                                "the system's domain, or not the monitor's step): %d so far "
                                "(said again at %d); %d dropped in all", self.refused,
                                self._refused.next_at, self.dropped)
            send = postable if bad is None else postable & ~bad
            full = self.outbox.add([wire_record(prev[i].tolist(), names[self.locations[i]],
                                                int(actions[i]), nxt[i].tolist(),
                                                names[new[i]]) for i in np.flatnonzero(send)])
            if full:  # a batch is full: one try to post
                said = self.outbox.try_post()
                if said is not None:  # the control loop goes on; the step's info says why
                    self.stream_error = f"{type(said).__name__}: {said}"
        self.locations = np.where(live, new, self.locations)
        self.steps += int(np.count_nonzero(live))
        return np.where(live, g, self.monitor.outputs_of(self.locations))

    def end(self, which: np.ndarray, fell: np.ndarray) -> None:
        self.falls += int(np.count_nonzero(fell & which))
        self.episodes += int(np.count_nonzero(which))
        self.locations[which] = self.monitor.initial_index

    def take_error(self) -> dict[str, str]:
        """``{"stream_error": ...}`` once after a failed post, else ``{}`` (for `info`)."""
        error, self.stream_error = self.stream_error, None
        return {} if error is None else {"stream_error": error}

    def flush(self) -> None:
        """Post every transition not yet taken (`close`; `Outbox.flush`): raises the first
        failure, if any, saying what is kept."""
        if self.outbox is not None:
            self.outbox.flush()


def _with_outcome(e: BaseException, outcome: tuple[Any, ...]) -> None:
    """`e`, raised by the mask query after the env's step was taken, with that step's
    (obs, reward, terminated, truncated, info) as `e.step_outcome` and a note: the caller
    must not lose a fall or an episode's end to the query's failure."""
    e.step_outcome = outcome  # type: ignore[attr-defined]
    e.add_note(f"the env's step was taken (terminated={outcome[2]!r}, "
               f"truncated={outcome[3]!r}, fell={outcome[4]['fell']!r}): its outcome is "
               "e.step_outcome; action_masks() asks for the mask again")


# Observation wrappers that leave a Box state's values as they are (its shape), and one
# that does where its new dtype holds every value of the old (`_keeps_values`).
_VALUE_KEEPING = (gym.wrappers.FlattenObservation, gym.wrappers.ReshapeObservation,
                  gym.wrappers.vector.FlattenObservation, gym.wrappers.vector.ReshapeObservation)
_DTYPE = (gym.wrappers.DtypeObservation, gym.wrappers.vector.DtypeObservation)


def _keeps_values(wrapper: gym.Wrapper | gym.vector.VectorWrapper) -> bool:
    if isinstance(wrapper, _VALUE_KEEPING):
        return True
    if isinstance(wrapper, _DTYPE):  # float32 -> float64 keeps them; -> int8 does not
        new = wrapper.observation_space.dtype
        old = wrapper.env.observation_space.dtype
        return bool(np.issubdtype(new, np.floating) and np.can_cast(old, new, "safe"))
    return False


def _changers(env: gym.Env | gym.vector.VectorEnv) -> list[str]:
    """The wrappers around `env` (and a SyncVectorEnv's own envs) that change the values
    observed or the action taken."""
    found, at = [], env
    while isinstance(at, (gym.Wrapper, gym.vector.VectorWrapper)):
        if isinstance(at, (gym.ObservationWrapper, gym.vector.VectorObservationWrapper,
                           gym.ActionWrapper, gym.vector.VectorActionWrapper)) \
                and not _keeps_values(at):
            found.append(type(at).__name__)
        at = at.env
    for sub in getattr(at, "envs", ()):
        found += [label for name in _changers(sub)
                  if (label := f"{name} (in a sub-env)") not in found]
    return found


def check_raw_state(env: gym.Env | gym.vector.VectorEnv, wrapper: str) -> None:
    """Refuse an env wrapped in an observation wrapper that changes the values observed
    (normalising, rescaling, delaying, a narrower dtype...) or an action wrapper (a sticky
    action takes another one than the shield was asked about): the shield would track the
    monitor, and post transitions, for a state or an action that is not the system's. The
    spaces can still fit, so nothing else would notice; a controller that wants such a
    wrapper puts it around the shield instead, which then reads the state and action as
    they are."""
    found = _changers(env)
    if found:
        raise ValueError(
            f"{wrapper}'s env is wrapped in {', '.join(found)}, which changes the "
            f"observation or the action: the shield must read the system's state and action "
            f"as they are. Wrap them outside {wrapper} instead (e.g. "
            f"NormalizeObservation({wrapper}(env, source))): the controller sees the changed "
            "observation, the shield the state")


class _Counts:
    """What both wrappers report: falls and episodes so far, the mask's permitted actions."""

    tracker: _Tracker
    _obs: np.ndarray | None

    def _permitted(self) -> np.ndarray:
        """The permitted actions at the current states. After a failed query the mask is
        asked for again (the source may be back: an episode need not be abandoned); if that
        fails too, it raises (fail closed: no earlier mask stands in)."""
        if self.tracker.result is None:
            error = self.tracker.query_error
            if error is None or self._obs is None:
                raise RuntimeError("call reset() first" if error is None else
                                   f"no mask for the current state: its query failed "
                                   f"({error}), and the episode has ended: call reset()")
            try:
                self.tracker.ask(self._obs)
            except Exception as e:
                raise RuntimeError(f"no mask for the current state: its query failed again "
                                   f"({self.tracker.query_error})") from e
        assert self.tracker.result is not None
        return self.tracker.result.permitted.copy()

    def _domain_info(self, res: MaskResult, where: np.ndarray, per_env: bool = False
                     ) -> dict[str, Any]:
        """Where the source cannot vouch for a state (out of its domain: every action
        blocked, the fallback a guess), ``out_of_domain`` and ``reason`` for `info`, and a
        warning (at the first and on passing each power of ten) for those a controller
        would act from: a state at an unsafe location (`where`: each state's location),
        where a fall ended the episode, is said in `info` but not warned of (every fall
        would be)."""
        if res.out_of_domain is None:
            return {}
        reasons = res.reasons
        assert reasons is not None
        outside = self.tracker._outside
        acted = res.out_of_domain & ~self.tracker.monitor.unsafe_at(where)
        if outside.add(int(np.count_nonzero(acted))):
            log.warning("the mask source cannot vouch for %d state(s) so far (out of its "
                        "domain: every action blocked, the fallback a guess), e.g. %s",
                        outside.count, reasons[int(np.argmax(acted))])
        if not per_env:  # SafetyMask: one env, its own values
            return {"out_of_domain": True, "reason": reasons[0]}
        return {"out_of_domain": res.out_of_domain.copy(), "reason": list(reasons)}

    @property
    def falls(self) -> int:
        return self.tracker.falls

    @property
    def episodes(self) -> int:
        return self.tracker.episodes


class SafetyMask(_Counts, gym.Wrapper, gym.utils.RecordConstructorArgs):
    """A Gymnasium env whose every step carries the shield's mask (see the module docstring).

    The env's observation must be the state, in the order of the spec's state names.
    `terminate_on_fall`: end the episode when the monitor's output becomes -1 (the
    env's own termination still ends it too). Without it, the steps after a fall are
    not posted: no transition starts at an unsafe location (`Domain.TRANSITION_AT_UNSAFE`).
    ``info["fell"]`` is True at the step where the output becomes -1, and an episode
    counts one fall however long it goes on after it.

    Stepping before `reset` or after the episode ended raises: the monitor's location
    would be a guess, and a guess would be counted as falls and posted as transitions.
    An episode ends where the env ends it, or at a `reset` that cuts it short (a time
    limit outside this wrapper), which counts it and its fall.
    """

    def __init__(self, env: gym.Env, source: MaskSource, sink: TransitionSink | None = None,
                 batch_size: int = 256, terminate_on_fall: bool = True) -> None:
        # Recorded so that `env.spec.make()` (Gymnasium's `check_env`) can build it again;
        # as they are, not deep copies: a service client holds a socket, and a copy of a
        # source or sink would be another one.
        gym.utils.RecordConstructorArgs.__init__(self, source=source, sink=sink,
                                                 batch_size=batch_size,
                                                 terminate_on_fall=terminate_on_fall,
                                                 _disable_deepcopy=True)
        gym.Wrapper.__init__(self, env)
        check_source(source)
        check_spaces(env.action_space, env.observation_space, source.spec.n_state,
                     source.spec.n_actions, "SafetyMask's env")
        check_raw_state(env, "SafetyMask")
        self.tracker = _Tracker(source, 1, sink, batch_size)
        self.terminate_on_fall = terminate_on_fall
        self._obs: np.ndarray | None = None
        """The state the next step starts from; None before reset and after the end."""
        self._fallen = False
        """Whether the episode's monitor output has been -1 (`terminate_on_fall` off)."""
        self._stepped = False
        """Whether the episode has taken a step and not ended."""

    def reset(self, **kwargs: Any) -> tuple[Any, dict[str, Any]]:
        if self._stepped:  # cut short (a reset, a time limit outside): it ends here
            self.tracker.end(np.array([True]), np.array([self._fallen]))
        self._stepped, self._obs = False, None  # a reset that raises leaves no state to go on
        obs, info = self.env.reset(**kwargs)
        self.tracker.locations[:] = self.tracker.monitor.initial_index
        self._obs, self._fallen = np.array(obs), False  # a copy: an env may reuse its buffer
        return obs, {**info, **self._mask_info(obs)}

    def step(self, action: Any) -> tuple[Any, float, bool, bool, dict[str, Any]]:
        if self._obs is None:
            raise RuntimeError("SafetyMask: call reset() before step(), and again after an "
                               "episode ends (terminated or truncated)")
        index = checked_actions(action, self.tracker.spec.n_actions, None, "SafetyMask.step")
        obs, reward, terminated, truncated, info = self.env.step(action)
        g = self.tracker.step(self._obs, index, obs)
        # The next transition starts here even if the mask query below fails (the caller
        # may catch that and step again): no transition may skip a state. A copy: an env
        # that writes its next observation into the same array would make s equal s'.
        self._obs = np.array(obs)
        fell = bool(routes_to_unsafe(g[0])) and not self._fallen
        self._fallen, self._stepped = self._fallen or fell, True
        self._check_location(info)
        terminated = bool(terminated) or (fell and self.terminate_on_fall)
        # The mask and location of where the step led, before an ending episode puts the
        # monitor back at its initial location (a fall is reported at the unsafe one).
        try:
            mask_info = self._mask_info(obs)
        except Exception as e:  # the step was taken all the same: its outcome goes with it
            _with_outcome(e, (obs, reward, terminated, truncated, {**info, "fell": fell}))
            raise
        finally:
            if terminated or truncated:
                self.tracker.end(np.array([True]), np.array([self._fallen]))
                self._obs, self._stepped = None, False
        return obs, reward, terminated, truncated, {**info, "fell": fell, **mask_info,
                                                    **self.tracker.take_error()}

    def _check_location(self, info: Any) -> None:
        """Where the env says where its monitor is (the bundled envs' ``info["location"]``,
        a location name), it must be where the shield tracks it: else the shield reads
        another state than the env's (a wrapper inside changes it) or another monitor."""
        said = info.get("location") if isinstance(info, dict) else None
        names = self.tracker.monitor.locations
        ours = names[self.tracker.locations[0]]
        if isinstance(said, str) and said in names and said != ours:
            raise RuntimeError(
                f"SafetyMask: the env says its monitor is at {said!r}, the shield tracks it "
                f"at {ours!r}: the observation the shield reads is not the state the env's "
                "monitor judges (a wrapper inside SafetyMask that changes it?), so its "
                "masks would be for another state")

    def _mask_info(self, obs: Any) -> dict[str, Any]:
        res = self.tracker.ask(np.asarray(obs))
        return {"action_mask": res.permitted[0].copy(), "location":
                self.tracker.monitor.locations[self.tracker.locations[0]],
                "all_blocked": bool(res.all_blocked[0]), **_vouched_info(res),
                **self._domain_info(res, self.tracker.locations)}

    def action_masks(self) -> np.ndarray:
        """(n_actions,) bool: what the shield permits now (MaskablePPO's hook)."""
        return self._permitted()[0]

    def close(self) -> None:
        try:
            self.tracker.flush()
        finally:
            super().close()


class SafetyMaskVector(_Counts, gym.vector.VectorWrapper):
    """`SafetyMask` for a Gymnasium vector env: one mask query per vector step.

    Works with the vector env's default autoreset mode (next step) only, and refuses
    another: a finished sub-env's next observation is its new start, and its monitor
    is reset there. The sub-envs must end their episodes when the monitor's output
    becomes -1 (the bundled envs do); a fall is counted once, when the output turns
    -1, and a fall whose sub-env goes on raises, since its next step would be taken
    for a new episode.
    """

    def __init__(self, env: gym.vector.VectorEnv, source: MaskSource,
                 sink: TransitionSink | None = None, batch_size: int = 256) -> None:
        modes = getattr(gym.vector, "AutoresetMode", None)  # Gymnasium >= 1.1 has others
        mode = env.metadata.get("autoreset_mode") if modes is not None else None
        if mode is not None and mode not in (modes.NEXT_STEP, modes.NEXT_STEP.value):
            # In same-step mode a finished sub-env's observation is already the next start
            # (falls would go unseen and the jump be posted as a transition); with autoreset
            # disabled, restarts are the caller's. Either would need its own bookkeeping.
            raise ValueError(f"SafetyMaskVector needs a vector env in the next-step autoreset "
                             f"mode (Gymnasium's default), got {mode}")
        check_source(source)
        check_spaces(env.single_action_space, env.single_observation_space,
                     source.spec.n_state, source.spec.n_actions, "SafetyMaskVector's env")
        check_raw_state(env, "SafetyMaskVector")
        super().__init__(env)
        self.tracker = _Tracker(source, env.num_envs, sink, batch_size)
        self._obs: np.ndarray | None = None
        self._restart = np.zeros(env.num_envs, dtype=bool)
        self._stepped = np.zeros(env.num_envs, dtype=bool)
        """Sub-envs whose episode has taken a step and not ended."""

    def reset(self, **kwargs: Any) -> tuple[Any, dict[str, Any]]:
        # Episodes a reset cuts short end here (a fall ends its episode at once).
        self.tracker.end(self._stepped.copy(), np.zeros_like(self._stepped))
        self._stepped[:] = False
        obs, info = self.env.reset(**kwargs)
        self.tracker.locations[:] = self.tracker.monitor.initial_index
        self._obs, self._restart[:] = np.array(obs), False  # a copy, as in SafetyMask
        return obs, {**info, **self._vector_info(self.tracker.ask(obs),
                                                 self.tracker.locations.copy())}

    def step(self, actions: Any) -> tuple[Any, Any, Any, Any, dict[str, Any]]:
        actions = np.asarray(actions)
        index = checked_actions(actions, self.tracker.spec.n_actions, self.num_envs,
                                "SafetyMaskVector.step")
        obs, rewards, terminated, truncated, info = self.env.step(actions)
        live = ~self._restart  # sub-envs whose step was a real transition, not a restart
        tracker = self.tracker
        was_safe = ~tracker.monitor.unsafe_at(tracker.locations)
        g = tracker.step(self._obs, index, obs, live)
        fell = routes_to_unsafe(g) & was_safe & live
        ended = np.asarray(terminated) | np.asarray(truncated)
        if (fell & ~ended).any():
            raise RuntimeError(
                "a sub-env went on after the monitor's output became -1 (sub-envs "
                f"{np.flatnonzero(fell & ~ended).tolist()}): SafetyMaskVector needs sub-envs "
                "that end their episode where the monitor says the system failed (use "
                "SafetyMask for one env, which ends the episode itself)")
        done = (ended | fell) & live
        terminated = np.asarray(terminated) | fell
        where = tracker.locations.copy()  # where each step led: a fall at the unsafe location
        try:
            res = self.tracker.ask(obs)  # where each step led, before ending episodes restart
        except Exception as e:  # the step was taken all the same: its outcome goes with it
            _with_outcome(e, (obs, rewards, terminated, truncated, {**info, "fell": fell}))
            raise
        finally:  # the bookkeeping of this step stands even if the query fails (SafetyMask)
            self.tracker.end(done, fell)
            self._restart = done
            self._stepped = (self._stepped | live) & ~done
            self._obs = np.array(obs)  # a copy: SyncVectorEnv(copy=False) reuses its array
        return obs, rewards, terminated, truncated, {
            **info, "fell": fell, **self._vector_info(res, where), **tracker.take_error()}

    def _vector_info(self, res: MaskResult, where: np.ndarray) -> dict[str, Any]:
        names = self.tracker.monitor.locations
        return {"action_mask": res.permitted.copy(), "all_blocked": res.all_blocked.copy(),
                "location": np.array([names[i] for i in where]), **_vouched_info(res),
                **self._domain_info(res, where, per_env=True)}

    def action_masks(self) -> np.ndarray:
        """(num_envs, n_actions) bool: what the shield permits now."""
        return self._permitted()

    def close(self, **kwargs: Any) -> None:
        try:
            self.tracker.flush()
        finally:
            super().close(**kwargs)
