"""Systems as data: system files, the bundled systems by name, and their optional hooks.

A *system file* is one JSON document: the system spec exactly as checkpoints
carry it (`trainer.system.SystemSpec`: name, state dimensions with scales and
their domain `low` / `high`, action names, the monitor), its Gymnasium
`env_id` (``module:Name-v0`` imports the module first), and optionally
`hooks`, each a ``module:attribute`` reference to a function:

* ``truth(spec) -> trainer.exact_truth.ExactTruth``: the exact viability of a
  set of states and of each action's successor (leak rate, over-blocking, IoU);
* ``rollouts(spec) -> trainer.rollout_system.RolloutSystem``: a simulator that
  steps arbitrary states (rollouts from viable states spread over the region);
* ``vector(spec, seeds, max_steps) -> VectorSystem``: a fast vectorised twin
  for the batched trainer.

Without hooks, training and rollouts use the env itself (`trainer.envs.gym_vector`).
docs/SYSTEMS.md documents the format with the pendulum's file as the example.
"""

from __future__ import annotations

import importlib
import inspect
import json
import logging
import sys
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path
from types import ModuleType
from typing import Any, Protocol

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, ValidationError, model_validator

from trainer.system import SystemSpec, unique_keys

log = logging.getLogger(__name__)

BUNDLED = ("inverse_pendulum", "tank", "cartpole")
"""Systems shipped in trainer/systems/, usable by name."""


class VectorSystem(Protocol):
    """K copies of a system stepped together (what `trainer.loop.train` drives)."""

    n: int
    states: np.ndarray
    locations: np.ndarray
    steps: np.ndarray

    def reset(self, which: np.ndarray) -> None: ...

    def step(self, actions: np.ndarray) -> dict[str, np.ndarray]: ...


class Hooks(BaseModel):
    model_config = ConfigDict(extra="forbid")

    truth: str | None = Field(None, description="module:function(spec) -> ExactTruth")
    rollouts: str | None = Field(None, description="module:function(spec) -> RolloutSystem")
    vector: str | None = Field(
        None, description="module:function(spec, seeds, max_steps) -> VectorSystem")


class SystemDocument(SystemSpec):
    """A system file: the spec plus its hooks (the spec alone travels in checkpoints).

    Unlike a checkpoint's spec, which may come from before domains, a system file must
    give every state dimension its domain: without `low` and `high` a glitched value
    (1e38) would be answered by the network as if it had been trained there.
    """

    hooks: Hooks = Field(default_factory=Hooks)

    @model_validator(mode="after")
    def _bounded(self) -> SystemDocument:
        loose = [d.name for d in self.state if d.low is None or d.high is None]
        if loose:
            raise ValueError(f"state dimension(s) {loose} need a domain: give each a low and "
                             "a high (the states the estimator vouches for)")
        problem = self.learnable_problem()
        if problem:
            raise ValueError(problem)
        return self


def import_named_module(module: str, what: str) -> ModuleType:
    """Import the module a system file names (a hook's, an env id's), or ValueError that
    says where Python looks: a user's own module must be importable from this process."""
    try:
        return importlib.import_module(module)
    except ImportError as e:
        hint = (f"; put the folder that holds {module.partition('.')[0]!r} on PYTHONPATH "
                "(PYTHONPATH=that/folder safety-estimator ...) or install it"
                if isinstance(e, ModuleNotFoundError) and e.name == module.partition(".")[0]
                else "")
        raise ValueError(f"{what}: module {module!r} cannot be imported ({e}){hint}") from e
    except Exception as e:  # the module's own code failed as it ran
        raise ValueError(f"{what}: importing module {module!r} failed: "
                         f"{type(e).__name__}: {e}") from e


_SIGNATURES = {"truth": ("truth(spec)", 1), "rollouts": ("rollouts(spec)", 1),
               "vector": ("vector(spec, seeds, max_steps)", 3)}


def _resolve(ref: str, what: str) -> Callable[..., Any]:
    """The hook's function, or ValueError naming the hook: not 'module:function', a module
    that cannot be imported, no such attribute, not callable, or a function that cannot
    take the hook's arguments."""
    module, sep, attr = ref.partition(":")
    if not sep or not module or not attr:
        raise ValueError(f"hook {what} must be 'module:function', got {ref!r}")
    loaded = import_named_module(module, f"hook {what} {ref!r} cannot be loaded")
    try:
        fn = getattr(loaded, attr)
    except AttributeError as e:
        raise ValueError(f"hook {what} {ref!r} cannot be loaded: {e}") from e
    if not callable(fn):
        raise ValueError(f"hook {what} {ref!r} is not callable")
    signature, n_args = _SIGNATURES[what]
    try:
        inspect.signature(fn).bind(*([None] * n_args))
    except TypeError as e:
        raise ValueError(f"hook {what} {ref!r} cannot be called as {signature}: {e}") from None
    except ValueError:  # no signature to read (some builtins): let the call say
        pass
    return fn


def _call(ref: str, what: str, *args: Any) -> Any:
    """Call hook `what`; whatever it raises is named as the hook's failure."""
    fn = _resolve(ref, what)
    try:
        return fn(*args)
    except Exception as e:
        raise ValueError(f"hook {what} {ref!r} failed: {type(e).__name__}: {e}") from e


def _returned(value: Any, kind: type | tuple[str, ...], ref: str, what: str) -> Any:
    """`value` if a hook returned what it must (an instance of `kind`, or an object with
    the attributes named), else ValueError naming the hook and what came back."""
    fits = (isinstance(value, kind) if isinstance(kind, type)
            else all(hasattr(value, name) for name in kind))
    if not fits:
        need = kind.__name__ if isinstance(kind, type) else "an object with " + ", ".join(kind)
        raise ValueError(f"hook {what} {ref!r} returned {type(value).__name__}, not {need}")
    return value


@dataclass(frozen=True)
class System:
    """A loaded system: its spec, where it came from, and its hooks resolved on demand."""

    spec: SystemSpec
    hooks: Hooks
    source: str
    """Where it came from, for messages (a file name, or "checkpoint")."""
    ref: str | None = None
    """What `load_system` was given (a bundled name or a path), to load it again elsewhere
    (a training worker); None for a checkpoint's spec."""
    memo: dict[str, Any] = field(default_factory=dict, repr=False, compare=False)
    """What its hooks computed or passed once (the truth, the simulator's check): kept for
    the run, and shared with the System `system_of` makes of it for a checkpoint of the
    same spec."""

    @property
    def env_id(self) -> str | None:
        return self.spec.env_id

    def load_code(self) -> None:
        """Import every module the system names, resolve every hook (callable, its
        arguments) and call the truth and rollouts hooks once to check what they return
        (the simulator tried on a few starts, `check_rollouts`), so that a command fails at
        once, naming what is wrong, rather than after its first work (a training run). The
        env's spaces are checked against the spec before any hook is called: a file that
        miscounts the env's actions is told so, not that a truth built for the env has the
        wrong shape. The truth is kept (`memo`): every command needs it."""
        for what, ref in self.hooks.model_dump().items():
            if ref:
                _resolve(ref, what)
        if self.spec.env_id:
            from trainer.envs.gym_vector import check_env

            check_env(self.spec.env_id, self.spec.n_state, self.spec.n_actions)
        self.truth()
        if self.hooks.rollouts:
            self._check_rollouts()

    def truth(self):  # noqa: ANN201  (ExactTruth | None)
        """The exact truth, or None where the system has no truth hook; ValueError naming
        the hook when what it returns is no truth of this system."""
        if not self.hooks.truth:
            return None
        if "truth" not in self.memo:
            from trainer.exact_truth import ExactTruth, check_truth, truth_in_domain

            truth = _returned(_call(self.hooks.truth, "truth", self.spec), ExactTruth,
                              self.hooks.truth, "truth")
            problem = check_truth(truth, self.spec)
            if problem:
                raise ValueError(f"hook truth {self.hooks.truth!r}: {problem}")
            truth, left_out = truth_in_domain(truth, self.spec)
            if left_out:
                log.warning("hook truth %r: %s", self.hooks.truth, left_out)
            self.memo["truth"] = truth if self._truth_steps(truth) else None
        return self.memo["truth"]

    def _check_rollouts(self) -> None:
        """The rollouts hook's simulator tried on a few starts (`check_rollouts`), once per
        run, on a copy of its own (the try may move it); ValueError naming the hook."""
        if "rollouts checked" in self.memo:
            return
        from trainer.rollout_system import check_rollouts, unrepeatable

        problem = check_rollouts(self.rollouts(), self.spec)
        if problem:
            raise ValueError(f"hook rollouts {self.hooks.rollouts!r}: {problem}")
        said = unrepeatable(self.rollouts(), self.spec)
        if said:
            log.warning("hook rollouts %r: %s", self.hooks.rollouts, said)
        self.memo["rollouts checked"] = True

    def _truth_steps(self, truth) -> bool:  # noqa: ANN001  (ExactTruth)
        """The truth judged against the rollouts hook's simulator (`check_truth_steps`, and
        `check_truth_noise` for every draw of a stochastic one's noise), on a simulator of
        its own (the check may move it), once that simulator passed its own check: whether
        the truth stands. ValueError naming both hooks where they contradict each other.

        A stochastic simulator's draws that refute a truth not declared robust leave it
        unproven, as the pendulum's truth is for physics its proof does not cover: it is
        dropped, with a warning, and masks are judged by rollouts alone. One draw cannot
        tell a truth of the noise-free dynamics from another system's, so under noise
        `check_truth_steps`'s refutation, one draw's, is read the same way. A truth
        declared robust to the noise (`ExactTruth.robust`) that a draw refutes is refused:
        what its hook says is false."""
        from trainer.exact_truth import check_truth_noise, check_truth_steps

        if not self.hooks.rollouts:
            # The env cannot be put into the truth's states (`GymRollouts`); nothing else can.
            log.warning("hook truth %r is not checked against the system's dynamics: there "
                        "is no rollouts hook (a simulator that steps given states), and the "
                        "truth's leak check, IoU and over-blocking are only as right as the "
                        "hook is", self.hooks.truth)
            return True
        self._check_rollouts()
        both = f"hook truth {self.hooks.truth!r} against hook rollouts {self.hooks.rollouts!r}"
        problem, unchecked = check_truth_steps(truth, self.rollouts(), self.spec)
        noise = check_truth_noise(truth, self.rollouts(), self.spec)
        refuted = noise.problem or (problem if noise.stochastic else None)
        if refuted and noise.stochastic and not truth.robust:
            log.warning("%s: the exact truth is not proven for this stochastic simulator "
                        "(%s): judged by closed-loop rollouts alone, with no leak rate, IoU "
                        "or over-blocking", both, refuted)
            return False
        if refuted and truth.robust:
            raise ValueError(f"{both}: the truth is declared robust to the simulator's noise "
                             f"(ExactTruth.robust), but {refuted}")
        if problem:
            raise ValueError(f"{both}: {problem}")
        for said in (unchecked, noise.note):
            if said:
                log.warning("%s: %s", both, said)
        return True

    def rollouts(self, max_steps: int | None = None):  # noqa: ANN201  (RolloutSystem | None)
        """A rollout simulator: the hook's, else the env itself, else None."""
        if self.hooks.rollouts:
            return _returned(_call(self.hooks.rollouts, "rollouts", self.spec),
                             ("spec", "max_steps", "sample_starts", "step"),
                             self.hooks.rollouts, "rollouts")
        if self.spec.env_id:
            from trainer.envs.gym_vector import GymRollouts

            self._no_code_of_a_checkpoint()
            return GymRollouts(self.spec.env_id, self.spec, max_steps)
        return None

    def _no_code_of_a_checkpoint(self) -> None:
        """A checkpoint's env id may name a module (`module:Name-v0`): making its env would
        import that module, and a file from elsewhere must not make this process run code
        (the reason a checkpoint carries no hooks). Only one already imported is used."""
        module, named, _ = (self.spec.env_id or "").partition(":")
        if self.source == "checkpoint" and named and module and module not in sys.modules:
            raise ValueError(f"the checkpoint's env id {self.spec.env_id!r} names module "
                             f"{module!r}, which a checkpoint does not make this process "
                             "import: give its system file with --system (the module on "
                             "PYTHONPATH)")

    def vector(self, seeds: Sequence[int], max_steps: int | None = None) -> VectorSystem:
        """K copies for the batched trainer: the hook's twin, else the env itself."""
        if self.hooks.vector:
            return _returned(_call(self.hooks.vector, "vector", self.spec, seeds, max_steps),
                             ("n", "states", "locations", "steps", "reset", "step"),
                             self.hooks.vector, "vector")
        if not self.spec.env_id:
            raise ValueError(f"system {self.spec.name!r} has no env_id: it cannot be trained "
                             "offline (use `safety-estimator init` and learn online)")
        from trainer.envs.gym_vector import GymVectorSystem

        self._no_code_of_a_checkpoint()

        return GymVectorSystem(self.spec.env_id, seeds, self.spec.monitor,
                               self.spec.state_names, self.spec.n_actions, max_steps)


def parse_system(doc: Any, source: str = "system file") -> System:
    """Validate a system document; errors name the field that is wrong."""
    try:
        parsed = SystemDocument.model_validate(doc)
    except ValidationError as e:
        # One line naming each field (at most 5); the values are the file's, left out.
        problems = "; ".join(
            f"{'.'.join(map(str, err['loc'])) or 'file'}: {err['msg']}"
            for err in e.errors(include_url=False, include_input=False)[:5])
        raise ValueError(f"{source}: invalid system file: {problems}") from None
    spec = SystemSpec.model_validate(parsed.model_dump(mode="json", by_alias=True,
                                                       exclude={"hooks"}))
    return System(spec=spec, hooks=parsed.hooks, source=source)


def bundled_path(name: str) -> Path:
    return Path(str(resources.files("trainer") / "systems" / f"{name}.json"))


def load_system(name_or_path: str | Path) -> System:
    """A bundled system by name, or a system file by path."""
    text = str(name_or_path)
    if text in BUNDLED:
        path = bundled_path(text)
    else:
        path = Path(text)
        if not path.is_file():
            raise ValueError(f"{text!r} is neither a bundled system ({', '.join(BUNDLED)}) "
                             "nor a system file")
    try:
        doc = json.loads(path.read_bytes().decode("utf-8"), object_pairs_hook=unique_keys)
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as e:
        raise ValueError(f"{path.name}: cannot read the system file ({e})") from e
    except RecursionError:
        raise ValueError(f"{path.name}: cannot read the system file (nested too "
                         "deeply)") from None
    except ValueError as e:  # a repeated key; Python's limit on a number's digits
        raise ValueError(f"{path.name}: cannot read the system file ({e})") from e
    system = parse_system(doc, path.name)
    return System(spec=system.spec, hooks=system.hooks, source=system.source, ref=text)


def spec_differences(a: SystemSpec, b: SystemSpec) -> list[str]:
    """The parts in which two specs describe different systems (none: the same system).
    The state dimensions may differ in their bounds alone (specs from before domains)."""
    da = a.model_dump(exclude={"state"}, by_alias=True)
    db = b.model_dump(exclude={"state"}, by_alias=True)
    out = [key for key in dict.fromkeys([*da, *db]) if da.get(key) != db.get(key)]
    if [(d.name, d.scale) for d in a.state] != [(d.name, d.scale) for d in b.state]:
        out.append("state names or scales")
    return out


def bound_differences(given: SystemSpec, checkpoint: SystemSpec) -> list[str]:
    """Per state dimension whose bounds two specs of one system give differently, 'name:
    file [low, high], checkpoint [low, high]' (a side neither gives is left as None)."""
    return [f"{a.name}: file [{a.low}, {a.high}], checkpoint [{b.low}, {b.high}]"
            for a, b in zip(given.state, checkpoint.state, strict=True)
            if (a.low, a.high) != (b.low, b.high)]


def _same_system(a: SystemSpec, b: SystemSpec) -> bool:
    return not spec_differences(a, b)


def is_the_pendulum(spec: SystemSpec) -> bool:
    """Whether `spec` is the paper's pendulum (its name, state names and scales, actions
    and monitor; bounds aside, as in checkpoints from before domains): the system with
    a grid truth and physics of its own. A system that only takes its name is another."""
    from trainer.system import pendulum_spec

    return spec.name == "inverse_pendulum" and _same_system(spec, pendulum_spec())


def system_of(spec: SystemSpec, loaded: System | None = None) -> System:
    """The system of a checkpoint's spec, with the hooks that judge it in closed loop.

    `loaded`: the system as the user loaded it (`load_system`: a system file's hooks);
    it must describe the same system (ValueError otherwise). Without it, the bundled
    system of that name if it is the same system, else the spec alone (no hooks;
    rollouts from its env where it has one).
    """
    if loaded is not None:
        differ = spec_differences(loaded.spec, spec)
        if differ:
            raise ValueError(f"{loaded.source} describes system {loaded.spec.name!r}, which "
                             f"is not the checkpoint's {spec.name!r} (they differ in: "
                             f"{', '.join(differ)}): its hooks cannot judge this estimator")
        # The truth is computed from the spec it is given: shared only for the same spec.
        return System(spec=spec, hooks=loaded.hooks, source=loaded.source, ref=loaded.ref,
                      memo=loaded.memo if spec == loaded.spec else {})
    if spec.name in BUNDLED:
        bundled = load_system(spec.name)
        if _same_system(bundled.spec, spec):
            return System(spec=spec, hooks=bundled.hooks, source=bundled.source,
                          ref=bundled.ref)
    return System(spec=spec, hooks=Hooks(), source="checkpoint")
