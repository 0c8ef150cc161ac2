"""The oracle for a participant the LQ game does not describe: the best fixed automation for
the participant's known law after each change, found by a search on the track.

For an LQ player who changes its cost by a step the oracle re-designs at once with the true
cost (``hitl_app.sim.controller``, the paper's design). For a tracker, a dead band, the arrow
keys or a cost that drifts (``ramp_s``) there is no cost the design could be handed, or the
design's criterion (x0' P_g x0 for a linear Nash player) is not what the participant incurs.
Then the oracle is the automation that is best *in hindsight of the law*::

    design_i = argmin  J_g incurred over [t_i, t_{i+1})  with the participant's law in the loop
               design

(``t_i`` the schedule's changes, the run's end closing the last), found by Nelder-Mead on a
simulation of that stretch of the run: the same track, plant, participant model (law, delay,
lag, dead band, end stop, keyboard, ramps) and the participant's state at ``t_i``, reached with
the designs before. By default the simulation is the run itself: the participant's remnant
is the run's own realisation, so the oracle is the best fixed automation *this run* could
have had after the change (an upper bound on any fixed design, in hindsight of the noise as
well as the law), and the J_g the run incurs after the change is the search's own figure:
never above the fixed automation's, which is where the search starts. (``realisations=R``
averages R realisations of the remnant of the search's own instead, the best design in
expectation; with on/off keys one 60 s realisation differs from the next by some 8 % in J_g,
and a design found so can be worse than the fixed one in the run.) Designs searched:

- ``K_a`` itself (3 numbers), the participant answering the cost in force (a tracker answers
  none);
- for an LQ-law participant (dead band, keyboard, drift) also ``ln q_a`` (3 numbers): it
  answers the automation's cost Q_a, and ``K_a`` is the Nash gain of ``(Q_h after the change,
  Q_a)``; the better of the two searches and the design in force is kept.

The oracle's design is never checked by the estimate's guard: it is the participant's known
law that decides, not the estimate. :func:`oracle_plan` returns the designs and their
search's figures; the controller puts each in force at its time.
"""

from __future__ import annotations

import copy
from dataclasses import dataclass, replace

import numpy as np
from scipy.optimize import minimize

from hitl_app.config import SessionConfig
from hitl_app.errors import NashError
from hitl_app.games import AutomationDesign, DelayedLoop, solve_nash, zoh
from hitl_app.sim import metrics
from hitl_app.sim.human import SimulatedHuman
from hitl_app.sim.plant import VehicleManipulator
from hitl_app.sim.track import Track, build_track

__all__ = ["OracleDesign", "due_design", "needs_search", "oracle_plan"]

_REMNANT_STREAM = 0x4F52434C  # "ORCL": the search's own realisation of the remnant
_PENALTY = 1e12  # J_g of a loop that diverged or had no equilibrium


def needs_search(config: SessionConfig) -> bool:
    """Whether the oracle searches (module docstring): a tracker, a dead band, the keyboard
    or a ramped change; False for an LQ player with step changes (the paper's oracle)."""
    h = config.human
    return (
        h.law == "tracker"
        or h.dead_band_m > 0
        or h.device == "keyboard"
        or any(c.ramp_s > 0 for c in h.schedule)
    )


@dataclass(frozen=True)
class OracleDesign:
    """One design of the oracle, in force from ``t_s`` on."""

    t_s: float
    tick: int  # the first tick with this design in force
    design: AutomationDesign
    variable: str  # "K_a" or "ln q_a"
    J_g: float  # J_g incurred over its stretch in the search's simulation
    J_g_offline: float  # the design in force before (the fixed one's at the first change)
    evaluations: int  # simulations of the stretch


class _Stretch:
    """Simulations of the run's ticks ``k0 .. k1 - 1`` from a given participant and state."""

    def __init__(self, config: SessionConfig, track: Track) -> None:
        self.config = config
        self.dt = config.dt
        self.ticks = int(round(config.scenario.duration_s / self.dt))
        # the disturbance of every tick, as the run takes it (Track.disturbance tick by tick)
        self.w = np.zeros((self.ticks, 2))
        for k in range(self.ticks):
            track.disturbance(k * self.dt, (k + 1) * self.dt, out=self.w[k])
        self.plant = VehicleManipulator.from_config(config)
        self.u_a_max = config.controller.u_a_max
        g = config.game
        self.Q_g, self.R_g = g.Q_g, g.R_g
        # the ticks at which the participant's cost or gain can change (a step's tick, a
        # ramp's ticks): elsewhere, with the automation's cost fixed, it keeps its gain
        t = np.arange(self.ticks) * self.dt
        self.moving = np.zeros(self.ticks, bool)
        self._memo: dict[bytes, dict] = {}
        for c in config.human.schedule:
            self.moving |= (t >= c.t_s - self.dt) & (t <= c.t_s + c.ramp_s + self.dt)

    def run(self, human: SimulatedHuman, x: np.ndarray, k0: int, k1: int, K_a, q_a):
        """(J_g incurred, the participant and the state at k1); the participant is changed."""
        plant = self.plant
        x = plant.reset(x0=x)
        K = np.asarray(K_a, float).reshape(-1)
        n = k1 - k0
        xs, uh, ua = np.empty((n, x.size)), np.empty(n), np.empty(n)
        moving = self.moving
        # an LQ player's equilibria along a ramp, for one cost of the automation: the same in
        # every simulation of a search over K_a (a Nash solve a tick otherwise)
        memo = self._memo.setdefault(np.asarray(q_a, float).tobytes(), {})
        if len(self._memo) > 4:  # (a search over ln q_a: a new cost each time)
            self._memo.clear()
            memo = self._memo.setdefault(np.asarray(q_a, float).tobytes(), {})
        lq = not human.tracker
        for i, k in enumerate(range(k0, k1)):
            if i == 0 or moving[k]:
                hit = memo.get(k) if lq and i > 0 else None
                if hit is None:
                    human.respond_to(k * self.dt, q_a)
                    if lq:
                        memo[k] = (human._nash, human._Q_h, human._Q_a, human.K)
                else:
                    human._nash, human._Q_h, human._Q_a, human.K = hit
            u_h = human.act(x)
            u_a = -float(K @ x)
            if self.u_a_max is not None:
                u_a = min(max(u_a, -self.u_a_max), self.u_a_max)
            xs[i], uh[i], ua[i] = x, u_h, u_a
            try:
                x = plant.step(u_h, u_a, self.w[k])
            except Exception:  # (PlantError: the state left the finite numbers)
                return _PENALTY, human, x
            if not abs(x[0]) + abs(x[1]) + abs(x[2]) < 1e3:  # diverged: no need to go on
                return _PENALTY, human, x
        J = metrics.incurred_global_cost(xs, uh, ua, Q_g=self.Q_g, R_g=self.R_g, dt=self.dt)
        return J, human, x


def due_design(plan: list[OracleDesign], i: int, tick: int) -> tuple[OracleDesign | None, int]:
    """(the plan's design in force from ``tick`` on, or None when none starts there; the
    index of the next design) for a plan whose designs before ``i`` are in force already."""
    if i >= len(plan) or tick < plan[i].tick:
        return None, i
    while i + 1 < len(plan) and tick >= plan[i + 1].tick:
        i += 1
    return plan[i], i + 1


def oracle_plan(
    config: SessionConfig,
    offline: AutomationDesign,
    *,
    track: Track | None = None,
    max_evaluations: int = 60,
    realisations: int = 0,
) -> list[OracleDesign]:
    """The oracle's designs, one per change of the schedule (module docstring); ``offline``
    is the fixed mode's design, in force before the first change and the search's start."""
    cfg = config
    track = track if track is not None else build_track(cfg.scenario, cfg.seed)
    sim = _Stretch(cfg, track)
    g = cfg.game.matrices()
    A, B = g["A"], g["B"]
    human = SimulatedHuman(cfg.human, A, B[0], B[1], dt=sim.dt, seed=cfg.seed, keys=cfg.input)
    x = VehicleManipulator.from_config(cfg).reset(seed=cfg.seed)
    times = [c.t_s for c in cfg.human.schedule]
    starts = [min(sim.ticks, int(round(t / sim.dt))) for t in times]
    plan: list[OracleDesign] = []
    design = offline
    k = 0
    R = [np.array([[cfg.human.R_hh]]), np.eye(1)]
    tracker = cfg.human.law == "tracker"
    stab = _Stability(cfg)
    for i, (t_s, k0) in enumerate(zip(times, starts, strict=True)):
        _, human, x = sim.run(human, x, k, k0, design.K_a, design.q_a)
        k = k0
        k1 = starts[i + 1] if i + 1 < len(starts) else sim.ticks
        if k1 <= k0:
            continue
        change = cfg.human.schedule[i]
        q_after = human.cost_at(t_s + change.ramp_s)

        # the stretch's start, once for each remnant realisation the search averages over
        starts_r = (
            [(human, x)]
            if realisations == 0
            else [(_reseeded(human, cfg.seed, r), x) for r in range(realisations)]
        )

        def run(K_a, q_a, starts_r=starts_r, k0=k0, k1=k1):
            return float(
                np.mean([sim.run(copy.deepcopy(h), x0, k0, k1, K_a, q_a)[0] for h, x0 in starts_r])
            )

        # the design in force (the fixed automation's, at the first change) is the start
        J0 = run(design.K_a, design.q_a)
        best = (J0, design.K_a, design.q_a, None, "the design in force")
        evaluations = 1
        # K_a itself, the participant answering the cost in force (a tracker answers none)
        if tracker:
            gain = human.gain_at(t_s + change.ramp_s)
            stable = lambda K_a, gain=gain: stab.tracker(gain, K_a)  # noqa: E731
        else:
            K_h = solve_nash(A, B, [np.diag(q_after), design.Q_a], R, K0=design.nash).K[0]
            stable = lambda K_a, K_h=K_h: stab.lq(K_h, K_a)  # noqa: E731

        def by_gain(z, q=design.q_a, stable=stable):
            K_a = z.reshape(1, -1)
            return run(K_a, q) if stable(K_a) else _PENALTY

        z, J, nfev = _search(
            by_gain,
            design.K_a.reshape(-1),
            np.maximum(0.3 * np.abs(design.K_a.reshape(-1)), 0.2),
            J0,
            max_evaluations,
        )
        evaluations += nfev
        if J < best[0]:
            best = (J, z.reshape(1, -1), design.q_a, None, "K_a")
        if not tracker:
            # ln q_a: the participant answers Q_a, the automation applies its Nash gain
            def nash(z, q_after=q_after, nash0=design.nash):
                return solve_nash(A, B, [np.diag(q_after), np.diag(np.exp(z))], R, K0=nash0)

            def by_cost(z):
                try:
                    sol = nash(z)
                except (NashError, np.linalg.LinAlgError, ValueError):
                    return _PENALTY
                if not stab.lq(sol.K[0], sol.K[1]):
                    return _PENALTY
                return run(sol.K[1], np.exp(z))

            z0 = np.log(np.maximum(design.q_a, 1e-9))
            z, J, nfev = _search(by_cost, z0, np.ones_like(z0), J0, max_evaluations)
            evaluations += nfev
            if J < best[0]:
                sol = nash(z)
                best = (J, sol.K[1], np.exp(z), sol, "ln q_a")
        J, K_a, q_a, sol, variable = best
        design = replace(
            design,
            Q_a=np.diag(q_a),
            K_a=np.asarray(K_a, float).reshape(1, -1).copy(),
            K_h=design.K_h if sol is None else sol.K[0].copy(),
            nash=design.nash if sol is None else sol,
            J_g=float("nan"),
            status=f"oracle: best fixed design after the change at {t_s:g} s, by search"
            f" ({variable}; {evaluations} simulations)",
        )
        plan.append(OracleDesign(t_s, k0, design, variable, J, J0, evaluations))
    return plan


class _Stability:
    """Whether a design keeps the participant's linear law stable, by the controller's
    stability margin: a search over a stretch of finite length cannot see a slowly growing
    mode that the stretch happens not to excite (one tick's difference then makes it blow
    up). The linear law is the tracker's (gain, lead-lag, delay, neuromuscular lag) or an
    LQ player's Nash gain with its delay and lag; the dead band and the keys are left out of
    this check (they are in the simulation)."""

    def __init__(self, config: SessionConfig) -> None:
        h = config.human
        self.dt = config.dt
        g = config.game.matrices()
        self.Phi, self.Gamma = zoh(g["A"], g["B"], self.dt)
        self.d = int(round(h.reaction_delay_s / self.dt))
        self.a = float(np.exp(-self.dt / h.lag_s)) if h.lag_s > 0 else 0.0
        self.margin = config.controller.stability_margin
        self.rho = float(np.exp(-self.margin * self.dt))
        T_L, T_I = h.tracker_lead_s, h.tracker_lag_s
        den = self.dt + T_I
        self.ll = ((self.dt + T_L) / den, -T_L / den, T_I / den)
        self.loop = DelayedLoop(self.Phi, self.Gamma, [1, 1], [self.d, 0], self.dt, [self.a, 0.0])

    def lq(self, K_h, K_a) -> bool:
        return self.loop.abscissa([K_h, K_a]) <= -self.margin

    def tracker(self, gain: float, K_a) -> bool:
        """The loop z = [x, d_m at k-1 .. k-d, e_{k-1}, y_{k-1}, v_{k-1}] of the tracker's
        law (hitl_app.sim.human) with u_a = -K_a x: spectral radius within the margin."""
        n, d = self.Phi.shape[0], self.d
        b0, b1, a1 = self.ll
        a = self.a
        K = np.asarray(K_a, float).reshape(-1)
        size = n + d + 3
        F = np.zeros((size, size))
        for j in range(size):
            z = np.zeros(size)
            z[j] = 1.0
            x, hist, e1, y1, v1 = z[:n], z[n : n + d], z[n + d], z[n + d + 1], z[n + d + 2]
            e = -(x[0] if d == 0 else hist[d - 1])
            y = b0 * e + b1 * e1 + a1 * y1
            v = a * v1 + (1 - a) * gain * y
            out = np.zeros(size)
            out[:n] = self.Phi @ x + self.Gamma[0][:, 0] * v - self.Gamma[1][:, 0] * (K @ x)
            if d:
                out[n] = x[0]
                out[n + 1 : n + d] = hist[: d - 1]
            out[n + d], out[n + d + 1], out[n + d + 2] = e, y, v
            F[:, j] = out
        return float(np.max(np.abs(np.linalg.eigvals(F)))) <= self.rho


def _reseeded(human: SimulatedHuman, seed: int, r: int) -> SimulatedHuman:
    """A copy of the participant whose remnant from now on is the search's realisation r."""
    h = copy.deepcopy(human)
    h.rng = np.random.default_rng(np.random.SeedSequence([int(seed), _REMNANT_STREAM, r]))
    return h


def _search(cost, z0: np.ndarray, steps: np.ndarray, J0: float, max_evaluations: int):
    """Nelder-Mead from z0 (its simplex ``steps`` wide), J0 = cost(z0): (z, J, evaluations)."""
    res = minimize(
        cost,
        z0,
        method="Nelder-Mead",
        options={
            "initial_simplex": np.vstack([z0, z0 + np.diag(steps)]),
            "maxfev": max_evaluations,
            "xatol": 1e-3,
            "fatol": 1e-4 * J0 if J0 < _PENALTY else 1e-3,
        },
    )
    return np.asarray(res.x, float), float(res.fun), int(res.nfev)
