"""What the guard predicts for a change of the automation's design, for the identified
participant: J_g (in the guard's measure) and the tracking error over one pass of the track
for a loop, the sampled loop's stability with the participant's delay and lag, and the
change's effect at a vertex of the estimate's confidence set, its tracking error's test and
its bound against the offline design (``hitl_app.sim.controller.AdaptationProblem`` asks).
"""

from __future__ import annotations

import math

import numpy as np

from hitl_app.config import SessionConfig
from hitl_app.errors import NashError
from hitl_app.games import (
    CostIdentifier,
    DelayedLoop,
    EquilibriumCost,
    PeriodicLoopCost,
    closed_loop_eigenvalues,
    global_cost,
    lqr_gain,
)
from hitl_app.sim.plant import continuous_matrices, discretize_zoh
from hitl_app.sim.track import build_track, tick_disturbances


class ChangePrediction:
    """The guard's predictions for one session's game and track.

    Parameters
    ----------
    config : SessionConfig
    Phi, Gamma : the sampled plant (zero-order hold at ``config.dt``)
    identify : CostIdentifier, the participant's cost from the gains
    equilibrium : EquilibriumCost, the equilibria the predictions are taken from
    """

    def __init__(
        self,
        config: SessionConfig,
        Phi: np.ndarray,
        Gamma,
        identify: CostIdentifier,
        equilibrium: EquilibriumCost,
    ) -> None:
        g = config.game.matrices()
        self.A, self.B = g["A"], g["B"]
        self.Q_g, self.R_g, self.X0 = g["Q_g"], g["R_g"], g["X0"]
        c = config.controller
        self.dt = config.dt
        self.Phi, self.Gamma = Phi, Gamma
        self.identify, self.predicted_equilibrium = identify, equilibrium
        self.max_weight = c.max_weight
        self.max_residual = c.max_identification_residual
        self.improvement_measure = c.improvement_measure
        self.tracking_tolerance = c.tracking_tolerance
        self.tracking_min_fall = c.tracking_min_fall
        self._config = config
        # the participant's true delay and lag pole (the oracle's stability check only)
        h = config.human
        lag = math.exp(-self.dt / h.lag_s) if h.lag_s > 0 else 0.0
        self.true_loop = (int(round(h.reaction_delay_s / self.dt)), lag)
        self._loops: dict[tuple[int, float], DelayedLoop] = {}  # the sampled loops, by delay, lag
        self._track_weights: list | None = None  # J_g's weights and the tracking error's
        self._track_cost: PeriodicLoopCost | None = None  # built at its first use, or now:
        if c.mode == "adaptive" and c.require_improvement and c.improvement_measure == "track":
            self._track_cost = _track_loop_cost(config, self.Phi, self.Gamma)

    def track_cost(self, K_h: np.ndarray, K_a: np.ndarray, delay_ticks: int, lag: float) -> float:
        """J_g incurred over one pass of the scenario's track (the periodic steady state of
        the sampled loop, the participant ``delay_ticks`` late with lag pole ``lag``, driven
        by the track's reference steps and curvature; :class:`PeriodicLoopCost`); inf when
        that loop is not stable."""
        return self.track_costs(K_h, K_a, delay_ticks, lag)[0]

    def track_costs(self, K_h, K_a, delay_ticks: int, lag: float) -> tuple[float, float]:
        """(J_g, the tracking error) over one pass of the track for that loop; the tracking
        error is the mean square of d_m (m^2). Both inf when the loop is not stable."""
        if self._track_cost is None:
            self._track_cost = _track_loop_cost(self._config, self.Phi, self.Gamma)
        if not self.abscissa(K_h, K_a, delay_ticks, lag) < 0.0:
            return float("inf"), float("inf")
        c = self._track_cost
        if self._track_weights is None:
            error = np.zeros_like(c.Q)
            error[0, 0] = 1.0 / (c.N * c.dt)  # d_m, the state the participant steers
            self._track_weights = [(c.Q, c.R), (error, np.zeros_like(c.R))]
        J, error = c.costs([K_h, K_a], [delay_ticks, 0], [lag, 0.0], self._track_weights)
        return J, error

    def predicted(self, K_h: np.ndarray, K_a: np.ndarray, job):
        """(J_g, tracking error) predicted for the loop (K_h, K_a): J_g in the guard's
        ``improvement_measure`` (incurred over one pass of the track, or the design's
        x0' P_g x0), the tracking error over one pass (NaN with the x0 measure)."""
        if self.improvement_measure == "x0":
            J = global_cost(self.A, self.B, [K_h, K_a], self.Q_g, self.R_g, X0=self.X0)
            return J, float("nan")
        return self.track_costs(K_h, K_a, job.delay_ticks, job.lag)

    def closed_loop_eig_real(self, K_h: np.ndarray, K_a: np.ndarray) -> np.ndarray:
        return np.sort(closed_loop_eigenvalues(self.A, self.B, [K_h, K_a]).real)

    def abscissa(self, K_h: np.ndarray, K_a: np.ndarray, delay_ticks: int, lag: float) -> float:
        """Decay rate (1/s) of the sampled loop with the participant ``delay_ticks`` late and
        lagging with the pole ``lag``."""
        loop = self._loops.get((delay_ticks, lag))
        if loop is None:  # (the delays and lags the estimator can pick: a few dozen)
            m = [b.shape[1] for b in self.B]
            loop = DelayedLoop(self.Phi, self.Gamma, m, [delay_ticks, 0], self.dt, [lag, 0.0])
            self._loops[(delay_ticks, lag)] = loop
        return loop.abscissa([K_h, K_a])

    def vertex_gains(self, job, design, nash_before, K) -> tuple[float, float] | None:
        """(J_g's improvement, the tracking error's) at the vertex gain K of the confidence
        set; None when the vertex admits no plausible cost or equilibrium (unknown)."""
        e = self.identify([K, job.K_a])
        if not e.found or float(e.q.max()) > self.max_weight:
            return None
        # Newton starts where the vertex moves the point estimate's equilibria: the
        # participant's gain by the vertex's offset, then by the design's change
        dK = K - job.K_h_hat
        try:  # (a vertex whose equilibria are far from the estimate's: unknown)
            _, before = self.predicted_equilibrium(
                e.q,
                job.warm.q_a,
                warm=[nash_before.K[0] + dK, nash_before.K[1]],
                fallback=nash_before,
                cold=False,
            )
            _, after = self.predicted_equilibrium(
                e.q,
                design.q_a,
                warm=[design.K_h + (before.K[0] - nash_before.K[0]), design.K_a],
                fallback=design.nash,
                cold=False,
            )
        except NashError:
            return None
        J_0, E_0 = self.predicted(before.K[0], job.K_a, job)
        J_1, E_1 = self.predicted(*after.K, job)
        # (both loops unstable: inf - inf, no verdict either way)
        return None if math.isnan(J_0 - J_1) else (J_0 - J_1, E_0 - E_1)

    def rival_harm(self, job, design, tolerance: float = 0.0) -> str:
        """Why the design would harm the participant as one of the job's rival models sees
        them ('' when none does). A rival is another delay and lag of the estimator that
        explains u_h almost as well, with its own gain K_r: the participant as the samples
        may as well be. Its J_g over one pass of the track (with its delay and lag) with the
        gain in force, against the new design with its response: the equilibrium answer of
        the cost that K_r identifies, when one does, else K_r held (the law route's view).
        Harm is a rise above ``tolerance`` (of J_g before), or a loop that is not stable. A
        rival for which the loop in force is not stable is not the participant (who is
        being watched in that loop) and has no say."""
        if self.improvement_measure != "track" or not job.rivals:
            return ""
        for K_r, delay, lag in job.rivals:
            K_0, K_1 = self.rival_response(job, design, K_r)
            J_0, _ = self.track_costs(K_0, job.K_a, delay, lag)
            if not math.isfinite(J_0):
                continue
            J_1, _ = self.track_costs(K_1, design.K_a, delay, lag)
            if not J_1 <= J_0 * (1.0 + tolerance):
                T = -self.dt / math.log(lag) if lag > 0 else 0.0
                rise = (
                    "its loop would not be stable"
                    if not math.isfinite(J_1)
                    else f"J_g would rise by {J_1 / J_0 - 1.0:.2%}"
                )
                return (
                    f"; for a rival model of the participant (delay {delay * self.dt:.2f} s,"
                    f" lag {T:.2f} s, gain {np.array2string(K_r.reshape(-1), precision=2)})"
                    f" {rise}"
                )
        return ""

    def rival_response(self, job, design, K_r: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """A rival model's gain with the gain in force and against the new design: the
        equilibrium answers of the cost its gain identifies (found, plausible and
        consistent), else its gain held in both."""
        e = self.identify([K_r, job.K_a])
        if not (
            e.found and float(e.q.max()) <= self.max_weight and e.residual <= self.max_residual
        ):
            return K_r, K_r
        try:
            _, before = self.predicted_equilibrium(
                e.q, job.warm.q_a, warm=[K_r, job.K_a], fallback=design.nash, cold=False
            )
            _, after = self.predicted_equilibrium(
                e.q, design.q_a, warm=[before.K[0], design.K_a], fallback=design.nash, cold=False
            )
        except NashError:
            return K_r, K_r
        return before.K[0], after.K[0]

    def tracking_test(self, job, q_h, J_before, gain, E_before, e_gain, widest, vertex) -> dict:
        """A design that does not improve J_g beyond its spread, taken when it lowers the
        tracking error by ``tracking_min_fall`` at least and beyond that fall's spread, while
        J_g rises by at most ``tracking_tolerance`` (of J_g before) at every vertex and stays
        within it of what the offline design would incur with this participant (successive
        changes cannot add up). ``widest`` orders the vertices, ``vertex(i)`` gives vertex
        i's (J_g gain, tracking error gain), computed once. Returns the dict's "passed",
        "why" (the verdict's words) and "log" (its figures); empty when the test does not
        apply."""
        tol = self.tracking_tolerance
        if tol is None or self.improvement_measure != "track":
            return {}
        if not e_gain > self.tracking_min_fall * E_before:  # (not worth a change)
            return {}
        limit = tol * J_before
        rise = -gain  # J_g's largest rise, over the point and the vertices' two sides
        spread = 0.0
        for i in widest:
            if not rise <= limit or spread >= e_gain:
                break
            v = vertex(i)
            if v is None:
                spread = float("inf")
                break
            rise = max(rise, -v[0], v[0] - 2.0 * gain)
            change = abs(v[1] - e_gain)
            spread = max(spread, change) if not math.isnan(change) else float("inf")
        log = {
            "error_before": E_before,
            "error_gain": e_gain,
            "error_spread": spread,
            "J_g_rise": rise,
        }
        if not rise <= limit:
            why = f"; J_g would rise by {rise / J_before:.2%}, above {tol:.2%}"
            return {"why": f"{why} (the tracking error would fall)", "log": log}
        if not e_gain > spread:
            why = f"; tracking error's improvement {e_gain:.3g} not above its spread {spread:.3g}"
            return {"why": why, "log": log}
        over = self.above_offline(job, q_h, J_before - gain)
        log["J_g_above_offline"] = over
        if not over <= tol:
            why = f"; J_g would be {over:.2%} above the offline design's, more than {tol:.2%}"
            return {"why": f"{why} (the tracking error would fall)", "log": log}
        why = (
            f": the tracking error falls by {e_gain / E_before:.1%} (spread {spread:.3g}),"
            f" J_g rises by at most {max(rise, 0.0) / J_before:.2%}"
        )
        return {"passed": True, "why": why, "log": log}

    def above_offline(self, job, q_h, J_after: float) -> float:
        """How far (relative) the predicted J_g after the change lies above the offline
        design's for the identified participant (its equilibrium answer to that design);
        inf when that has no equilibrium."""
        offline = job.offline
        if offline is None:
            return 0.0
        try:
            _, nash = self.predicted_equilibrium(
                q_h, offline.q_a, warm=[job.K_h_hat, offline.K_a], fallback=offline.nash
            )
        except NashError:
            return float("inf")
        J_offline, _ = self.predicted(nash.K[0], offline.K_a, job)
        return J_after / J_offline - 1.0


def _track_loop_cost(config: SessionConfig, Phi: np.ndarray, Gamma) -> PeriodicLoopCost:
    """The cost over one pass of ``config``'s track (its whole scenario, one period), with
    the LQR of both inputs for the global cost as the (stable) base loop."""
    dt = config.dt
    track = build_track(config.scenario, config.seed)
    N = max(2, int(round(config.scenario.duration_s / dt)))
    w = tick_disturbances(track, N, dt)
    Gamma_w = discretize_zoh(continuous_matrices(config.game), dt).Ed
    g = config.game.matrices()
    r = [float(R[0, 0]) for R in g["R_g"]]
    # a base loop that is stable by construction: the LQR of both inputs for the global cost
    K0 = lqr_gain(g["A"], np.hstack(g["B"]), g["Q_g"], np.diag(r))
    return PeriodicLoopCost(Phi, Gamma, Gamma_w, w, g["Q_g"], r, dt, [K0[:1], K0[1:]])
