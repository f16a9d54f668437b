"""SystemSpec: what a checkpoint is about (state dimensions, actions, monitor).

The spec travels inside every checkpoint so that a consumer (the service, a
controller using `load_estimator`) can validate queries without knowing the
simulator: state names and scales, action names, and the monitor whose
outputs G(l) define the trusted unsafe signal.
"""

from __future__ import annotations

from functools import cached_property
from typing import Any

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, field_validator, model_validator

from trainer.monitor import Monitor, monitor_from_json


class StateDim(BaseModel):
    """One named state dimension; the network sees value / scale."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    name: str = Field(min_length=1)
    scale: float = Field(gt=0, description="typical magnitude; the network input is value/scale")


class SystemSpec(BaseModel):
    """State names and scales, action names and the safety monitor of one system."""

    model_config = ConfigDict(frozen=True, extra="forbid", ignored_types=(cached_property,))

    name: str = Field(min_length=1)
    env_id: str | None = None
    state: list[StateDim] = Field(min_length=1)
    actions: list[str] = Field(min_length=2)
    monitor_doc: dict[str, Any] = Field(alias="monitor")

    @field_validator("actions")
    @classmethod
    def _unique_actions(cls, v: list[str]) -> list[str]:
        if len(set(v)) != len(v):
            raise ValueError(f"action names must be unique, got {v}")
        return v

    @model_validator(mode="after")
    def _check(self) -> SystemSpec:
        names = [d.name for d in self.state]
        if len(set(names)) != len(names):
            raise ValueError(f"state names must be unique, got {names}")
        self.monitor  # noqa: B018  (parse now so a bad monitor fails validation)
        return self

    @cached_property
    def monitor(self) -> Monitor:
        return monitor_from_json(self.monitor_doc)

    @property
    def state_names(self) -> list[str]:
        return [d.name for d in self.state]

    @property
    def n_state(self) -> int:
        return len(self.state)

    @property
    def n_actions(self) -> int:
        return len(self.actions)

    @property
    def n_locations(self) -> int:
        return len(self.monitor.locations)

    @property
    def input_dim(self) -> int:
        """Estimator input: scaled state followed by a one-hot location."""
        return self.n_state + self.n_locations

    def scales(self) -> np.ndarray:
        return np.array([d.scale for d in self.state], dtype=np.float64)

    @classmethod
    def from_monitor(
        cls, name: str, state: list[StateDim], actions: list[str], monitor: Monitor,
        env_id: str | None = None,
    ) -> SystemSpec:
        return cls(name=name, env_id=env_id, state=state, actions=actions,
                   monitor=monitor.to_json())

    def to_json(self) -> dict[str, Any]:
        return self.model_dump(mode="json", by_alias=True)


def pendulum_spec(limit: float = 0.35) -> SystemSpec:
    """The paper's inverse pendulum with its Upright/Fallen monitor."""
    from trainer.envs.pendulum import ACTION_NAMES, ENV_ID
    from trainer.monitor import upright_fallen_monitor

    return SystemSpec.from_monitor(
        name="inverse_pendulum",
        env_id=ENV_ID,
        # Scales bring the region of interest (|theta| < 0.35, |omega| <= 2) to about [-1, 1].
        state=[StateDim(name="theta", scale=limit), StateDim(name="omega", scale=2.0)],
        actions=list(ACTION_NAMES),
        monitor=upright_fallen_monitor(limit),
    )
