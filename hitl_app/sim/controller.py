"""The adaptive shared controller: estimate -> identify -> design -> do-no-harm guard.

Every tick the automation applies ``u_a = -K_a x`` (optionally saturated) and folds the
sample (x, u_h) into the estimate ``K̂_h`` of the participant's gain: a
:class:`~hitl_app.games.DelayedGainEstimator`, a bank of RLS estimators over the
participant's reaction delay, neuromuscular lag and remnant colour, so that a person's
delay does not bias the gain; samples at the device's end stop are left out (with
``estimate_K_a``, (x, u_a) also feeds ``K̂_a`` as the paper does; by default the automation
uses the gain it applies, which it knows exactly). Every adaptation period
(``adaptation_period_s``, the paper's 1 s, down to every tick) it

1. checks that a linear law explains the participant (sustained fit >= ``min_fit``),
2. identifies the participant's cost ``Q̂_h`` from (K̂_h, K_a) (:func:`identify_cost`): found,
   identifiable, consistent (a Nash gain of an admissible cost) and plausible. When no cost
   explains the model in force, the estimator's rival models (other delays and lags that
   explain u_h almost as well, ``rival_tolerance``) are tried in turn (``rival_identification``):
   the first that a cost explains takes the estimate's place, with its own delay, lag and
   covariance, and the model in force becomes one of the guard's rivals (a heavy coloured
   remnant, or a drift, leaves a lag of 0.2 s a few per cent ahead of the true 0.1 s in the
   prediction error, with twice the gain, which no cost explains),
3. re-designs its own cost ``Q_a`` for the global objective (:func:`design_automation`,
   warm-started from the design in force), at most ``max_log_step`` away in ln q_a,
4. applies the new gain only if the sampled loop with the participant's estimated delay and
   lag decays by ``stability_margin`` at the estimate and at every vertex of its confidence
   set (``confidence_sigma``), the predicted improvement of J_g exceeds its spread over
   that set, and the gain moved by at most ``max_gain_step``. The improvement is predicted
   for the identified participant's equilibrium response, with the gain in force and with
   the new design, as J_g incurred over one pass of the track (``improvement_measure``:
   the loop with the participant's delay and lag, driven by the track's reference steps and
   curvature; :class:`~hitl_app.games.PeriodicLoopCost`). The design itself minimises the
   paper's x0' P_g x0, and the two can disagree: with the inputs weighted up (Q_g x 0.3) a
   design that lowers x0' P_g x0 raises the cost on the track, and the guard keeps the gain.
   A design J_g does not favour is still taken when it lowers the participant's tracking
   error (d_m over one pass of the track) by ``tracking_min_fall`` and beyond that fall's
   spread, with J_g at most ``tracking_tolerance`` higher at every vertex and against the
   offline design (:mod:`hitl_app.sim.prediction` holds these predictions).

Otherwise the gain in force stays and the code says why (:data:`ADAPTATION_CODES`).

When no cost explains the participant (steps 1-2 fail) although a linear law does, for
``law_after_s`` on end, the **law route** (:mod:`hitl_app.sim.law_route`) designs against
the estimated law itself, held fixed with its delay and lag (a person who watches the tip
does not re-equilibrate), for the least J_g on the track, under the same guard; each
:class:`Adaptation` names its ``route`` ("cost" or "law") and, for the law route, the cost
route's verdict that sent it there (``route_why``). A cost-route design taken in moves the
estimate by the participant's predicted change of gain (``follow_response``: an LQ player
re-equilibrates at once; the estimate would otherwise relearn it from the samples). When the
participant has not been explained for ``fallback_after_s`` (every adaptation rejected for
its fit or its identification, the law route not taken), the offline design is restored.
When the change detector restarts the estimate (a change of the participant), no route
designs for ``change_hold_s`` (code ``unsettled``: the estimate still mixes the participant
before and after), and the cost designs in force, made for the participant before, are
undone: the last law or model design before them, or the offline design, comes back
(``change_undoes_cost_designs``, code ``fallback``; :mod:`hitl_app.sim.after_change`).

When no linear law fits (``poor_fit``), the **model route** estimates the model that does
explain the participant and steps the automation's gain against it on a simulated pass of
the track, under a guard of its own (route "model"; its reason names the model): a law with
a dead band (:mod:`hitl_app.sim.model_route`), or for the arrow keys a relay on a linear
law through the keyboard's known ramp (:mod:`hitl_app.sim.key_route`, every
``keys_period_s``; the poor fits between its verdicts do not count towards the fallback).
For the keys the guard asks the predicted fall of J_g to exceed three of its standard
deviations over realisations of the remnant, and by default (``keys_design`` false) no step
is taken even then: the keys make a run's J_g after the change a matter of the remnant's
realisation (docs/results/robustness.md), so the keys' sessions keep the offline design,
and the log says why.

Modes: ``adaptive``; ``fixed`` (the offline design for the configured initial human, the
paper's non-adaptive case: estimation runs for the record, the gain never changes);
``oracle`` (simulation only: re-designs at once with the true human cost whenever it changes,
the upper bound of what adaptation can reach; for a participant with no cost or a ramped
change, the best fixed design for the known law, searched: ``hitl_app.sim.oracle``, and
``controller.oracle_search``).

The adaptation itself is the pure :meth:`AdaptationProblem.run` on an
:class:`AdaptationJob` snapshot, so the real-time session can run it in a worker and apply
the result at a later tick (:meth:`SharedController.apply`), recording that tick, and replay
reproduces it by applying at the same tick. Deterministic and clock-free.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

import numpy as np

from hitl_app.config import SessionConfig
from hitl_app.errors import NashError
from hitl_app.games import (
    AutomationDesign,
    AutomationDesigner,
    ChangeDetector,
    CostEstimate,
    CostIdentifier,
    DelayedGainEstimator,
    EquilibriumCost,
    LawDesign,
    RecursiveLeastSquares,
    member_covariance,
    rival_members,
    zoh,
)
from hitl_app.sim.after_change import ChangeMemory, settling_verdict
from hitl_app.sim.key_route import KeyRoute
from hitl_app.sim.law_route import LawRoute
from hitl_app.sim.model_route import ModelRoute, SampleWindow
from hitl_app.sim.oracle import OracleDesign, due_design, needs_search, oracle_plan
from hitl_app.sim.prediction import ChangePrediction
from hitl_app.sim.rival_identification import (
    RIVAL,
    RIVAL_HELD,
    by_rival,
    identified,
    rival_explains,
    rival_job,
    swap_note,
)


@dataclass(frozen=True)
class AdaptationJob:
    """What an adaptation needs, frozen at the tick it starts."""

    tick: int
    t: float
    K_h_hat: np.ndarray
    K_a: np.ndarray
    warm: AutomationDesign | None
    q_h_known: np.ndarray | None = None  # oracle: the true cost, no identification
    delay_ticks: int = 0  # the participant's estimated reaction delay
    lag: float = 0.0  # and lag pole (e^(-dt/T); 0: none)
    fit: float = 1.0  # share of the mean square of u_h the estimate explains (sustained)
    covariance: np.ndarray | None = None  # of each row of K_h_hat (n x n)
    # where the design's search starts: the last design that passed the stability guard,
    # accepted or not (the design for the cost identified a period ago; None: the design in
    # force)
    start: AutomationDesign | None = None
    # the offline design (the fixed mode's): what "no harm" compares with
    offline: AutomationDesign | None = None
    # the law route's start: the last law design that passed the stability guard (None:
    # the design in force), and how long no cost has explained the participant, s
    law_start: LawDesign | None = None
    unexplained_s: float = 0.0
    # the last cost the cost route identified and designed for this session (None: none)
    last_q_h: np.ndarray | None = None
    # the last model_window_s of samples, one row a tick: x, u_h, end stop (1) (the model
    # route's estimate; None: not kept)
    samples: np.ndarray | None = None
    # when a law with a dead band explained the participant (the model route designed), s:
    # the cost and law routes are closed from then on (None: never)
    gated_since: float | None = None
    # the estimator's rival models of the participant, (K_h_hat, delay ticks, lag pole) each:
    # other delays and lags that explain u_h almost as well (rival_tolerance)
    rivals: tuple = ()
    # each rival's covariance (n x n, as ``covariance``), in the same order (() : none kept)
    rival_covariances: tuple = ()
    # seconds since the estimate last restarted (a change of the participant; inf: never)
    since_restart_s: float = math.inf
    # the design in force before the cost designs since the last law or model design (or
    # the offline design): what a restart of the estimate restores (change_undoes_cost_designs)
    before_cost: AutomationDesign | LawDesign | None = None
    # set when a rival model took the estimate's place (the code the model in force got)
    swapped_for: str = ""


ADAPTATION_CODES = {
    "accepted": "the new design is in force",
    "trust_region": "in force, taken max_log_step along the way to the design",
    "fallback": "an earlier design is restored (the reason says which and why): the offline"
    " design when the participant has not been explained for fallback_after_s, or on the"
    " keys when the gain in force is no longer better; when the estimate restarted (a change"
    " of the participant) with cost designs for the participant before in force, the law"
    " design before them or the offline one (change_undoes_cost_designs)",
    "poor_fit": "the participant is not explained: the fit is below min_fit",
    "identification_failed": "the inverse LQ game found no admissible cost",
    "not_identifiable": "identifiability below min_identifiability",
    "implausible_cost": "an identified weight above max_weight",
    "inconsistent_gain": "the estimated gain is the Nash gain of no admissible cost"
    " (identification residual above max_identification_residual)",
    "design_failed": "the design raised a numerical error",
    "design_not_converged": "the design's search failed (its line search found no descent)",
    "unstable": "the loop with the participant's delay is not stable by the margin, at the"
    " estimate or somewhere in its confidence set",
    "no_improvement": "the predicted improvement of J_g does not exceed its spread (nor,"
    " within tracking_tolerance of J_g, the tracking error's), or J_g would rise for a rival"
    " model of the participant (rival_tolerance)",
    "gain_step": "the gain moved by more than max_gain_step",
    "implausible_law": "law route: the estimated law's gain on the tip's deviation is not"
    " positive (it would steer the tip away from its target): the remnant's, not the"
    " participant's",
    "unsettled": "the estimate restarted (a change of the participant) less than change_hold_s"
    " ago: no design until it has settled",
}
# the codes that mean the participant is not explained (by a linear law, or by a cost)
UNEXPLAINED = frozenset(
    {
        "poor_fit",
        "identification_failed",
        "not_identifiable",
        "inconsistent_gain",
        "implausible_cost",
    }
)


@dataclass(frozen=True)
class Adaptation:
    """The outcome of one adaptation (accepted or not), for the log."""

    tick: int
    t: float
    K_h_hat: np.ndarray
    estimate: CostEstimate | None
    design: AutomationDesign | None
    accepted: bool
    reason: str
    max_eig_real: float
    tick_applied: int = -1
    code: str = "accepted"  # see ADAPTATION_CODES
    J_g_before: float = float("nan")  # predicted J_g of the loop in force (improvement_measure)
    J_g_spread: float = float("nan")  # spread of the predicted improvement over the confidence set
    J_g_gain: float = float("nan")  # the predicted improvement (improvement_measure)
    # the tracking error's test (tracking_tolerance), when it ran: the mean square of d_m
    # over one pass of the track with the gain in force, its predicted fall and that fall's
    # spread over the confidence set, and J_g's largest predicted rise
    error_before: float = float("nan")
    error_gain: float = float("nan")
    error_spread: float = float("nan")
    J_g_rise: float = float("nan")
    J_g_above_offline: float = float("nan")  # relative, against the offline design's J_g
    # which design it is: "cost" (for the identified cost, the participant re-equilibrating)
    # or "law" (against the estimated law held fixed, when no cost explains it), and why
    route: str = "cost"
    route_why: str = ""
    # the cost route's predicted change of the participant's gain by the design (their new
    # equilibrium response minus the one to the gain in force): the estimate moves by it
    # when the design is taken in (SharedController.apply)
    K_h_response: np.ndarray | None = None


@dataclass(frozen=True)
class ControlStep:
    """What the controller did in one tick."""

    u_a: float
    K_a: np.ndarray  # the gain u_a was computed with (an adaptation of this tick acts next tick)
    K_h_hat: np.ndarray
    rls_trace: float
    rls_updated: bool
    eig_real: np.ndarray | None  # of A - B_h K̂_h - B_a K_a (the loop the automation believes
    #                              in), when asked for
    adaptation: Adaptation | None
    K_a_hat: np.ndarray | None = None
    delay_s: float = 0.0  # the participant's estimated reaction delay
    lag_s: float = 0.0  # and neuromuscular lag time constant
    fit: float = float("nan")  # share of the mean square of u_h the estimate explains
    sustained_fit: float = float("nan")  # the same over the delay selection's longer window
    restarted: bool = False  # a change of the participant was detected: the estimate restarted


class AdaptationProblem:
    """The fixed part of every adaptation: the game, the global objective, the guard."""

    def __init__(self, config: SessionConfig) -> None:
        g = config.game.matrices()
        self.A, self.B = g["A"], g["B"]
        self.Q_g, self.R_g, self.X0 = g["Q_g"], g["R_g"], g["X0"]
        c = config.controller
        self.dt = config.dt
        self.Phi, self.Gamma = zoh(self.A, self.B, self.dt)
        self.equilibrium_cost = EquilibriumCost(self.A, self.B, self.Q_g, self.R_g, X0=self.X0)
        self.identify = CostIdentifier(self.A, self.B, 0)  # the participant's cost
        self.designer = AutomationDesigner(
            self.A, self.B, np.eye(1), self.Q_g, self.R_g, X0=self.X0
        )
        # the guard's predictions compare costs to a few digits: Newton stops at 1e-7 on the
        # gains instead of 1e-10 (one step less in four; the verdicts are the same)
        self.predicted_equilibrium = EquilibriumCost(
            self.A, self.B, self.Q_g, self.R_g, X0=self.X0, tol=1e-7
        )
        self.margin = c.stability_margin
        self.rival_identification = c.rival_identification
        self.min_identifiability = c.min_identifiability
        self.max_gain_step = c.max_gain_step
        self.max_weight = c.max_weight
        self.min_fit = c.min_fit
        self.max_residual = c.max_identification_residual
        self.sigma = c.confidence_sigma
        self.require_improvement = c.require_improvement
        self.max_log_step = c.max_log_step
        self.change_hold_s = c.change_hold_s
        self.change_undoes_cost_designs = c.change_undoes_cost_designs
        self.gtol = c.design_tolerance
        self.max_iter = c.design_max_iterations
        self.improvement_measure = c.improvement_measure
        # the loops' costs and stability, and what a change is predicted to do
        self.prediction = ChangePrediction(
            config, self.Phi, self.Gamma, self.identify, self.predicted_equilibrium
        )
        # the designs against the participant's law, when no cost explains it (_routes)
        self.law, self.model, self.keys = _routes(self, config)

    def design(
        self,
        q_h: np.ndarray,
        warm: AutomationDesign | None,
        *,
        online: bool = True,
        K_h: np.ndarray | None = None,
        bounded: bool = True,
        offline: AutomationDesign | None = None,
    ) -> AutomationDesign:
        """The automation design for the human cost diag(q_h); online designs are warm and
        stop at ``design_tolerance`` (or, ``bounded``, after ``design_max_iterations``), the
        offline one converges tightly. ``K_h``, the human's estimated gain, is where the
        first equilibrium's Newton starts. A law design as ``warm`` (it has no equilibrium)
        starts the search at its Q_a, from the equilibrium there, with the ``offline``
        design's inverse Hessian."""
        kw = {"gtol": self.gtol, "max_iter": self.max_iter if bounded else 100} if online else {}
        if isinstance(warm, LawDesign):
            law, warm = warm, _cost_start(self.equilibrium_cost, q_h, warm, K_h, offline)
            if warm is None:  # (no equilibrium there: a cold search from its Q_a)
                kw["q0"] = law.q_a
        if K_h is not None and warm is not None:
            kw["warm_gains"] = [K_h, warm.K_a]
        return self.designer(np.diag(q_h), warm_start=warm, **kw)

    def _bounded(self, design: AutomationDesign, q_h, warm: AutomationDesign | None):
        """The design, or the point ``max_log_step`` along the way to it (trust region)."""
        if self.max_log_step is None or warm is None:
            return design, False
        z_old = np.log(np.maximum(warm.q_a, 1e-12))
        z_new = np.log(np.maximum(design.q_a, 1e-12))
        step = z_new - z_old
        if float(np.max(np.abs(step))) <= self.max_log_step:
            return design, False
        q_a = np.exp(z_old + np.clip(step, -self.max_log_step, self.max_log_step))
        J, nash = self.equilibrium_cost(q_h, q_a, warm=_nash(warm) or design.nash)
        bounded = replace(
            design,
            Q_a=np.diag(q_a),
            K_a=nash.K[1].copy(),
            K_h=nash.K[0].copy(),
            J_g=J,
            nash=nash,
            status=f"{design.status}; trust region: ln q_a step bounded at {self.max_log_step:g}",
        )
        return bounded, True

    def _vertices(self, job: AdaptationJob) -> list[np.ndarray]:
        """K_h_hat + sigma * sqrt(l_i) v_i for the eigenpairs of the estimate's covariance."""
        if job.covariance is None or self.sigma <= 0:
            return []
        if not np.isfinite(job.covariance).all():
            raise FloatingPointError("the estimate has no covariance yet")
        lam, V = np.linalg.eigh(0.5 * (job.covariance + job.covariance.T))
        lam = np.maximum(lam, 0.0)
        return [
            job.K_h_hat + sign * self.sigma * np.sqrt(lam[i]) * V[:, i][None, :]
            for i in range(len(lam))
            for sign in (1.0, -1.0)
        ]

    def run(self, job: AdaptationJob) -> Adaptation:
        """Fit, identify, design and check; never raises for numerical reasons."""

        def rejected(code, reason, estimate=None, design=None, eig=float("nan"), **kw):
            return Adaptation(
                job.tick, job.t, job.K_h_hat, estimate, design, False, reason, eig, code=code, **kw
            )

        try:
            return self.keys.hold(job, self._run(job, rejected))
        except (NashError, np.linalg.LinAlgError, ValueError, FloatingPointError) as err:
            return rejected("design_failed", f"adaptation failed: {err}")

    def _no_cost(self, job, rejected, code, reason, estimate=None, held="") -> Adaptation:
        """No cost explains the participant (``code``): the law route's adaptation, when it
        applies, the model route's for a poor fit, else the rejection (whose ``route_why``
        is ``held`` when a rival model that a cost explains was found)."""

        def outcome(accepted, code_, reason_, design, eig, **kw):
            return Adaptation(
                job.tick, job.t, job.K_h_hat, estimate, design, accepted, reason_, eig,
                code=code_, **kw,
            )  # fmt: skip

        route, why = _route(self, job, code), f"{code}: {reason}"
        if route is not None:
            return route.run(
                job, outcome, lambda: rejected(code, reason, estimate, route_why=held), why
            )
        return rejected(code, reason, estimate, route_why=held)

    def _unstable(self, rejected, job, eig, where, estimate, design, J_before=None, spread=None):
        extra = {} if J_before is None else {"J_g_before": J_before, "J_g_spread": spread}
        return rejected(
            "unstable",
            f"stability guard (delay {job.delay_ticks * self.dt:.2f} s, {where}):"
            f" decay rate {eig:.3g} > -{self.margin:g}",
            estimate,
            design,
            eig,
            **extra,
        )

    def _run(self, job: AdaptationJob, rejected) -> Adaptation:
        estimate = None
        known = job.q_h_known is not None
        q_h = job.q_h_known
        closed = "" if known else self.model.closed(job)  # (a gated law explained them)
        if closed or not known and not job.fit >= self.min_fit:
            why = closed or f"fit {job.fit:.2f} below {self.min_fit:g}"
            return self._no_cost(job, rejected, "poor_fit", why)
        if not known:  # (the participant changed a moment ago: after_change.py)
            hold = self.change_hold_s, self.change_undoes_cost_designs
            if (waiting := settling_verdict(job, *hold, _taken(job), rejected)) is not None:
                return waiting
        if not known:
            estimate, failed = identified(self, job.K_h_hat, job.K_a)
            if failed is not None:
                # the samples cannot tell the rival models from the one in force: a rival
                # that a cost explains is the participant as far as they tell (an LQ player).
                # Its design is taken if the guard passes it; else the verdict on the model in
                # force stands, and the law and model routes go on as before
                swapped = rival_job(self, job, failed)
                held = ""
                if swapped is not None:
                    result = self._run(swapped[0], rejected)
                    if result.accepted:
                        return result
                    held = f"{failed[0]}: {RIVAL_HELD}"
                return self._no_cost(job, rejected, *failed, estimate, held=held)
            q_h = estimate.q
        try:
            start = job.start if job.start is not None else job.warm
            # (the oracle's design for the true cost converges, from the design in force)
            design = self.design(
                q_h, start, K_h=None if known else job.K_h_hat, bounded=not known,
                offline=job.offline,
            )  # fmt: skip
        except (NashError, np.linalg.LinAlgError) as err:
            return rejected("design_failed", f"design failed: {err}", estimate)
        # (an online search stopped by design_max_iterations descended all the way: it is
        # checked as it stands and the next adaptation's search goes on from it)
        if not design.converged and design.status != "iteration limit":
            why = f"design did not converge ({design.status})"
            return rejected("design_not_converged", why, estimate, design)
        # the guard's checks, cheapest first: stability at the estimate, the improvement, then
        # stability over the confidence set (six more loops); the oracle's check first
        if known:
            return _oracle_check(self, job, design, rejected)
        design, bounded = self._bounded(design, q_h, job.warm)
        eig = self.prediction.abscissa(job.K_h_hat, design.K_a, job.delay_ticks, job.lag)
        points = self._vertices(job)
        if not eig <= -self.margin:
            return self._unstable(rejected, job, eig, "at the estimate", estimate, design)
        J_before = spread = gain = float("nan")
        nash_before = None
        tracking: dict = {}  # the tracking error's test, when it ran (for the log)
        why = ""
        if not known and job.warm is not None and self.require_improvement:
            # the loop in force, the identified participant's equilibrium response with the
            # gain in force, against the equilibrium of the new design
            # (Newton starts from the estimated gain: the identified participant's response)
            _, nash_before = self.predicted_equilibrium(
                q_h,
                job.warm.q_a,
                warm=[job.K_h_hat, job.warm.K_a],
                fallback=_nash(job.warm) or _nash(job.offline),
            )
            J_before, E_before = self.prediction.predicted(nash_before.K[0], job.K_a, job)
            J_after, E_after = self.prediction.predicted(design.K_h, design.K_a, job)
            gain, e_gain = J_before - J_after, E_before - E_after
            # the improvements at the confidence set's vertices along each principal direction
            # (one side computed, the other extrapolated: gain -+ (g_i - gain)), each vertex
            # computed once, the widest direction first, and only until the verdict is known
            at: dict[int, tuple[float, float] | None] = {}

            def vertex(i: int):
                if i not in at:
                    at[i] = self.prediction.vertex_gains(job, design, nash_before, points[i])
                return at[i]

            widest = range(len(points) - 2, -1, -2)
            # J_g's improvement must be positive at every vertex: exceed its largest change
            spread = 0.0
            for i in widest if gain > 0 else ():
                v = vertex(i)
                spread = float("inf") if v is None else max(spread, abs(v[0] - gain))
                if spread >= gain:
                    break
            if not gain > spread:
                tracking = self.prediction.tracking_test(
                    job, q_h, J_before, gain, E_before, e_gain, widest, vertex
                )
                if not tracking.get("passed"):
                    return rejected(
                        "no_improvement",
                        f"predicted improvement of J_g ({self.improvement_measure}) {gain:.3g}"
                        f" not above its spread {spread:.3g}{tracking.get('why', '')}",
                        estimate,
                        design,
                        eig,
                        J_g_before=J_before,
                        J_g_spread=spread,
                        J_g_gain=gain,
                        **tracking.get("log", {}),
                    )
                why = tracking["why"]
            # the other models of the participant the samples cannot tell from this one
            # (rival_tolerance): the design must not harm any of them either
            tol = (self.prediction.tracking_tolerance or 0.0) if why else 0.0
            if harm := self.prediction.rival_harm(job, design, tol):  # (it names the rival)
                return rejected(
                    "no_improvement", f"predicted improvement of J_g {gain:.3g}{harm}",
                    estimate, design, eig, J_g_before=J_before, J_g_spread=spread,
                    J_g_gain=gain, **tracking.get("log", {}),
                )  # fmt: skip
        for K in points:
            eig = max(eig, self.prediction.abscissa(K, design.K_a, job.delay_ticks, job.lag))
        if not eig <= -self.margin:
            return self._unstable(
                rejected, job, eig, "over the confidence set", estimate, design, J_before, spread
            )
        step = float(np.linalg.norm(design.K_a - job.K_a))
        if self.max_gain_step is not None and step > self.max_gain_step:
            return rejected(
                "gain_step",
                f"gain step {step:.3g} above {self.max_gain_step:g}",
                estimate,
                design,
                eig,
            )
        return Adaptation(
            job.tick,
            job.t,
            job.K_h_hat,
            estimate,
            design,
            True,
            ("accepted, step bounded by the trust region" if bounded else "accepted")
            + why
            + (swap_note(job, self.dt) if job.swapped_for else ""),
            eig,
            code="trust_region" if bounded else "accepted",
            route_why=f"{job.swapped_for}: {RIVAL}" if job.swapped_for else "",
            J_g_before=J_before,
            J_g_spread=spread,
            J_g_gain=gain,
            **tracking.get("log", {}),
            K_h_response=None if nash_before is None else design.K_h - nash_before.K[0],
        )


def _taken(job: AdaptationJob):
    """``accepted(design, reason, code)``: the Adaptation that puts ``design`` in force."""

    def accepted(design, reason: str, code: str) -> Adaptation:
        return Adaptation(
            job.tick, job.t, job.K_h_hat, None, design, True, reason, float("nan"), code=code
        )

    return accepted


def _cost_start(equilibrium_cost, q_h, law: LawDesign, K_h, offline) -> AutomationDesign | None:
    """A cost design's start at a law design's Q_a: the equilibrium of the identified
    cost there (None when it has none, or there is no offline design)."""
    if offline is None:
        return None
    try:
        J, nash = equilibrium_cost(
            q_h, law.q_a, warm=[law.K_h if K_h is None else K_h, law.K_a],
            fallback=offline.nash,
        )  # fmt: skip
    except NashError:
        return None
    return replace(
        offline, Q_a=law.Q_a.copy(), K_a=nash.K[1].copy(), K_h=nash.K[0].copy(), J_g=J,
        nash=nash, status="the law design's Q_a",
    )  # fmt: skip


def _oracle_check(problem: AdaptationProblem, job: AdaptationJob, design, rejected):
    """The oracle's verdict on its design for the true cost: it knows the participant, so
    the design is checked against the participant's own answer to it (the true cost's
    equilibrium gain) with their true delay and lag, never against the estimate (which
    may lag or be off: a heavy remnant)."""
    delay, lag = problem.prediction.true_loop
    eig = problem.prediction.abscissa(design.K_h, design.K_a, delay, lag)
    if not eig <= -problem.margin:
        return rejected(
            "unstable",
            f"the participant's own loop (their delay {delay * problem.dt:.2f} s) would decay"
            f" at {eig:.3g} > -{problem.margin:g}",
            None,
            design,
            eig,
        )
    return Adaptation(
        job.tick, job.t, job.K_h_hat, None, design, True,
        "oracle: the design for the participant's true cost", eig,
    )  # fmt: skip


def _rivals(rls: DelayedGainEstimator, config: SessionConfig) -> tuple:
    """The rival models of the participant for the guard (``rival_tolerance``): the
    estimator's other delays and lags within the tolerance whose gain lies outside the
    confidence set (inside it the vertices already speak for them), the closest first, at
    most ``max_rivals``, as (K, delay ticks, lag pole), and their covariances."""
    c = config.controller
    if c.rival_tolerance is None or c.max_rivals <= 0:
        return (), ()
    cov = rls.covariance()
    if not np.isfinite(cov).all():
        return (), ()
    sigma = max(c.confidence_sigma, 1e-9)
    K = rls.K
    out, covs = [], []
    for member, delay, lag, _ in rival_members(rls, c.rival_tolerance):
        K_r = rls._K[member].copy()
        dK = (K_r - K).reshape(-1)
        try:
            far = float(dK @ np.linalg.solve(cov, dK)) > sigma**2
        except np.linalg.LinAlgError:
            far = True
        if far:
            out.append((K_r, delay, lag))
            covs.append(member_covariance(rls, member))
            if len(out) >= c.max_rivals:
                break
    return tuple(out), tuple(covs)


def _nash(design):
    """The equilibrium of a cost design (None for a law design or none)."""
    return getattr(design, "nash", None)


def _pole(T: float, dt: float) -> float:
    """The discrete pole e^(-dt/T) of a first-order filter with time constant T (0: none)."""
    return math.exp(-dt / T) if T > 0 else 0.0


def _estimators(config: SessionConfig, n: int, initial: AutomationDesign) -> tuple:
    """The participant's gain estimator (every delay, lag and remnant colour of the
    controller's grid, started at the offline design's K_h) and, with ``estimate_K_a``,
    the automation's own (started at its K_a)."""
    c, dt = config.controller, config.dt
    kw = dict(
        forgetting=c.forgetting,
        initial_covariance=c.rls_initial_covariance,
        max_trace=c.rls_max_trace,
        min_excitation=c.rls_min_excitation,
    )
    rls = DelayedGainEstimator(
        n,
        1,
        max_delay=int(round(c.max_delay_s / dt)),
        lags=[_pole(T, dt) for T in c.lag_candidates_s],
        remnant_poles=[_pole(T, dt) for T in c.remnant_corr_candidates_s],
        selection_forgetting=c.delay_selection_forgetting,
        K0=initial.K_h,
        **kw,
    )
    rls_a = RecursiveLeastSquares(n, 1, K0=initial.K_a.copy(), **kw) if c.estimate_K_a else None
    return rls, rls_a


def _routes(problem, config) -> tuple:
    """The routes that design against the participant's law when no cost explains it: the
    estimated linear law, a law with a dead band, a relay law for the keys."""
    return LawRoute(problem, config), ModelRoute(problem, config), KeyRoute(problem, config)


def _route(problem, job, code: str):
    """The route that takes a job no cost explains (``code``): the law route when it applies,
    else for a poor fit the dead band's model route or the keys'; None: none."""
    if problem.law.applies(job):
        return problem.law
    poor = code == "poor_fit"
    return next((r for r in (problem.model, problem.keys) if poor and r.applies(job)), None)


class SharedController:
    """The automation's side of the shared control, one tick at a time.

    Parameters
    ----------
    config : SessionConfig
    true_cost : callable t -> diag(Q_h), optional
        The simulated human's true cost, needed by the ``oracle`` mode only.
    """

    def __init__(self, config: SessionConfig, *, true_cost=None) -> None:
        c = config.controller
        self.mode = c.mode
        self._config = config
        self.fallback_after_s = c.fallback_after_s
        self.problem = AdaptationProblem(config)
        self.dt = config.dt
        self.period_ticks = max(1, int(round(c.adaptation_period_s / self.dt)))
        self.u_a_max = c.u_a_max
        self.true_cost = true_cost
        if self.mode == "oracle" and true_cost is None:
            raise ValueError("the oracle mode needs the true human cost (simulation only)")
        # the offline design for the human the automation assumes (controller.design_Q_h,
        # else human.Q_h): the fixed mode's gain and the adaptive mode's starting point
        prior = c.design_Q_h if c.design_Q_h is not None else config.human.Q_h
        self.initial = self.problem.design(np.asarray(prior, float), None, online=False)
        self.design = self.initial
        self.K_a = self.initial.K_a.copy()
        n = self.problem.A.shape[0]
        self.max_delay_ticks = int(round(c.max_delay_s / self.dt))
        # the estimator's memory, samples (one adaptation period without forgetting)
        self._memory = 1.0 / (1.0 - c.forgetting) if c.forgetting < 1.0 else self.period_ticks
        self.rls, self.rls_a = _estimators(config, n, self.initial)
        self.follow_max = c.follow_response_max if c.follow_response else 0.0
        # a change of the participant restarts the estimate (games/change.py)
        self.change = (
            None
            if c.change_threshold is None
            else ChangeDetector(
                c.change_threshold,
                window=c.change_window_s / self.dt,
                refractory=int(round(c.change_refractory_s / self.dt)),
            )
        )
        self.restarted = False  # the last sample restarted the estimate
        self.after_change = ChangeMemory(self.initial, self.dt)  # (after_change.py)
        # the oracle re-designs when the true cost differs from the one designed for
        self._oracle_q: np.ndarray | None = np.asarray(prior, float)
        # a participant the LQ game does not describe (a tracker, a dead band, the keys, a
        # drift): the oracle is the best fixed design for its known law after each change,
        # searched on the track before the run (hitl_app.sim.oracle), never guarded
        # (controller.oracle_search false: the re-design at once for the true cost, also
        # along a ramp: the lag-free ideal of identification)
        self._search = needs_search(config) if c.oracle_search is None else c.oracle_search
        self.oracle_plan: list[OracleDesign] = (
            oracle_plan(config, self.initial) if self.mode == "oracle" and self._search else []
        )
        self._oracle_next = 0  # the plan's next design
        self._unexplained_since: float | None = None  # see apply()
        self._no_cost_since: float | None = None  # since when no cost explains (apply())
        self._start: AutomationDesign | None = None  # the next design's start (job())
        self._law_start: LawDesign | None = None  # the next law design's start
        self._last_q_h: np.ndarray | None = None  # the last cost designed for (job())
        # the model route's window of samples, and since when a gated law explains
        self._window = SampleWindow(self.problem.model.window if self.mode == "adaptive" else 0, n)
        self._gated_since: float | None = None
        self._keys_explained = -math.inf  # the keys' relay law's last verdict, s
        self.accepted = 0
        self.rejected = 0
        self.reasons: dict[str, int] = {}

    @property
    def q_a(self) -> np.ndarray:
        """diag(Q_a) of the design in force."""
        return self.design.q_a

    def control(self, x: np.ndarray) -> float:
        u = -float(self.K_a[0] @ x)
        if self.u_a_max is not None:
            u = min(max(u, -self.u_a_max), self.u_a_max)
        return u

    def due(self, k: int) -> bool:
        """Whether an adaptation starts at tick k (adaptive mode; k >= 1)."""
        return self.mode == "adaptive" and k > 0 and k % self.period_ticks == 0

    def job(self, k: int, t: float) -> AdaptationJob:
        """The snapshot an adaptation started at tick k works on."""
        K_a = self.rls_a.K if self.rls_a is not None else self.K_a
        rivals, rival_cov = _rivals(self.rls, self._config) if self.mode == "adaptive" else ((), ())
        return AdaptationJob(
            k,
            t,
            self.rls.K.copy(),
            K_a.copy(),
            self.design,
            delay_ticks=self.rls.delay,
            lag=self.rls.lag,
            fit=self.rls.sustained_fit,
            covariance=self.rls.covariance(),
            start=self._start,
            offline=self.initial,
            law_start=self._law_start,
            unexplained_s=0.0 if self._no_cost_since is None else t - self._no_cost_since,
            last_q_h=self._last_q_h,
            samples=self._window.array(),
            gated_since=self._gated_since,
            rivals=rivals,
            rival_covariances=rival_cov,
            since_restart_s=self.after_change.since_restart_s,
            before_cost=self.after_change.before_cost,
        )

    def apply(self, result: Adaptation, k_applied: int) -> Adaptation:
        """Put an adaptation's gain in force from tick ``k_applied`` on (if accepted).

        The stability guard is checked again against the estimate of now, since the gain
        changes now.
        """
        accepted, reason, eig = result.accepted, result.reason, result.max_eig_real
        code = result.code
        design = result.design
        if code == "unsettled":  # (no verdict on the participant: the timers and starts stay)
            self.rejected += 1
            self.reasons[code] = self.reasons.get(code, 0) + 1
            return replace(result, tick_applied=k_applied)
        # no cost explained the participant, but a linear law did (the fit): the law route's
        # design, or none; a poor fit restarts the count (a dead band or keys fit a linear
        # law only in short spells, and a design for such a spell's law did harm)
        if code != "poor_fit" and (result.route == "law" or code in UNEXPLAINED):
            if self._no_cost_since is None:
                self._no_cost_since = result.t
        else:
            self._no_cost_since = None
        # the keys: poor fits between the relay law's verdicts (every keys_period_s) are no
        # sign of a lost participant
        if result.route == "model" and self.problem.keys.enabled:
            self._keys_explained = result.t
        relay = result.t - self._keys_explained <= self.problem.keys.period * self.dt
        if code in UNEXPLAINED and not relay and not rival_explains(result):
            since = self._unexplained_since
            self._unexplained_since = since = result.t if since is None else since
            if result.t - since >= self.fallback_after_s and self.design is not self.initial:
                accepted, code, design = True, "fallback", self.initial
                reason = f"{reason}, for {result.t - since:.0f} s: the offline design"
        else:
            self._unexplained_since = None
        if accepted and code != "fallback" and result.route != "model":
            eig = self.problem.prediction.abscissa(
                self.rls.K, design.K_a, self.rls.delay, self.rls.lag
            )
            if not eig <= -self.problem.margin:
                accepted, code = False, "unstable"
                reason = f"stability guard at apply: decay rate {eig:.3g}"
        # the design's optimum moves little in a period: the next search starts from this
        # one, if it was a sound design (passed the stability guard); else from the design
        # in force (a design for a wild estimate is a poor start: Newton fails from it)
        sound = code in ("accepted", "trust_region", "no_improvement")
        law = result.route == "law"
        model = result.route == "model"  # (a gain step: no start for the other routes)
        self._gated_since = result.t if model and self._gated_since is None else self._gated_since
        cost = result.route == "cost" and result.design is not None
        self._start = result.design if sound and cost else None
        if law or code not in UNEXPLAINED:  # (the law route's start outlives its silences)
            self._law_start = result.design if sound and law else None
        # (a cost identified from an estimate of less than one memory of samples is the
        # prior's: the offline design's K_h, which a cost explains by construction; it says
        # nothing of the participant and must not close the law route for the session)
        # nor does a cost identified for a rival model: the law route stays open (a tracker
        # whose rival a cost explained for one period kept a cost design and lost its law
        # route, J_g 0.991 x fixed against 0.76 at the other seeds)
        learnt = self.rls.updates[self.rls.member] >= self._memory
        if not law and sound and result.estimate is not None and learnt and not by_rival(result):
            self._last_q_h = np.asarray(result.estimate.q, float).copy()
        if accepted:
            self.design = design
            self.K_a = design.K_a.copy()
            self.after_change.taken(design, code)
            self.accepted += 1
            if code != "fallback" and result.K_h_response is not None:
                self._follow(result.K_h_response)
        else:
            self.rejected += 1
            self.reasons[code] = self.reasons.get(code, 0) + 1
        return replace(
            result,
            design=design,
            accepted=accepted,
            reason=reason,
            max_eig_real=eig,
            tick_applied=k_applied,
            code=code,
        )

    def _follow(self, dK: np.ndarray) -> None:
        """The participant re-equilibrates against the design just taken in: the estimate
        takes the predicted change ``dK`` at once instead of relearning it from the samples
        (``follow_response``), unless the change is larger than ``follow_max`` of the
        estimate: a large predicted change comes from a cost identified from an estimate
        that is off, and would move it further off."""
        if self.follow_max <= 0:
            return
        K = self.rls.K
        if float(np.linalg.norm(dK)) <= self.follow_max * float(np.linalg.norm(K)):
            self.rls.shift(dK)

    def _planned_oracle(self, k: int, t: float) -> Adaptation | None:
        """The searched oracle's design that is in force from tick k + 1 on (its change's
        tick, as the search simulated it)."""
        entry, self._oracle_next = due_design(self.oracle_plan, self._oracle_next, k + 1)
        if entry is None:
            return None
        self.design, self.K_a = entry.design, entry.design.K_a.copy()
        self.accepted += 1
        return Adaptation(
            k, t, self.rls.K.copy(), None, entry.design, True,
            f"{entry.design.status}: J_g {entry.J_g:.4g} over its stretch in the search,"
            f" against {entry.J_g_offline:.4g} with the design in force",
            float("nan"), tick_applied=k + 1,
        )  # fmt: skip

    def observe(self, x: np.ndarray, u_h: float, u_a: float, *, end_stop: bool = False) -> bool:
        """Fold one tick's sample into the estimates (the part of :meth:`step` that replay
        re-runs); returns whether the human's estimate was updated. A sample at the device's
        end stop (``end_stop``) tells the stop, not the participant's intent: it is left out
        of the human's estimate."""
        updated = self.rls.update(x, u_h, use=not end_stop)
        self._window.add(x, u_h, end_stop)
        self.restarted = bool(
            updated and self.change is not None and self.change.update(self.rls.unexplained)
        )
        self.after_change.sample(self.restarted)
        if self.restarted:
            self.rls.restart()
        if self.rls_a is not None:
            self.rls_a.update(x, u_a)
        return updated

    def step(
        self,
        k: int,
        t: float,
        x: np.ndarray,
        u_h: float,
        *,
        end_stop: bool = False,
        adapt: bool = True,
        eig: bool = True,
    ) -> ControlStep:
        """One tick: the automation's input for x, the estimate update, and (when due and
        ``adapt``) an adaptation run at once, its gain in force from the next tick. With
        ``eig`` the eigenvalues of the believed closed loop are computed (30 µs)."""
        K_a_used = self.K_a  # replaced, never mutated, by an adaptation below
        u_a = self.control(x)
        updated = self.observe(x, u_h, u_a, end_stop=end_stop)
        # the estimate of this tick (a design taken in below moves it from the next tick on,
        # as replay and the live session apply it: follow_response)
        K_h_hat = self.rls.K
        adaptation = None
        if adapt and self.due(k):
            adaptation = self.apply(self.problem.run(self.job(k, t)), k + 1)
        elif self.mode == "oracle" and self._search:
            adaptation = self._planned_oracle(k, t)
        elif self.mode == "oracle":
            q_true = np.asarray(self.true_cost(t), float)
            if not np.array_equal(q_true, self._oracle_q):
                self._oracle_q = q_true
                job = AdaptationJob(k, t, self.rls.K.copy(), self.K_a.copy(), self.design, q_true)
                result = self.problem.run(job)
                # the oracle's guard uses the true equilibrium, not the lagging estimate
                if result.accepted:
                    self.design, self.K_a = result.design, result.design.K_a.copy()
                    self.accepted += 1
                    result = replace(result, tick_applied=k + 1)
                else:
                    self.rejected += 1
                adaptation = result
        eig_real = (
            self.problem.prediction.closed_loop_eig_real(self.rls.K, self.K_a) if eig else None
        )
        return ControlStep(
            u_a=u_a,
            K_a=K_a_used,
            K_h_hat=K_h_hat,
            rls_trace=self.rls.trace,
            rls_updated=updated,
            eig_real=eig_real,
            adaptation=adaptation,
            K_a_hat=None if self.rls_a is None else self.rls_a.K.copy(),
            delay_s=self.rls.delay * self.dt,
            lag_s=-self.dt / math.log(self.rls.lag) if self.rls.lag > 0 else 0.0,
            fit=self.rls.fit,
            sustained_fit=self.rls.sustained_fit,
            restarted=self.restarted,
        )
