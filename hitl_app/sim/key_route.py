"""The model route for the arrow keys: a design against the participant's relay law.

A person on the arrow keys (``input.device`` or the simulated participant's ``human.device``
"keyboard") gives ramps, not a linear law nor a gated one: the estimate's fit is poor
(``poor_fit``) and the cost, law and gated-law routes have nothing to design against. This
route estimates the model that does explain them, a relay on a linear law of the state
through the keyboard's own ramp (:func:`hitl_app.games.relay.fit_relay_law`, from the last
``model_window_s`` of samples; the ramp's rates are the app's device, known), and, when it
explains the participant (the keys it predicts from the logged states, through the ramp,
explain at least ``model_min_fit`` of the mean square of u_h), tries a step of the
automation's gain against it (:class:`hitl_app.games.relay.RelayLoopCost`: J_g over one pass
of the track with that participant in the loop), at most every ``keys_period_s``:

- the step: the Newton step per entry of J_g's mean over ``keys_realisations`` realisations
  of the estimated remnant (central differences, common realisations), at most
  ``model_max_step`` of each entry (and of 0.2) and ``MAX_DEPARTURE`` from the offline
  design's, the best of three lengths along it (a trust region: a partial step);
- the participant's law is held fixed (a relay is no cost it could re-equilibrate for): the
  design names the cost in force, only the gain moves;
- the guard: the automation alone keeps the loop stable by ``stability_margin`` (the keys'
  input is bounded by the full scale, so the loop is then bounded whatever they do); J_g's
  predicted fall is positive for the relay law at its estimate and one standard deviation of
  its uncertainty (gain and remnant) either way, for each realisation of the remnant by more
  than the realisations' spread (``MIN_Z`` standard deviations): a design must improve the
  run it is in, not the average of runs.

By default (``keys_design`` false) the route fits, predicts and logs, and never changes the
gain: the keys make J_g after the participant's change a matter of the remnant's
realisation and of the keys' timing (docs/results/robustness.md, seeds 8000-8009). The
relay explains the keyboard participant's input (at least 0.85 of it in 77 of 100 fits,
median 0.95, where the linear law explains 0.79). But raising the fixed gain by 10 % for
ten seconds, twenty seconds before the change, moves J_g after it by -8 % to +13 % at a
seed; the best fixed gain *in expectation* for the participant's true law lowers it by
6.5 % in median and raises it by 7-15 % at three seeds of ten; and with ``keys_design`` on,
this guard (three standard deviations, chosen on seeds 0-9 where it took no step) took two
steps of a predicted 33 % fall before the change at seeds 8003 and 8004, which ended at
1.044 and 0.983 of fixed. The hindsight oracle's 18 % is the realisation, picked in
hindsight. The route's verdicts (``no_improvement`` with the predicted fall and its spread,
in ``/design``) say so in every session.
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np

from hitl_app.games import LawDesign
from hitl_app.games.relay import Ramp, RelayLaw, RelayLoopCost, fit_relay_law
from hitl_app.sim.gain_step import newton_step, track_pass

__all__ = ["KeyRoute"]

MIN_Z = 3.0  # the improvement must exceed this many standard deviations over realisations
MIN_REL_GAIN = 0.002  # and be at least this share of J_g at the estimate
_NOISE_STREAM = 0x4B455953  # "KEYS": the route's own realisations of the remnant


class KeyRoute:
    """The keys' relay-law estimate, design and guard for one session (module docstring).

    Parameters
    ----------
    problem : AdaptationProblem, whose prediction and margins it shares
    """

    def __init__(self, problem, config) -> None:
        c = config.controller
        self.problem = problem
        self.keys = config.input.device == "keyboard" or config.human.device == "keyboard"
        self.enabled = c.model_route and self.keys
        self.window = max(1, int(round(c.model_window_s / config.dt)))
        self.period = max(1, int(round(c.keys_period_s / config.dt)))
        self.min_fit = c.model_min_fit
        self.max_step = c.model_max_step
        self.R = c.keys_realisations
        self.may_design = c.keys_design  # (false: the route fits and predicts, never changes)
        self.dt = config.dt
        self.delays = range(0, int(round(c.max_delay_s / config.dt)) + 1)
        self.lags = [float(np.exp(-config.dt / T)) if T > 0 else 0.0 for T in c.lag_candidates_s]
        i = config.input
        self.ramp = Ramp(i.keyboard_step, i.keyboard_rise_per_s, i.keyboard_fall_per_s, config.dt)
        self._config = config
        self._cost: RelayLoopCost | None = None
        self._white: np.ndarray | None = None

    def hold(self, job, result):
        """With the keys' designs off (``keys_design``), no route changes the gain of a
        participant on the keys: a design another route would take (the cost route on a
        spell that a linear law fits, through a rival model) becomes ``no_improvement``, and
        the gain stays. A return to the offline design stands. (At seed 9500 of the grid's
        keyboard participant the cost route took a rival model's design at 30 s, the keys'
        route returned to the offline design at 40 s, and J_g after the change ended at
        1.063 x fixed: a change of the gain before the change moves J_g after it.)"""
        if not self.keys or self.may_design or job.q_h_known is not None:
            return result
        if not result.accepted or result.code == "fallback":
            return result
        return replace(
            result,
            accepted=False,
            code="no_improvement",
            reason=f"{result.reason}; not taken: the keys' designs are off"
            " (controller.keys_design)",
        )

    def applies(self, job) -> bool:
        """Whether the route takes a poor_fit job: the keys, a full window of samples, and a
        tick of the route's period (its design is a few hundred simulated passes)."""
        return (
            self.enabled
            and job.q_h_known is None
            and job.warm is not None
            and job.samples is not None
            and len(job.samples) >= self.window
            and job.tick % self.period == 0
        )

    def cost(self) -> RelayLoopCost:
        """J_g over one pass of the track with a key-presser (built at first use)."""
        if self._cost is None:
            t = track_pass(self._config)
            self._cost = RelayLoopCost(t.Ad, t.Bd_h, t.Bd_a, t.Ed, t.w, t.Q_g, t.r, self.ramp)
            rng = np.random.default_rng(np.random.SeedSequence([_NOISE_STREAM]))
            self._white = rng.standard_normal((self.R, t.N))
        return self._cost

    def estimate(self, job) -> RelayLaw | None:
        """The relay law of the job's window of samples (columns x, u_h, end stop)."""
        s = job.samples
        n = s.shape[1] - 2
        return fit_relay_law(s[:, :n], s[:, n], self.ramp, delays=self.delays, lags=self.lags)

    def _noise(self, s: float, lag: float) -> np.ndarray:
        """The remnant before the lag whose lagged std is ``s``, per realisation (R, N)."""
        k = np.sqrt((1.0 + lag) / (1.0 - lag)) if lag > 0 else 1.0
        return max(s, 0.0) * k * self._white

    def run(self, job, outcome, rejected, why: str):
        """The route's adaptation for ``job``; ``rejected()`` is the poor_fit verdict the job
        had (returned when the relay does not explain the participant either),
        ``outcome(accepted, code, reason, design, eig, **figures)`` builds the rest."""
        law = self.estimate(job)
        if law is None or not law.fit >= self.min_fit:
            return rejected()
        p = self.problem
        route = {"route": "model", "route_why": why}
        d, a = law.delay, law.lag
        said = (
            f"relay law for the keys: explains {law.fit:.2f} of u_h, delay {d * self.dt:.2f} s,"
            f" keys held {law.pressed:.0%} of the time"
        )

        def verdict(accepted, code, reason, design=None, eig=float("nan"), **kw):
            return outcome(
                accepted, code, f"{reason} (model route: {said})", design, eig, **route, **kw
            )

        cost = self.cost()
        R = self.R
        noise = self._noise(law.noise, a)
        K0 = np.asarray(job.K_a, float).reshape(1, -1)
        n = K0.shape[1]
        off = np.asarray(job.offline.K_a if job.offline is not None else K0, float).reshape(-1)

        def mean_J(K_a, beta=law.beta, nz=noise):
            """J_g per gain and realisation at (beta, remnant): (len(K_a), R)."""
            m = len(K_a)
            J = cost(beta, np.repeat(K_a, R, 0), d, a, np.tile(nz, (m, 1)))
            return J.reshape(m, R)

        if not np.array_equal(K0, off[None, :]):
            # the gain in force (an earlier step) against the offline design, for the relay law
            # of now: back to the offline design unless it is still better by its spread
            Jo = mean_J(np.vstack([off[None, :], K0]))
            G0 = Jo[0] - Jo[1]
            if not float(G0.mean() - MIN_Z * G0.std()) > 0:
                return verdict(
                    True, "fallback",
                    f"the gain in force is no longer better than the offline design by"
                    f" {MIN_Z:g} spreads: it lowers J_g by {G0.mean():.3g} (sd {G0.std():.3g}"
                    f" over {R} realisations); the offline design",
                    job.offline, float("nan"),
                    J_g_before=float(Jo[1].mean()), J_g_gain=float(-G0.mean()),
                )  # fmt: skip
        # a Newton step of J_g's mean at the gain in force, common realisations
        step = newton_step(lambda K: mean_J(K).mean(1), K0, off, rel_h=0.1, max_step=self.max_step)
        if step is None:
            return verdict(
                False, "design_failed", "the simulated loop diverged at the gain in force"
            )
        if not step.improves:
            return verdict(
                False, "no_improvement",
                f"model route: no step along the Newton direction of J_g's mean over {R}"
                f" realisations lowers it ({step.J0:.4g})",
            )  # fmt: skip
        K1, bounded = step.K_a, step.bounded
        design = LawDesign(
            Q_a=np.array(job.warm.Q_a, float),
            R_aa=np.eye(1),
            K_a=K1,
            K_h=np.zeros_like(K1),
            J_g=float(step.J_steps[step.best]),
            iterations=1,
            evaluations=step.evaluations * R,
            converged=False,
            gradient=step.gradient.copy(),
            status=f"model route: a Newton step on J_g's mean of the simulated pass ({said})",
            hess_inv=np.diag(1.0 / np.maximum(np.abs(step.curvature), 1e-12)),
            route="model",
        )
        # stability: the automation alone (the keys' input is bounded), by the margin or, where
        # the gain in force falls short of it, at least as fast as that
        eig = p.prediction.abscissa(np.zeros_like(K1), K1, 0, 0.0)
        limit_eig = max(-p.margin, p.prediction.abscissa(np.zeros_like(K0), K0, 0, 0.0))
        if not eig <= limit_eig:
            return verdict(
                False, "unstable",
                f"model route, stability guard (the automation alone): decay rate {eig:.3g} >"
                f" {limit_eig:.3g}",
                design, eig,
            )  # fmt: skip
        # the guard: the relay law at the estimate and one standard deviation either way
        # along its largest uncertainty (gain and remnant together), each realisation
        lam, V = np.linalg.eigh(0.5 * (law.covariance + law.covariance.T))
        i = int(np.argmax(lam))
        dz = np.sqrt(max(lam[i], 0.0)) * V[:, i]
        theta = np.concatenate([law.beta[0], [law.noise]])
        models = [theta + sign * dz for sign in (0.0, 1.0, -1.0)]
        # one batch: each model with the gain in force and the step, and (when the gain in
        # force is not the offline design's) the estimate with the offline design
        rows = [(m, K0) for m in models] + [(m, K1) for m in models]
        versus_offline = not np.array_equal(K0, off[None, :])
        if versus_offline:
            rows.append((theta, off[None, :]))
        beta = np.vstack([np.repeat(m[None, :n], R, 0) for m, _ in rows])
        nz = np.vstack([self._noise(float(m[n]), a) for m, _ in rows])
        K_a = np.vstack([np.repeat(K, R, 0) for _, K in rows])
        Jb = cost(beta, K_a, d, a, nz).reshape(len(rows), R)
        G = Jb[:3] - Jb[3:6]  # (models, realisations)
        J_before = float(Jb[0].mean())
        if versus_offline:
            # and against the offline design (what "no harm" compares with), at the estimate
            G = np.vstack([G, Jb[6] - Jb[3]])
        mean, sd = G.mean(1), G.std(1)
        worst = float(np.min(mean - MIN_Z * sd)) if np.isfinite(G).all() else float("-inf")
        figures = {
            "J_g_before": J_before,
            "J_g_gain": float(mean[0]),
            "J_g_spread": float(mean[0]) - worst,
        }
        if not (worst > 0 and mean[0] >= MIN_REL_GAIN * J_before):
            return verdict(
                False, "no_improvement",
                f"model route: predicted fall of J_g (simulated pass, {R} realisations of the"
                f" remnant) {mean[0]:.3g} ({mean[0] / J_before:.1%}), below its spread: worst"
                f" {worst:.3g} over the relay law's uncertainty and the remnant (means"
                f" {np.array2string(mean, precision=3)}, sd {np.array2string(sd, precision=3)})",
                design, eig, **figures,
            )  # fmt: skip
        if not self.may_design:
            return verdict(
                False, "no_improvement",
                f"model route: the guard passes (predicted fall of J_g {mean[0]:.3g}, worst"
                f" {worst:.3g} at {MIN_Z:g} spreads) but the keys' designs are off"
                f" (controller.keys_design): a change of the gain moves J_g after the"
                f" participant's change by some 10 % at a seed whatever its predicted fall",
                design, eig, **figures,
            )  # fmt: skip
        return verdict(
            True,
            "trust_region" if bounded else "accepted",
            ("accepted, step bounded by model_max_step" if bounded else "accepted")
            + f" ({why}; J_g's mean on the simulated pass {J_before:.4g} -> {design.J_g:.4g})",
            design,
            eig,
            **figures,
        )
