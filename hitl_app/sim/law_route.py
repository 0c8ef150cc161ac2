"""The law route: an adaptation for a participant whom no cost explains.

The cost route (:class:`hitl_app.sim.controller.AdaptationProblem`) identifies the
participant's cost and designs for the equilibrium the participant will play against the new
design. A person who watches the tip, a crossover operator, a dead band or on/off keys is no
LQ player: the identification says ``not_identifiable``, ``inconsistent_gain`` or
``poor_fit`` and the cost route has nothing to design for. The law route designs against what
the estimate does say, the participant's law ``u_h = -K̂_h x(t - d)`` through the estimated
lag, held fixed (such a participant does not re-equilibrate): the automation's best response
for some ``Q_a`` that minimises J_g incurred over one pass of the track with that law in the
loop (:func:`hitl_app.games.design_against_law`), searched within the trust region around the
design in force. Below ``min_fit`` the estimated gain is the participant's quasi-linear
describing function, the least-squares linear law of the input (Gelb and Vander Velde,
*Multiple-input describing functions*, 1968; McRuer's remnant is the rest), and its
confidence set, ``σ^2 P`` with the unexplained input as ``σ^2``, is the wider for it.

The guard is the cost route's, with the participant held fixed at each point of the
confidence set, after one check of its own: the estimated law's gain on the tip's deviation
must be positive (a person steers the tip towards its target; code ``implausible_law``). At
fresh seed 9902 of the grid's heavy remnant the estimate had that gain at -0.4 to -1.0
where the participant's was 0.5-0.7, and the designs against it ended J_g after the change
at 1.070 x fixed (0.992 with the check):

- the sampled loop with the estimated delay and lag decays by ``stability_margin`` with the
  new gain at the estimate and at every vertex ``K̂_h ± σ sqrt(λ_i) v_i``;
- J_g's predicted improvement on the track, ``J(K̂_h, K_a) - J(K̂_h, K_a,new)``, exceeds
  its largest change over the vertices (each vertex's own improvement, the participant at
  the vertex with the old gain and with the new): J_g improves at every vertex;
- the trust region (``max_log_step`` in ln q_a) and ``max_gain_step``;

The route stays open for a participant whom a cost has explained earlier in the session
(``controller.law_after_cost``, true by default): a crossover operator, whom a cost explains
now and then, keeps 91 % of the oracle's J_g improvement with it open and 60 % with it
closed (fresh seeds 9700-9709, docs/results/robustness.md). With it false, the route closes
once a cost has been identified and designed for: that participant is taken for an LQ
player, who answers a law design instead of holding its law. Before the rival models
(``rival_identification``) the open route's law designs for a drift of Q_h from 50 to 0.5
over 60 s ended 2.7 % above fixed at one of ten seeds; with them no cell of the grid ended
above 1.02 x fixed on seeds 9700-9709 (on 9800-9809 three seeds of two cells did:
docs/results/robustness.md). A cost identified from under one memory of samples (the
prior's) or from a rival model does not close the route either way.
"""

from __future__ import annotations

import numpy as np

from hitl_app.errors import NashError
from hitl_app.games import design_against_law

__all__ = ["LawRoute"]


class LawRoute:
    """The law route's design and guard for one session (module docstring).

    Parameters
    ----------
    problem : AdaptationProblem, whose game, prediction, margins and trust region it shares
    """

    def __init__(self, problem, config) -> None:
        c = config.controller
        self.problem = problem
        self.enabled = c.law_route
        self.after_s = c.law_after_s
        self.min_fit = c.law_min_fit
        self.max_iter = c.law_max_iterations
        self.after_cost = c.law_after_cost
        g = config.game.matrices()
        self.A, (self.B_h, self.B_a) = g["A"], g["B"]

    def applies(self, job) -> bool:
        """Whether the law route takes a job the cost route could not explain."""
        return (
            self.enabled
            and job.q_h_known is None
            and job.warm is not None
            and (self.after_cost or job.last_q_h is None)  # (no cost has explained them)
            and job.unexplained_s >= self.after_s
            and job.fit >= self.min_fit
            and job.covariance is not None
            and bool(np.isfinite(job.covariance).all())
        )

    def run(self, job, outcome, rejected, why: str):
        """The law route's adaptation for ``job``; ``why`` says why no cost explains the
        participant (the cost route's verdict); ``outcome(accepted, code, reason, design,
        eig, **figures)`` builds the controller's :class:`Adaptation` (``rejected()``, the
        cost route's verdict, is not needed here: the law route always designs)."""
        p = self.problem
        pred = p.prediction
        K_h, d, lag = job.K_h_hat, job.delay_ticks, job.lag
        route = {"route": "law", "route_why": why}

        def law(code, reason, design=None, eig=float("nan"), **kw):
            return outcome(False, code, reason, design, eig, **route, **kw)

        def J(K_h_, K_a):
            return pred.track_cost(K_h_, K_a, d, lag)

        # a person who watches the tip steers it towards its target: u_h = -k d_m + ..., k > 0
        # (an LQ player's Nash gain, a tracker's, a crossover operator's). A law whose tip gain
        # is not positive is the remnant's, not the participant's (the heavy remnant's
        # estimate: K_h,1 -0.4 to -1.0 where the participant's is 0.5-0.7)
        if not float(K_h[0, 0]) > 0.0:
            return law(
                "implausible_law",
                f"law route: the estimated law's gain on the tip's deviation"
                f" {float(K_h[0, 0]):.3g} is not positive: it would steer the tip away from"
                " its target",
            )

        z_warm = np.log(np.maximum(job.warm.q_a, 1e-12))
        lo = hi = None
        if p.max_log_step is not None:
            lo, hi = z_warm - p.max_log_step, z_warm + p.max_log_step
        start = job.law_start
        try:
            design = design_against_law(
                self.A,
                self.B_h,
                self.B_a,
                K_h,
                lambda K_a: J(K_h, K_a),
                z0=np.log(start.q_a) if start is not None else z_warm,
                lower=lo,
                upper=hi,
                hess_inv=None if start is None else start.hess_inv,
                max_iter=self.max_iter,
            )
        except (NashError, np.linalg.LinAlgError) as err:
            return law("design_failed", f"law design failed: {err}")
        z = np.log(design.q_a)
        bounded = lo is not None and bool(
            np.any(np.isclose(z, lo, rtol=0, atol=1e-9) | np.isclose(z, hi, rtol=0, atol=1e-9))
        )
        eig = pred.abscissa(K_h, design.K_a, d, lag)
        if not eig <= -p.margin:
            return law(
                "unstable",
                f"law route, stability guard (delay {d * p.dt:.2f} s, at the estimate):"
                f" decay rate {eig:.3g} > -{p.margin:g}",
                design,
                eig,
            )
        J_before = J(K_h, job.K_a)
        gain = J_before - design.J_g
        points = p._vertices(job)
        # J_g's improvement at the vertices along each principal direction, the widest
        # first (one side computed, the other extrapolated, as the cost route), until the
        # verdict is known
        spread = 0.0
        for i in range(len(points) - 2, -1, -2) if gain > 0 else ():
            g_i = J(points[i], job.K_a) - J(points[i], design.K_a)
            spread = max(spread, abs(g_i - gain)) if np.isfinite(g_i) else float("inf")
            if spread >= gain:
                break
        figures = {"J_g_before": J_before, "J_g_spread": spread, "J_g_gain": gain}
        if not gain > spread:
            return law(
                "no_improvement",
                f"law route: predicted improvement of J_g (track) {gain:.3g} not above its"
                f" spread {spread:.3g}",
                design,
                eig,
                **figures,
            )
        for K in points:
            eig = max(eig, pred.abscissa(K, design.K_a, d, lag))
        if not eig <= -p.margin:
            return law(
                "unstable",
                f"law route, stability guard (delay {d * p.dt:.2f} s, over the confidence"
                f" set): decay rate {eig:.3g} > -{p.margin:g}",
                design,
                eig,
                **figures,
            )
        step = float(np.linalg.norm(design.K_a - job.K_a))
        if p.max_gain_step is not None and step > p.max_gain_step:
            return law("gain_step", f"gain step {step:.3g} above {p.max_gain_step:g}", design, eig)
        verdict = "accepted, step bounded by the trust region" if bounded else "accepted"
        return outcome(
            True,
            "trust_region" if bounded else "accepted",
            f"{verdict} (law route: {why}; J_g on the track {J_before:.4g} -> {design.J_g:.4g})",
            design,
            eig,
            **figures,
            **route,
        )
