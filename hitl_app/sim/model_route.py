"""The model route: an adaptation for a participant with a dead band, whom no linear law fits.

The cost route and the law route need a linear law that explains the participant (the
estimate's fit at least ``min_fit``). A person who leaves the tip alone while its deviation
looks small (``human.dead_band_m``) does not act on one: the fit stays poor (``poor_fit``)
and neither route designs. The least-squares linear law of such a participant (its
describing function) is a poor model to design against: on this plant it points the
automation's heading gain down where the participant's loop wants it up (a design against
it did harm). The model route estimates the participant's *gated* law instead
(:func:`hitl_app.games.gated.fit_gated_law`: gain, band, delay and lag from the last
``model_window_s`` of samples) and, when it explains the participant (fit at least
``model_min_fit`` and clearly more than the linear law's), designs the automation's gain by
simulating one pass of the track with that participant in the loop
(:class:`hitl_app.games.gated.GatedLoopCost`):

- a step of ``K_a`` from the gain in force: a Newton step per entry from central
  differences, at most ``model_max_step`` of the entry (and of 0.2) and at most
  ``MAX_DEPARTURE`` from the offline design's entry in all;
- the participant's law is held fixed (it is no cost it could re-equilibrate for), so the
  design names the cost in force: its ``Q_a`` is the design in force's, only the gain moves;
- the guard: the loop with the participant's linear law (outside its band) and the
  automation alone (inside it) both decay by ``stability_margin``; the predicted fall of
  J_g is positive at the estimate and at the band and the gain one step of their
  uncertainty away, for each of ``model_realisations`` realisations of the participant's
  estimated remnant by more than the realisations' spread (``MIN_Z`` standard deviations):
  a design must improve the run it is in, not the average of runs.

A participant the gated law does not explain keeps the ``poor_fit`` verdict, and everything
else (LQ players, trackers) never reaches this route. Nor do the arrow keys (``input.device``
or the simulated participant's ``human.device`` "keyboard"): their on/off ramp is no gated
law. They have a route of their own, a relay law through the keyboard's ramp
(:mod:`hitl_app.sim.key_route`), whose designs are off by default (``keys_design``): no
fixed design is safe for the keys at every seed, not even the best one in expectation for
the participant's true law (docs/adaptation.md gives the figures).
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np

from hitl_app.games import LawDesign
from hitl_app.games.gated import GatedLaw, GatedLoopCost, fit_gated_law
from hitl_app.sim.gain_step import newton_step, track_pass

__all__ = ["ModelRoute", "SampleWindow"]

MIN_FIT_GAIN = 0.05  # the band must explain this much more of u than the linear law
MIN_Z = 1.0  # the improvement must exceed this many standard deviations over realisations
MIN_REL_GAIN = 0.002  # and be at least this share of J_g at the estimate
BAND_SPREAD = 0.1  # the band's uncertainty the guard tries (relative)
_NOISE_STREAM = 0x4D4F444C  # "MODL": the route's own realisations of the remnant


class ModelRoute:
    """The model route's estimate, design and guard for one session (module docstring).

    Parameters
    ----------
    problem : AdaptationProblem, whose prediction and margins it shares
    """

    def __init__(self, problem, config) -> None:
        c = config.controller
        self.problem = problem
        self.enabled = c.model_route
        self.window = max(1, int(round(c.model_window_s / config.dt)))
        self.min_fit = c.model_min_fit
        self.max_step = c.model_max_step
        self.R = c.model_realisations
        self.dt = config.dt
        self.delays = range(0, int(round(c.max_delay_s / config.dt)) + 1)
        self.lags = [float(np.exp(-config.dt / T)) if T > 0 else 0.0 for T in c.lag_candidates_s]
        # (on/off keys are no gated law: see the module docstring)
        self.keys = config.input.device == "keyboard" or config.human.device == "keyboard"
        self._config = config
        self._cost: GatedLoopCost | None = None
        self._noise: np.ndarray | None = None

    def applies(self, job) -> bool:
        """Whether the route takes a job the fit left unexplained (poor_fit)."""
        return (
            self.enabled
            and not self.keys
            and job.q_h_known is None
            and job.warm is not None
            and job.samples is not None
            and len(job.samples) >= self.window
        )

    def closed(self, job) -> str:
        """Why the cost and law routes are closed for the job ("" when they are not): a gated
        law has explained the participant earlier in the session (a gated participant's
        linear fit is good in spells, and a design for one such spell's cost did harm)."""
        if job.gated_since is None or not self.applies(job):
            return ""
        return (
            f"a law with a dead band has explained the participant since {job.gated_since:.0f}"
            f" s (the cost and law routes are closed); linear fit {job.fit:.2f}"
        )

    def cost(self) -> GatedLoopCost:
        """J_g over one pass of the track with a gated participant (built at first use)."""
        if self._cost is None:
            t = track_pass(self._config)
            self._cost = GatedLoopCost(t.Ad, t.Bd_h, t.Bd_a, t.Ed, t.w, t.Q_g, t.r, self._config.dt)
            rng = np.random.default_rng(np.random.SeedSequence([_NOISE_STREAM]))
            self._noise = rng.standard_normal((self.R, t.N))
        return self._cost

    def estimate(self, job) -> GatedLaw | None:
        """The gated law of the job's window of samples (columns x, u_h, end stop)."""
        s = job.samples
        n = s.shape[1] - 2
        return fit_gated_law(
            s[:, :n], s[:, n], s[:, n + 1] == 0, delays=self.delays, lags=self.lags
        )

    def run(self, job, outcome, rejected, why: str):
        """The model route's adaptation for ``job``; ``rejected()`` is the poor_fit verdict
        the job had (returned when the gated law does not explain the participant either),
        ``outcome(accepted, code, reason, design, eig, **figures)`` builds the rest."""
        law = self.estimate(job)
        if law is None or not (
            law.band > 0 and law.fit >= self.min_fit and law.fit - law.fit_linear >= MIN_FIT_GAIN
        ):
            return rejected()
        p = self.problem
        pred = p.prediction
        route = {"route": "model", "route_why": why}
        d, a, b = law.delay, law.lag, law.band
        said = (
            f"gated law: band {b:.3g} m, delay {d * self.dt:.2f} s, fit {law.fit:.2f} (linear"
            f" {law.fit_linear:.2f})"
        )

        def verdict(accepted, code, reason, design=None, eig=float("nan"), **kw):
            return outcome(
                accepted, code, f"{reason} (model route: {said})", design, eig, **route, **kw
            )

        cost = self.cost()
        K0 = np.asarray(job.K_a, float).reshape(1, -1)
        off = np.asarray(job.offline.K_a if job.offline is not None else K0, float).reshape(-1)
        step = newton_step(
            lambda K: cost(law.K, K, b, d, a), K0, off, rel_h=0.05, max_step=self.max_step
        )
        if step is None:
            return verdict(
                False, "design_failed", "the simulated loop diverged at the gain in force"
            )
        if not step.improves:
            return verdict(
                False, "no_improvement",
                f"model route: no step along J_g's Newton direction lowers J_g on the"
                f" simulated pass ({step.J0:.4g})",
            )  # fmt: skip
        K1, bounded = step.K_a, step.bounded
        design = LawDesign(
            Q_a=np.array(job.warm.Q_a, float),
            R_aa=np.eye(1),
            K_a=K1,
            K_h=law.K.copy(),
            J_g=float("nan"),
            iterations=1,
            evaluations=step.evaluations,
            converged=False,
            gradient=step.gradient.copy(),
            status=f"model route: a Newton step on J_g of the simulated pass ({said})",
            hess_inv=np.diag(1.0 / np.maximum(np.abs(step.curvature), 1e-12)),
            route="model",
        )
        # stability: the participant's linear law (outside the band), the automation alone
        eig = max(pred.abscissa(law.K, K1, d, a), pred.abscissa(np.zeros_like(law.K), K1, 0, 0.0))
        if not eig <= -p.margin:
            return verdict(
                False, "unstable",
                f"model route, stability guard: decay rate {eig:.3g} > -{p.margin:g}",
                design, eig,
            )  # fmt: skip
        # the guard: the gain at the estimate and one step of its uncertainty away, with
        # each realisation of the remnant, the band too
        lam, V = np.linalg.eigh(0.5 * (law.covariance + law.covariance.T))
        i = int(np.argmax(lam))
        dK = np.sqrt(max(lam[i], 0.0)) * V[:, i][None, :]
        db = BAND_SPREAD * b
        models = [(law.K, b), (law.K + dK, b), (law.K - dK, b), (law.K, b - db), (law.K, b + db)]
        noise = law.noise_std * self._noise
        R = noise.shape[0]
        K_h = np.vstack([np.repeat(K, 2 * R, 0) for K, _ in models])
        bands = np.concatenate([np.full(2 * R, bb) for _, bb in models])
        K_a = np.tile(np.vstack([np.repeat(K0, R, 0), np.repeat(K1, R, 0)]), (len(models), 1))
        Jm = cost(K_h, K_a, bands, d, a, np.tile(noise, (2 * len(models), 1)))
        Jm = Jm.reshape(len(models), 2, R)
        gains = Jm[:, 0] - Jm[:, 1]  # (models, realisations)
        mean, sd = gains.mean(1), gains.std(1)
        J_before = float(Jm[0, 0].mean())
        design = replace(design, J_g=float(Jm[0, 1].mean()))
        worst = float(np.min(mean - MIN_Z * sd)) if np.isfinite(gains).all() else float("-inf")
        figures = {
            "J_g_before": J_before,
            "J_g_gain": float(mean[0]),
            "J_g_spread": float(mean[0]) - worst,
        }
        if not (worst > 0 and mean[0] >= MIN_REL_GAIN * J_before):
            return verdict(
                False, "no_improvement",
                f"model route: predicted fall of J_g (simulated pass) {mean[0]:.3g}, worst"
                f" {worst:.3g} over the band, the gain and the remnant (means"
                f" {np.array2string(mean, precision=3)}, sd {np.array2string(sd, precision=3)})",
                design, eig, **figures,
            )  # fmt: skip
        return verdict(
            True,
            "trust_region" if bounded else "accepted",
            ("accepted, step bounded by model_max_step" if bounded else "accepted")
            + f" ({why}; J_g on the simulated pass {J_before:.4g} -> {design.J_g:.4g})",
            design,
            eig,
            **figures,
        )


class SampleWindow:
    """The last ``size`` samples (x, u_h, end stop), a ring (size 0: none kept)."""

    def __init__(self, size: int, n: int) -> None:
        self.size = size
        self._rows = np.zeros((size, n + 2))
        self._count = 0

    def add(self, x, u_h: float, end_stop: bool) -> None:
        if self.size:
            row = self._rows[self._count % self.size]
            row[:-2], row[-2], row[-1] = x, u_h, float(end_stop)
            self._count += 1

    def array(self) -> np.ndarray | None:
        """The window, oldest first (None: not kept or not full yet)."""
        W, m = self.size, self._count
        if W == 0 or m < W:
            return None
        i = m % W
        return np.concatenate([self._rows[i:], self._rows[:i]])
