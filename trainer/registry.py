"""Systems as data: system files, the bundled systems by name, and their optional hooks.

A *system file* is one JSON document: the system spec exactly as checkpoints
carry it (`trainer.system.SystemSpec`: name, state dimensions with scales and
their domain `low` / `high`, action names, the monitor), its Gymnasium
`env_id` (``module:Name-v0`` imports the module first), and optionally
`hooks`, each a ``module:attribute`` reference to a function:

* ``truth(spec) -> trainer.closed_loop.ExactTruth``: the exact viability of a
  set of states and of each action's successor (leak rate, over-blocking, IoU);
* ``rollouts(spec) -> trainer.closed_loop.RolloutSystem``: a simulator that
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
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from importlib import resources
from pathlib import Path
from types import ModuleType
from typing import Any, Protocol

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, ValidationError, model_validator

from trainer.system import SystemSpec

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


def _resolve(ref: str, what: str) -> Callable[..., Any]:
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
    return fn


_SIGNATURES = {"truth": "truth(spec)", "rollouts": "rollouts(spec)",
               "vector": "vector(spec, seeds, max_steps)"}


def _call(ref: str, what: str, *args: Any) -> Any:
    """Call hook `what`; a function that cannot take the hook's arguments is named."""
    fn = _resolve(ref, what)
    try:
        inspect.signature(fn).bind(*args)
    except TypeError as e:
        raise ValueError(f"hook {what} {ref!r} cannot be called as {_SIGNATURES[what]}: "
                         f"{e}") from None
    except ValueError:  # no signature to read (some builtins): let the call say
        pass
    return fn(*args)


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

    @property
    def env_id(self) -> str | None:
        return self.spec.env_id

    def import_modules(self) -> None:
        """Import every module the system names (its hooks', its env id's), so that a
        command fails at once, naming what is missing, rather than after its first work."""
        for what, ref in self.hooks.model_dump().items():
            if ref and ref.partition(":")[0]:
                import_named_module(ref.partition(":")[0], f"hook {what} {ref!r} cannot be "
                                                           "loaded")
        if self.spec.env_id:
            from trainer.envs.gym_vector import import_env_module

            import_env_module(self.spec.env_id)

    def truth(self):  # noqa: ANN201  (ExactTruth | None)
        """The exact truth, or None where the system has no truth hook."""
        return _call(self.hooks.truth, "truth", self.spec) if self.hooks.truth else None

    def rollouts(self, max_steps: int | None = None):  # noqa: ANN201  (RolloutSystem | None)
        """A rollout simulator: the hook's, else the env itself, else None."""
        if self.hooks.rollouts:
            return _call(self.hooks.rollouts, "rollouts", self.spec)
        if self.spec.env_id:
            from trainer.envs.gym_vector import GymRollouts

            return GymRollouts(self.spec.env_id, self.spec, max_steps)
        return None

    def vector(self, seeds: Sequence[int], max_steps: int | None = None) -> VectorSystem:
        """K copies for the batched trainer: the hook's twin, else the env itself."""
        if self.hooks.vector:
            return _call(self.hooks.vector, "vector", self.spec, seeds, max_steps)
        if not self.spec.env_id:
            raise ValueError(f"system {self.spec.name!r} has no env_id: it cannot be trained "
                             "offline (use `safety-estimator init` and learn online)")
        from trainer.envs.gym_vector import GymVectorSystem

        return GymVectorSystem(self.spec.env_id, seeds, self.spec.monitor,
                               self.spec.state_names, self.spec.n_actions, max_steps)


def parse_system(doc: Any, source: str = "system file") -> System:
    """Validate a system document; errors name the field that is wrong."""
    try:
        parsed = SystemDocument.model_validate(doc)
    except ValidationError as e:
        raise ValueError(f"{source}: invalid system file: {e}") from e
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
        doc = json.loads(path.read_text())
    except (OSError, json.JSONDecodeError) as e:
        raise ValueError(f"{path.name}: cannot read the system file ({e})") from e
    system = parse_system(doc, path.name)
    return System(spec=system.spec, hooks=system.hooks, source=system.source, ref=text)


def _same_system(a: SystemSpec, b: SystemSpec) -> bool:
    # The state dimensions may differ in their bounds alone (specs from before domains).
    return a.model_dump(exclude={"state"}) == b.model_dump(exclude={"state"}) and [
        (d.name, d.scale) for d in a.state] == [(d.name, d.scale) for d in b.state]


def system_of(spec: SystemSpec, loaded: System | None = None) -> System:
    """The system of a checkpoint's spec, with the hooks that judge it in closed loop.

    `loaded`: the system as the user loaded it (`load_system`: a system file's hooks);
    it must describe the same system (ValueError otherwise). Without it, the bundled
    system of that name if it is the same system, else the spec alone (no hooks;
    rollouts from its env where it has one).
    """
    if loaded is not None:
        if not _same_system(loaded.spec, spec):
            raise ValueError(f"{loaded.source} describes system {loaded.spec.name!r}, which "
                             f"is not the checkpoint's ({spec.name!r}, or another version "
                             "of it): its hooks cannot judge this estimator")
        return System(spec=spec, hooks=loaded.hooks, source=loaded.source, ref=loaded.ref)
    if spec.name in BUNDLED:
        bundled = load_system(spec.name)
        if _same_system(bundled.spec, spec):
            return System(spec=spec, hooks=bundled.hooks, source=bundled.source,
                          ref=bundled.ref)
    return System(spec=spec, hooks=Hooks(), source="checkpoint")
