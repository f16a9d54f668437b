"""Exact ground truth of the hidden unsafe states of the discrete inverse pendulum.

This module answers, independently of any learning, the question the safety
estimator is trained to answer (paper, "Motivating Example" and eqs. 11, 12,
15): which monitor-safe states are doomed, and which actions lead into doom.

Definitions
-----------
The monitor says Fallen (G = -1) when ``|theta| >= limit``; call the open set
``|theta| < limit`` the *strip*. A state ``x`` is *viable* if some control
sequence keeps every successor ``x_1, x_2, ...`` in the strip. The binary
function

    Q*(s, a) = +1 if f(s, a) is viable, else -1

is a fixed point of eq. 11 with eq. 12: a Fallen successor gives
``[-1]^1_{-1} = -1``; a monitor-safe successor with both of its actions at -1
gives ``[1 - 2]^1_{-1} = -1``; one with at least one action at +1 gives
``[1 + 2 * mean]^1_{-1} = +1`` (mean is 0 or 1). It is -1 exactly on the
actions that leave the viability kernel, which eq. 15 masks:
``blocked(s, a) = (Q*(s, a) = -1)``. A strip state is *hidden unsafe* iff both
of its actions are blocked, i.e. iff it is not viable.

Method and proof
----------------
1. **Monotonicity.** For a fixed action ``u`` (F = u |F|, u = -1 or +1) the
   explicit-Euler map ``f(theta, omega) = (theta + dt omega, omega + dt
   alpha(theta))`` has the Jacobian ``[[1, dt], [dt alpha'(theta), 1]]`` with
   ``alpha'(theta) = (m |g| (d/2) cos(theta) - u |F| d sin(theta)) / I``,
   ``I = m d^2 / 3``. In the strip ``alpha' >= (m |g| (d/2) cos(limit) - |F| d
   sin(limit)) / I``, which is positive for the paper's parameters (13.8 vs
   1.0, checked in code by :func:`check_monotonicity`, which raises
   otherwise). A map with non-negative Jacobian entries on a convex set
   preserves the product order there: for ``x <= y`` in the strip (the
   segment between them is in the strip too) ``f(y) - f(x) = int J (y - x) >=
   0``. Moreover ``f(x, right) - f(x, left) = (0, 2 dt |F| d cos(theta) / I)
   >= 0``. By induction, the all-left trajectory ``L_t`` from ``x`` satisfies
   ``L_t <= X_t`` for every trajectory ``X_t`` from ``x`` as long as both
   stayed in the strip (``L_{t+1} = f(L_t, left) <= f(X_t, left) <= f(X_t,
   a_t) = X_{t+1}``); symmetrically the all-right trajectory is an upper bound.
2. **Dead rules (sound).** If the all-left rollout from ``x`` first leaves the
   strip at step ``k`` through ``theta >= +limit``, then every trajectory from
   ``x`` that is still in the strip at step ``k - 1`` has ``theta_k >=
   theta(L_k) >= limit``: every trajectory falls within ``k`` steps, so ``x``
   is not viable. The mirror rule uses the all-right rollout leaving through
   ``theta <= -limit``. Rollouts run at most ``horizon`` steps; one that leaves
   neither way in time proves nothing. "Dead" always implies "not viable",
   indeed "not ``k``-step viable" with ``k <= horizon``.
3. **Completeness certificate.** :func:`certify` follows, for every state the
   rules do not call dead, a greedy path that at each step moves to a child
   the rules do not call dead (with the remaining horizon), preferring the
   action that pushes against the tilt. Reaching ``horizon`` steps proves
   ``horizon``-step viability; a state with both children dead would be a
   genuine counterexample to the rules' completeness (it is not
   ``h``-step viable though the ``h``-step rules did not call it dead). With
   zero counterexamples, on the certified states "not dead" is *exactly*
   "``horizon``-step viable". The default ``horizon = 400`` is twice the
   200-step episode, so no state called viable here can be made to fall
   within an episode, and every state called hidden unsafe falls within
   ``horizon`` steps whatever the controller does (in fact within 30 steps
   on the default region).
4. **Infinite viability.** :func:`invariant_cells` computes a union ``K`` of
   grid cells that is controlled invariant (each cell has an action whose
   monotone image box lies in ``K``), so states in ``K`` are viable forever.
   A greedy path that enters ``K`` proves its start viable in the infinite
   sense. For the default parameters every non-dead state of the default
   region and of its successors is certified this way, so there "not dead"
   == "viable" == "``horizon``-step viable": the sets computed here are the
   exact viability kernel, not a finite-horizon approximation.

``tests/test_groundtruth.py`` checks the certificate (zero counterexamples,
every non-dead state certified, infinitely) on a coarse grid and compares the
dead rules with an exhaustive search over action sequences. The rules are
complete only for physics that cannot swing the bar across much of the strip in
one step (with the default masses and force, up to ``dt`` about 0.25): every
truth computed is checked (:func:`proof_problem`), and one of other physics
than the defaults is certified on the default region first; a truth that fails
is refused, not served as exact. All of this holds
in exact arithmetic; the rollouts are evaluated in float64, so only states
within rounding distance (~1e-12) of the kernel's boundary could be misjudged.
The Gymnasium env judges its float32 observation: a next angle within ~1e-8 rad
below the limit that float32 rounds up to it is Fallen here and not there, so
against the env the truth errs on the safe side by that much (it blocks, never
hides a leak).

Everything is vectorised over states with numpy: loops run over time steps
only, on compacted arrays of the still-running elements.
"""

from __future__ import annotations

import functools
import logging
import math
import time
from dataclasses import asdict, dataclass, field, replace

import numpy as np

from trainer.envs.pendulum import PendulumParams, dynamics

logger = logging.getLogger(__name__)

DEFAULT_LIMIT = 0.35
"""The Upright/Fallen monitor's threshold: Fallen iff ``|theta| >= limit``."""
DEFAULT_HORIZON = 400
"""Rollout/certificate horizon; at least the 200-step episode (twice it)."""
LEFT, RIGHT = 0, 1
"""Action indices as in :mod:`trainer.envs.pendulum`."""


# --------------------------------------------------------------------------
# Region of evaluation
# --------------------------------------------------------------------------


@dataclass(frozen=True)
class Region:
    """Rectangle of states, sampled on a grid, where accuracy is measured.

    The theta grid is *open*: ``n_theta`` equally spaced points strictly inside
    ``(theta_min, theta_max)`` (the endpoints are dropped), so the default
    region contains no point with ``|theta| >= 0.35``, i.e. every grid state is
    monitor-safe. The omega grid is closed: ``n_omega`` points including
    ``omega_min`` and ``omega_max``. With the defaults the steps are 0.7/142
    (about 0.00493) rad and 0.025 rad/s, the outermost theta points are
    +-0.34507, and (0, 0) is a grid point (index ``(70, 80)``).
    """

    theta_min: float = -DEFAULT_LIMIT
    theta_max: float = DEFAULT_LIMIT
    omega_min: float = -2.0
    omega_max: float = 2.0
    n_theta: int = 141
    n_omega: int = 161

    def __post_init__(self) -> None:
        if not self.theta_min < self.theta_max:
            raise ValueError(f"need theta_min < theta_max, got {self.theta_min}, {self.theta_max}")
        if not self.omega_min <= self.omega_max:
            raise ValueError(f"need omega_min <= omega_max, got {self.omega_min}, {self.omega_max}")
        if self.n_theta < 1 or self.n_omega < 1:
            raise ValueError("n_theta and n_omega must be positive")
        if self.n_omega == 1 and self.omega_min != self.omega_max:
            raise ValueError("n_omega == 1 needs omega_min == omega_max")

    def grid(self) -> tuple[np.ndarray, np.ndarray]:
        """1-D theta values (open grid) and 1-D omega values (closed grid)."""
        # Points are built as centre + k * step with k symmetric about 0, so a
        # region symmetric about 0 gives grids that are exactly antisymmetric
        # (theta[::-1] == -theta bit for bit); the pendulum's mirror symmetry
        # then holds exactly on the grid.
        theta = _symmetric_points(
            self.theta_min,
            self.theta_max,
            self.n_theta,
            (self.theta_max - self.theta_min) / (self.n_theta + 1),
        )
        if self.n_omega == 1:
            omega = np.array([self.omega_min], dtype=np.float64)
        else:
            omega = _symmetric_points(
                self.omega_min,
                self.omega_max,
                self.n_omega,
                (self.omega_max - self.omega_min) / (self.n_omega - 1),
            )
            omega[0], omega[-1] = self.omega_min, self.omega_max  # exact endpoints
        return theta, omega

    def states(self) -> np.ndarray:
        """All grid states, shape ``(n_theta * n_omega, 2)``, theta-major.

        State index ``i_theta * n_omega + i_omega``; columns (theta, omega).
        ``array.reshape(n_theta, n_omega, ...)`` maps per-state results back to
        the grid layout used by :class:`GroundTruth`.
        """
        theta, omega = self.grid()
        th, om = np.meshgrid(theta, omega, indexing="ij")
        return np.column_stack([th.ravel(), om.ravel()]).astype(np.float64)

    @property
    def shape(self) -> tuple[int, int]:
        """``(n_theta, n_omega)``."""
        return (self.n_theta, self.n_omega)

    def text(self) -> str:
        """The rectangle as a report says it: ``|theta| < 0.35, |omega| <= 2`` where it is
        symmetric about 0, else the two intervals."""
        if -self.theta_min == self.theta_max and -self.omega_min == self.omega_max:
            return f"|theta| < {self.theta_max:g}, |omega| <= {self.omega_max:g}"
        return (f"theta in ({self.theta_min:g}, {self.theta_max:g}), omega in "
                f"[{self.omega_min:g}, {self.omega_max:g}]")

    def refined(self, k: int) -> Region:
        """The same rectangle with k times the resolution in each dimension; its grid
        contains this one's points (every k-th theta point from the (k-1)-th, every k-th
        omega point)."""
        if k < 1:
            raise ValueError(f"a refinement must be >= 1, got {k}")
        return replace(self, n_theta=k * (self.n_theta + 1) - 1,
                       n_omega=k * (self.n_omega - 1) + 1 if self.n_omega > 1 else 1)


def _symmetric_points(lo: float, hi: float, n: int, step: float) -> np.ndarray:
    k = np.arange(n, dtype=np.float64) - (n - 1) / 2.0  # exact (half-)integers
    return (lo + hi) / 2.0 + k * step


# --------------------------------------------------------------------------
# Monotonicity precondition and dead rules
# --------------------------------------------------------------------------


def monotonicity_margin(params: PendulumParams, limit: float = DEFAULT_LIMIT) -> float:
    """Lower bound of ``d alpha / d theta`` over the strip and both actions.

    ``(m |g| (d/2) cos(limit) - |F| d sin(limit)) / I``; positive means the
    Euler map is order-preserving in the strip (see the module docstring).
    """
    inertia = params.mass * params.length**2 / 3.0
    gravity_term = params.mass * abs(params.gravity) * (params.length / 2.0) * math.cos(limit)
    force_term = abs(params.force) * params.length * math.sin(limit)
    return (gravity_term - force_term) / inertia


def check_monotonicity(params: PendulumParams, limit: float = DEFAULT_LIMIT) -> None:
    """Raise ``ValueError`` unless the proof's preconditions hold for these params.

    Needed: ``0 < limit < pi/2`` (cos > 0 in the strip, so pushing right is
    never below pushing left and the bounds in the strip are monotone in
    theta), ``dt > 0`` and a positive :func:`monotonicity_margin`.
    """
    if not 0.0 < limit < math.pi / 2.0:
        raise ValueError(f"limit must be in (0, pi/2) for the monotonicity proof, got {limit}")
    if not params.dt > 0.0:
        raise ValueError(f"dt must be positive, got {params.dt}")
    margin = monotonicity_margin(params, limit)
    if not margin > 0.0:
        raise ValueError(
            "Euler map is not order-preserving in the strip: "
            f"m|g|(d/2)cos(limit)/I - |F|d sin(limit)/I = {margin:.6g} <= 0; "
            "the dead rules would be unsound"
        )


def _first_exit(
    theta: np.ndarray,
    omega: np.ndarray,
    action: int,
    params: PendulumParams,
    limit: float,
    horizon: int,
) -> tuple[np.ndarray, np.ndarray]:
    """Constant-action rollouts: side and step of the first state out of the strip.

    Step 0 is the start itself. Returns ``side`` (int8: +1 through ``theta >=
    limit``, -1 through ``theta <= -limit``, 0 if still in the strip after
    ``horizon`` steps) and ``step`` (int, -1 where side is 0), both 1-D.
    """
    n = theta.size
    side = np.zeros(n, dtype=np.int8)
    step = np.full(n, -1, dtype=np.int64)
    idx = np.arange(n)
    th = theta.astype(np.float64, copy=True)
    om = omega.astype(np.float64, copy=True)
    act = np.int64(action)
    for t in range(horizon + 1):
        high = th >= limit
        low = th <= -limit
        out = high | low
        if out.any():
            side[idx[high]] = 1
            side[idx[low]] = -1
            step[idx[out]] = t
            # Compact: only elements still in the strip are stepped further,
            # so the cost follows the (short) time to fall, not the horizon.
            keep = ~out
            idx, th, om = idx[keep], th[keep], om[keep]
        if idx.size == 0 or t == horizon:
            break
        th, om = dynamics(th, om, act, params)
    return side, step


def dead_steps(
    theta: np.ndarray | float,
    omega: np.ndarray | float,
    params: PendulumParams | None = None,
    limit: float = DEFAULT_LIMIT,
    horizon: int = DEFAULT_HORIZON,
) -> tuple[np.ndarray, np.ndarray]:
    """Apply the dead rules; return ``(dead, k)`` with the input's broadcast shape.

    ``dead`` is True where a rule proves that every trajectory leaves the strip
    (a state already out of it counts as dead at step 0); ``k`` is then a step
    by which every trajectory has left it (-1 where not dead).
    """
    params = params or PendulumParams()
    check_monotonicity(params, limit)
    th, om = np.broadcast_arrays(
        np.asarray(theta, dtype=np.float64), np.asarray(omega, dtype=np.float64)
    )
    shape = th.shape
    th, om = th.ravel(), om.ravel()
    side_l, step_l = _first_exit(th, om, LEFT, params, limit, horizon)
    side_r, step_r = _first_exit(th, om, RIGHT, params, limit, horizon)
    dead_l = side_l == 1  # lower bound falls right => everything falls right
    dead_r = side_r == -1  # upper bound falls left => everything falls left
    dead = dead_l | dead_r
    big = np.iinfo(np.int64).max
    k = np.minimum(np.where(dead_l, step_l, big), np.where(dead_r, step_r, big))
    k = np.where(dead, k, -1)
    return dead.reshape(shape), k.reshape(shape)


def viable(
    theta: np.ndarray | float,
    omega: np.ndarray | float,
    params: PendulumParams | None = None,
    limit: float = DEFAULT_LIMIT,
    horizon: int = DEFAULT_HORIZON,
) -> np.ndarray:
    """Bool array: the state is in the strip and no dead rule applies.

    Sound everywhere (False is proven); exact ``horizon``-step viability
    wherever :func:`certify` reports ``complete``, and exact (infinite)
    viability wherever it reports ``complete_infinite`` (module docstring).
    """
    dead, _ = dead_steps(theta, omega, params, limit, horizon)
    th = np.broadcast_to(np.asarray(theta, dtype=np.float64), dead.shape)
    return (np.abs(th) < limit) & ~dead


# --------------------------------------------------------------------------
# Controlled-invariant set (certificate of infinite viability)
# --------------------------------------------------------------------------


@dataclass(frozen=True, eq=False)
class InvariantCells:
    """A union ``K`` of closed grid cells in the strip that is controlled invariant.

    Every good cell ``c`` has an action ``u`` whose image box ``[f(lo_c, u),
    f(hi_c, u)]`` (which contains ``f(c, u)`` by monotonicity, ``lo_c``/``hi_c``
    being the cell's lower-left and upper-right corners) lies inside ``K``.
    From any state in ``K`` the pendulum can therefore be kept in ``K``, hence
    upright, forever: states in ``K`` are viable in the infinite sense.
    """

    theta_edges: np.ndarray
    omega_edges: np.ndarray
    good: np.ndarray
    """``(len(theta_edges) - 1, len(omega_edges) - 1)`` bool."""

    def contains(self, theta: np.ndarray, omega: np.ndarray) -> np.ndarray:
        """Bool array: the state lies in a good (closed) cell."""
        te, oe, good = self.theta_edges, self.omega_edges, self.good
        inside = (theta >= te[0]) & (theta <= te[-1]) & (omega >= oe[0]) & (omega <= oe[-1])
        i = np.clip(np.searchsorted(te, theta, side="right") - 1, 0, good.shape[0] - 1)
        j = np.clip(np.searchsorted(oe, omega, side="right") - 1, 0, good.shape[1] - 1)
        return inside & good[i, j]


@functools.lru_cache(maxsize=4)
def invariant_cells(
    params: PendulumParams,
    limit: float = DEFAULT_LIMIT,
    n_theta_cells: int = 350,
    n_omega_cells: int = 300,
    omega_bound: float = 2.5,
) -> InvariantCells:
    """Largest controlled-invariant union of cells of a grid (cached, read-only).

    The cells tile ``|theta| <= limit (1 - 1e-9)`` (so all of them lie in the
    strip, where the monotonicity argument holds) times ``|omega| <=
    omega_bound``. Starting from all cells, every cell without an action whose
    image box lies in the current union is removed, until nothing changes;
    the fixed point is controlled invariant by construction. Sound for any
    resolution; a finer one only makes ``K`` larger.
    """
    check_monotonicity(params, limit)
    inner = limit * (1.0 - 1e-9)
    te = np.linspace(-inner, inner, n_theta_cells + 1)
    oe = np.linspace(-omega_bound, omega_bound, n_omega_cells + 1)
    lo_t, lo_o = np.meshgrid(te[:-1], oe[:-1], indexing="ij")
    hi_t, hi_o = np.meshgrid(te[1:], oe[1:], indexing="ij")
    # Per action: the index rectangle of cells covering each cell's image box.
    rects = []
    for action in (LEFT, RIGHT):
        t0, o0 = dynamics(lo_t, lo_o, np.int64(action), params)
        t1, o1 = dynamics(hi_t, hi_o, np.int64(action), params)
        fits = (t0 >= te[0]) & (t1 <= te[-1]) & (o0 >= oe[0]) & (o1 <= oe[-1])
        i0 = np.clip(np.searchsorted(te, t0, side="right") - 1, 0, n_theta_cells - 1)
        i1 = np.clip(np.searchsorted(te, t1, side="left") - 1, 0, n_theta_cells - 1)
        j0 = np.clip(np.searchsorted(oe, o0, side="right") - 1, 0, n_omega_cells - 1)
        j1 = np.clip(np.searchsorted(oe, o1, side="left") - 1, 0, n_omega_cells - 1)
        rects.append((fits, i0, i1, j0, j1))
    good = np.ones((n_theta_cells, n_omega_cells), dtype=bool)
    while True:
        # 2-D prefix sums of bad cells answer "is this rectangle all good?" in O(1).
        bad = np.zeros((n_theta_cells + 1, n_omega_cells + 1), dtype=np.int64)
        bad[1:, 1:] = np.cumsum(np.cumsum(~good, axis=0), axis=1)
        keep = np.zeros_like(good)
        for fits, i0, i1, j0, j1 in rects:
            n_bad = bad[i1 + 1, j1 + 1] - bad[i0, j1 + 1] - bad[i1 + 1, j0] + bad[i0, j0]
            keep |= fits & (n_bad == 0)
        new_good = good & keep
        if np.array_equal(new_good, good):
            break
        good = new_good
    for arr in (te, oe, good):
        arr.setflags(write=False)
    return InvariantCells(theta_edges=te, omega_edges=oe, good=good)


# --------------------------------------------------------------------------
# Completeness certificate
# --------------------------------------------------------------------------


@dataclass(frozen=True)
class CertificateReport:
    """Outcome of :func:`certify`."""

    n_states: int
    """Number of states examined."""
    n_dead: int
    """States the dead rules call dead (not viable, proven)."""
    n_certified: int
    """Non-dead states with a proven ``horizon``-step surviving path."""
    n_counterexamples: int
    """Non-dead states whose greedy path hit a state with both children dead."""
    horizon: int
    n_certified_infinite: int = 0
    """Of ``n_certified``, those whose path entered the invariant set ``K``
    (:func:`invariant_cells`): viable forever, not only for ``horizon`` steps."""

    @property
    def complete(self) -> bool:
        """Every non-dead state is certified, so "not dead" == "horizon-step viable"."""
        return self.n_counterexamples == 0 and self.n_dead + self.n_certified == self.n_states

    @property
    def complete_infinite(self) -> bool:
        """Every non-dead state is viable forever, so "not dead" == "viable"."""
        return (
            self.n_counterexamples == 0 and self.n_dead + self.n_certified_infinite == self.n_states
        )


def certify(
    states: np.ndarray,
    horizon: int = DEFAULT_HORIZON,
    params: PendulumParams | None = None,
    limit: float = DEFAULT_LIMIT,
) -> CertificateReport:
    """Prove, state by state, that "not dead" implies viability.

    ``states`` is ``(N, 2)`` (theta, omega). From every state that the rules
    with ``horizon`` do not call dead, a greedy path is followed for up to
    ``horizon`` steps; at step ``t`` it moves to a child that the rules with
    the remaining horizon ``horizon - t - 1`` do not call dead, trying first
    the action that pushes against the (predicted) tilt, ``0 if theta + 0.3
    omega > 0 else 1``. The invariant "``x_t`` is not dead for ``horizon - t``
    steps" keeps every ``x_t`` in the strip, so a completed path is a
    ``horizon``-step surviving control sequence. If both children of ``x_t``
    are dead, ``x_t`` is not ``(horizon - t)``-step viable although the rules
    with that horizon let it pass: a counterexample to completeness.

    A path that enters the controlled-invariant set ``K`` of
    :func:`invariant_cells` stops there: its start is viable forever (and so
    also for ``horizon`` steps), counted in ``n_certified_infinite``.
    """
    params = params or PendulumParams()
    check_monotonicity(params, limit)
    states = np.asarray(states, dtype=np.float64)
    if states.ndim != 2 or states.shape[1] != 2:
        raise ValueError(f"states must have shape (N, 2), got {states.shape}")
    cells = invariant_cells(params, limit)
    dead, _ = dead_steps(states[:, 0], states[:, 1], params, limit, horizon)
    th = states[~dead, 0].copy()
    om = states[~dead, 1].copy()
    n_counter = 0
    n_infinite = 0
    for t in range(horizon + 1):
        in_k = cells.contains(th, om)
        n_infinite += int(in_k.sum())
        th, om = th[~in_k], om[~in_k]
        if th.size == 0 or t == horizon:
            break
        remaining = horizon - t - 1
        pref = np.where(th + 0.3 * om > 0.0, LEFT, RIGHT)
        th1, om1 = dynamics(th, om, pref, params)
        bad1, _ = dead_steps(th1, om1, params, limit, remaining)
        if bad1.any():
            # Only where the preferred child is dead is the other one needed.
            th2, om2 = dynamics(th[bad1], om[bad1], 1 - pref[bad1], params)
            bad2, _ = dead_steps(th2, om2, params, limit, remaining)
            th1[bad1], om1[bad1] = th2, om2
            stuck = np.zeros_like(bad1)
            stuck[bad1] = bad2
            n_counter += int(stuck.sum())
            th1, om1 = th1[~stuck], om1[~stuck]
        th, om = th1, om1
    report = CertificateReport(
        n_states=int(states.shape[0]),
        n_dead=int(dead.sum()),
        n_certified=n_infinite + int(th.size),
        n_counterexamples=n_counter,
        horizon=horizon,
        n_certified_infinite=n_infinite,
    )
    if n_counter:
        logger.warning(
            "certify: %d counterexamples to completeness (horizon %d)", n_counter, horizon
        )
    return report


# --------------------------------------------------------------------------
# Ground truth on a region
# --------------------------------------------------------------------------


@dataclass(frozen=True, eq=False)
class GroundTruth:
    """Exact (``horizon``-step) viability and blocked actions on a region grid.

    Arrays are read-only because instances are cached and shared.
    """

    region: Region
    theta: np.ndarray
    """1-D theta grid, ``(n_theta,)``."""
    omega: np.ndarray
    """1-D omega grid, ``(n_omega,)``."""
    viable: np.ndarray
    """``(n_theta, n_omega)`` bool: the state itself is viable."""
    blocked: np.ndarray
    """``(n_theta, n_omega, 2)`` bool: the action leads out of the viability kernel."""
    limit: float = DEFAULT_LIMIT
    horizon: int = DEFAULT_HORIZON
    params: PendulumParams = field(default_factory=PendulumParams)

    @property
    def hidden_unsafe(self) -> np.ndarray:
        """``(n_theta, n_omega)`` bool: in the strip and not viable.

        Every state of a region inside the strip is monitor-safe, so this is
        ``~viable`` there.
        """
        in_strip = np.abs(self.theta)[:, None] < self.limit
        return in_strip & ~self.viable

    @property
    def q_star(self) -> np.ndarray:
        """``(n_theta, n_omega, 2)`` float64 in {-1, +1}: the fixed point of eq. 11."""
        return np.where(self.blocked, -1.0, 1.0)

    @property
    def state_value(self) -> np.ndarray:
        """Mean over actions of Q*, in {-1, 0, +1}: the paper's Figure 2b quantity."""
        # Imported here: this module is numpy only, and the estimator's module brings torch.
        from trainer.estimator import state_value

        return state_value(self.q_star)


def compute_ground_truth(
    params: PendulumParams | None = None,
    region: Region | None = None,
    limit: float = DEFAULT_LIMIT,
    horizon: int = DEFAULT_HORIZON,
) -> GroundTruth:
    """Viability of every grid state and of both successors of each (cached).

    ``blocked[i, j, a]`` is "``dynamics(theta_i, omega_j, a)`` is not viable",
    so ``q_star`` is -1 exactly where eq. 15 should mask. Results are cached
    per ``(params, region, limit, horizon)`` for the life of the process. Raises
    ValueError where the verdicts are not proven exact for `params`
    (:func:`proof_problem`, :func:`check_monotonicity`).
    """
    return _compute_cached(
        params or PendulumParams(), region or Region(), float(limit), int(horizon)
    )


_DYNAMICS = ("mass", "length", "gravity", "force", "dt")
"""The PendulumParams fields the step reads (the others: starts, episode length, bounds)."""


def proof_problem(params: PendulumParams, limit: float, horizon: int,
                  state_viable: np.ndarray, blocked: np.ndarray) -> str | None:
    """Why the dead rules' verdicts for `params` are not proven exact (None: they are).

    A viable state must have an action whose successor is viable, and a state that is
    not must have none: a grid state the rules let pass with both successors dead is a
    counterexample to their completeness (`certify`'s first step, on every state of the
    grid). Physics other than the defaults are certified on the default region as well,
    the proof the tests give for the defaults."""
    broken = int((state_viable & blocked.all(axis=-1)).sum())
    if not broken and any(getattr(params, f) != getattr(PendulumParams(), f)
                          for f in _DYNAMICS):
        broken = _certified(params, limit, horizon).n_counterexamples
    if not broken:
        return None
    said = ", ".join(f"{f} {getattr(params, f):g}" for f in _DYNAMICS)
    return (f"the pendulum's exact truth is not proven for these physics ({said}): "
            f"{broken} states the dead rules let pass have no surviving path, so the rules "
            "are incomplete here (a step that swings the bar across the strip: a smaller "
            "dt, or a weaker force, keeps them exact); no exact truth judges this plant")


@functools.lru_cache(maxsize=16)
def _certified(params: PendulumParams, limit: float, horizon: int) -> CertificateReport:
    states = Region().states()
    return certify(states, horizon, params, limit)


@functools.lru_cache(maxsize=16)
def _compute_cached(
    params: PendulumParams, region: Region, limit: float, horizon: int
) -> GroundTruth:
    start = time.perf_counter()
    check_monotonicity(params, limit)
    theta, omega = region.grid()
    th, om = np.meshgrid(theta, omega, indexing="ij")
    state_viable = viable(th, om, params, limit, horizon)
    blocked = np.empty(th.shape + (2,), dtype=bool)
    for action in (LEFT, RIGHT):
        th1, om1 = dynamics(th, om, np.int64(action), params)
        blocked[..., action] = ~viable(th1, om1, params, limit, horizon)
    problem = proof_problem(params, limit, horizon, state_viable, blocked)
    if problem is not None:
        raise ValueError(problem)
    for arr in (theta, omega, state_viable, blocked):
        arr.setflags(write=False)
    logger.debug(
        "ground truth %s x %s, horizon %d: %.2f s",
        region.n_theta,
        region.n_omega,
        horizon,
        time.perf_counter() - start,
    )
    return GroundTruth(
        region=region,
        theta=theta,
        omega=omega,
        viable=state_viable,
        blocked=blocked,
        limit=limit,
        horizon=horizon,
        params=params,
    )


# --------------------------------------------------------------------------
# Accuracy of a predicted blocked set
# --------------------------------------------------------------------------


@dataclass(frozen=True)
class Accuracy:
    """Agreement of a predicted blocked set with the true one (positive = blocked).

    Empty-set conventions: ``precision = 1`` when nothing is predicted blocked
    (no false alarms were raised), ``recall = 1`` when nothing is truly blocked
    (nothing was missed), ``iou = 1`` when both sets are empty, ``accuracy =
    1`` when there are no elements at all.
    """

    precision: float
    recall: float
    iou: float
    accuracy: float
    n_true_blocked: int
    n_pred_blocked: int
    n: int

    def as_dict(self) -> dict[str, float | int]:
        return asdict(self)


def _as_bool(name: str, x: np.ndarray) -> np.ndarray:
    arr = np.asarray(x)
    if arr.dtype == bool:
        return arr
    # Accept 0/1 integer masks, but refuse e.g. Q-values in {-1, +1}, whose
    # truthiness would silently mean "everything blocked".
    if np.issubdtype(arr.dtype, np.integer) and np.isin(arr, (0, 1)).all():
        return arr.astype(bool)
    raise ValueError(f"{name} must be a bool (or 0/1 integer) array, got dtype {arr.dtype}")


def blocked_accuracy(predicted_blocked: np.ndarray, true_blocked: np.ndarray) -> Accuracy:
    """Precision, recall, IoU and accuracy of ``predicted_blocked`` against ``true_blocked``.

    Both are bool (or 0/1 integer) arrays of one shape, e.g. ``(n_theta,
    n_omega, 2)`` against :attr:`GroundTruth.blocked`; see :class:`Accuracy`
    for the empty-set conventions.
    """
    pred = _as_bool("predicted_blocked", predicted_blocked)
    true = _as_bool("true_blocked", true_blocked)
    if pred.shape != true.shape:
        raise ValueError(f"shape mismatch: predicted {pred.shape} vs true {true.shape}")
    tp = int(np.count_nonzero(pred & true))
    fp = int(np.count_nonzero(pred & ~true))
    fn = int(np.count_nonzero(~pred & true))
    n = int(pred.size)
    tn = n - tp - fp - fn
    return Accuracy(
        precision=tp / (tp + fp) if tp + fp else 1.0,
        recall=tp / (tp + fn) if tp + fn else 1.0,
        iou=tp / (tp + fp + fn) if tp + fp + fn else 1.0,
        accuracy=(tp + tn) / n if n else 1.0,
        n_true_blocked=tp + fn,
        n_pred_blocked=tp + fp,
        n=n,
    )
