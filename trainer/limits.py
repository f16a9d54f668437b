"""What an estimator may serve: the range of a mask threshold and the largest margin.

numpy-free and torch-free, so that the API schemas (and with them the client SDK)
take the bounds from here instead of writing them again.
"""

from __future__ import annotations

import numbers

THRESHOLD_RANGE = (-1.0, 1.0)
"""A mask threshold's bounds: the range of the bounded safety values."""
BLOCK_EVERY_ACTION = THRESHOLD_RANGE[1]
"""The threshold no safety value exceeds (they are bounded by 1): every action blocked. What
a checkpoint nothing vouches for serves (`Checkpoint.vouches`): one whose calibration failed
or that has no record (an untrained `init` one, a hand-written file)."""
MAX_MARGIN = 1.0
"""The largest margin a checkpoint serves (scaled state units)."""
F32_MAX = (2 - 2**-23) * 2**127
"""The largest float32: a state value beyond it cannot reach the network (states are stored
and evaluated as float32), so the service refuses it."""
OPEN_SIDE = 1e6
"""How far an open side of a domain (a spec from before domains) reaches, in scales: the
network reads value / scale, and far beyond the typical magnitude neither its answer nor
an update on such a row means anything (a row at 3e38 turned the online weights NaN)."""
F32_TINY = 2.0**-126
"""The smallest positive normal float32: a scale below it divides a state into inf."""


def blocks_every_action(threshold: float) -> bool:
    """Whether eq. 15 at `threshold` blocks every action at every state: no safety value
    exceeds it (`BLOCK_EVERY_ACTION` or above)."""
    return threshold >= BLOCK_EVERY_ACTION


def is_threshold(value: float) -> bool:
    """Whether `value` can be a mask threshold: a number in `THRESHOLD_RANGE` (NaN is not)."""
    return THRESHOLD_RANGE[0] <= value <= THRESHOLD_RANGE[1]


def threshold_problem(value: float, name: str) -> str | None:
    """Why `value` cannot be the threshold `name`, naming it; None where it can."""
    low, high = THRESHOLD_RANGE
    return None if is_threshold(value) else f"{name} must be in [{low:g}, {high:g}], got {value!r}"


def empty_batch_problem(n: int) -> str | None:
    """Why a batch of `n` states cannot be answered: None unless it has none. The one
    refusal of `Estimator.check_states` and of POST /v1/masks, so that the library and
    the service answer the same empty question in the same words (a mask of no rows
    answers nothing a caller asked, and most likely a caller's list came out empty)."""
    return None if n else "states is an empty batch: send at least 1 state"


def is_margin(value: float) -> bool:
    """Whether `value` can be a served margin: a number in [0, `MAX_MARGIN`] (NaN is not)."""
    return 0.0 <= value <= MAX_MARGIN


def checked_threshold(value: object, name: str) -> float:
    """`value` as a threshold (a real number in `THRESHOLD_RANGE`, not a bool or a string);
    ValueError naming `name` otherwise."""
    if isinstance(value, bool) or not isinstance(value, numbers.Real):
        raise ValueError(f"{name} must be a number in [{THRESHOLD_RANGE[0]:g}, "
                         f"{THRESHOLD_RANGE[1]:g}], got {type(value).__name__} {value!r}")
    problem = threshold_problem(float(value), name)
    if problem:
        raise ValueError(problem)
    return float(value)
