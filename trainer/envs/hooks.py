"""The hooks of the bundled systems (see `trainer.registry`): exact truth, rollouts, twins."""

from __future__ import annotations

from collections.abc import Sequence

from trainer.envs.pendulum import PendulumParams, PendulumRollouts, VectorPendulum
from trainer.envs.tank import TankParams, TankRollouts, TankVector, tank_truth
from trainer.exact_truth import ExactTruth
from trainer.system import SystemSpec


def pendulum_truth(spec: SystemSpec) -> ExactTruth:
    """The exact viability kernel on the closed-loop grid, which holds every viable state
    (`trainer.evaluation.pendulum_ground_truth`, `closed_loop_region`)."""
    from trainer.evaluation import exact_truth, pendulum_ground_truth

    return exact_truth(pendulum_ground_truth(PendulumParams()))


def pendulum_rollouts(spec: SystemSpec) -> PendulumRollouts:
    return PendulumRollouts(PendulumParams())


def pendulum_vector(spec: SystemSpec, seeds: Sequence[int], max_steps: int | None
                    ) -> VectorPendulum:
    params = PendulumParams() if max_steps is None else PendulumParams(max_steps=max_steps)
    return VectorPendulum(list(seeds), params, spec.monitor)


def tank_truth_hook(spec: SystemSpec) -> ExactTruth:
    """Every in-bounds (level, flow) of the tank, viability by the greatest fixed point."""
    t = tank_truth(TankParams())
    return ExactTruth(states=t.states, viable=t.viable, blocked=t.blocked,
                      location=spec.monitor.locations[spec.monitor.initial_index],
                      grid_shape=t.grid_shape)


def tank_rollouts(spec: SystemSpec) -> TankRollouts:
    return TankRollouts(TankParams(), spec)


def tank_vector(spec: SystemSpec, seeds: Sequence[int], max_steps: int | None) -> TankVector:
    params = TankParams() if max_steps is None else TankParams(max_steps=max_steps)
    return TankVector(list(seeds), params, spec.monitor)
