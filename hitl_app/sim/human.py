"""The simulated participant: an LQ player or a tracker, with a person's delay, lag, remnant,
dead band and device.

It stands in for a person in pilots, tests and CI. Its *law* (``HumanConfig.law``) says what
it wants to do with the state it sees (``d`` ticks late, the reaction delay):

- ``lq``: its feedback Nash strategy for its *current* cost against the automation's
  *current* cost, ``c_k = -K_h x_{k-d}`` with ``(K_h, K_a) = Nash(Q_h(t), R_hh; Q_a(t), 1)``;
- ``tracker``: the manual-control literature's compensatory operator, which watches only the
  tip's deviation: ``c = g (1 + T_L s) / (1 + T_I s) e^(-d dt s) (-d_m)`` (gain
  ``tracker_gain``, lead ``tracker_lead_s``, lag ``tracker_lag_s``), the lead-lag discretised
  by backward differences (``s = (1 - z^-1) / dt``: no ringing, unit gain at rest)::

      y_k = (T_I y_{k-1} + (dt + T_L) e_k - T_L e_{k-1}) / (dt + T_I),  e_k = -d_m,k-d
      c_k = g(t) y_k

A person's limits then stand between that wish and the device, for either law::

    c_k   = 0 if |d_m,k-d| < dead_band_m, else c_k + n_k   dead band; remnant n
    v_k   = a v_{k-1} + (1 - a) c_k,  a = e^(-dt/T)          neuromuscular lag T (lag_s)
    u_h,k = clip(v_k, -u_max, u_max)                         a stick or slider with end stops,
    u_h,k = keyboard_ramp(u_h,k-1, key(v_k))                 or arrow keys (|v_k| > threshold)

Inside the dead band the participant does nothing (no remnant either): with no lag its input
is exactly 0 there, with a lag it relaxes to 0 at the lag's rate.

The LQ reading reproduces the paper's gain after the change (both players re-equilibrate:
``K_h = [0.72, -0.38, -1.14]`` for ``Q_h,ch`` against the old ``Q_a``; the human's plain best
response to the old ``K_a`` would give ``[0.66, -0.34, -1.03]``, which the paper does not
report). The cost (an LQ player) or the gain (a tracker) follows ``HumanConfig.schedule``:
a step at each entry's ``t_s``, or with ``ramp_s`` a linear change over that time (of every
entry of ``Q_h``, or of the gain). A tracker has no cost: ``Q_h`` entries do not move it, and
its :attr:`K` (for the record) is its static gain ``[g, 0, 0]`` on the state. The remnant
``n`` is white or first-order (``noise_corr_s``) Gaussian from the participant's own seeded
stream (it runs on inside the dead band). The named participant models
(``hitl_app/presets/participants``: ``ideal``, ``typical``, ``keyboard``, ``tracker``,
``crossover``) set law, delay, lag, remnant and device with their sources. :attr:`saturated`
says whether the last input sat at the device's end stop (the sample a live device flags
``clamped``). Deterministic: the same seed gives the same inputs.
"""

from __future__ import annotations

import math
from collections import deque

import numpy as np

from hitl_app.config import HumanConfig, InputConfig
from hitl_app.games import NashSolution, solve_nash
from hitl_app.sim.devices import keyboard_ramp


class SimulatedHuman:
    """A simulated participant (module docstring).

    Parameters
    ----------
    config : HumanConfig
    A, B_h, B_a : the continuous-time game (n x n, n x 1, n x 1)
    dt : float, tick length in s
    seed : int, seed of the motor noise
    keys : InputConfig, optional
        The keyboard's full scale and ramp rates, for ``config.device == "keyboard"``
        (default: ``InputConfig()``'s).
    """

    def __init__(
        self,
        config: HumanConfig,
        A: np.ndarray,
        B_h: np.ndarray,
        B_a: np.ndarray,
        *,
        dt: float,
        seed: int,
        keys: InputConfig | None = None,
    ) -> None:
        self.config = config
        self.A = np.asarray(A, float)
        self.B = [np.asarray(B_h, float).reshape(-1, 1), np.asarray(B_a, float).reshape(-1, 1)]
        self.n = self.A.shape[0]
        self.dt = float(dt)
        self.rng = np.random.default_rng(np.random.SeedSequence([int(seed), 0x48554D]))
        self.delay_ticks = int(round(config.reaction_delay_s / self.dt))
        self._history: deque[np.ndarray] = deque(maxlen=self.delay_ticks + 1)
        self._noise = 0.0
        self._lag_a = math.exp(-self.dt / config.lag_s) if config.lag_s > 0 else 0.0
        self._v = 0.0  # the command after the neuromuscular lag
        self._u = 0.0  # the device's output (the keyboard ramps from it)
        self.keys = keys if keys is not None else InputConfig()
        self.saturated = False
        self._alpha = math.exp(-self.dt / config.noise_corr_s) if config.noise_corr_s > 0 else 0.0
        self._Q_h = np.asarray(config.Q_h, float)
        self._Q_a: np.ndarray | None = None
        self._nash: NashSolution | None = None
        self.K = np.zeros((1, self.n))
        self.tracker = config.law == "tracker"
        self._gain = float("nan")  # a tracker's gain in force
        # a tracker's lead-lag (module docstring): y_k = b0 e_k + b1 e_{k-1} + a1 y_{k-1}
        T_L, T_I = config.tracker_lead_s, config.tracker_lag_s
        den = self.dt + T_I
        self._ll = ((self.dt + T_L) / den, -T_L / den, T_I / den)
        self._e: float | None = None  # the lead-lag's last input and output
        self._y = 0.0

    def cost_at(self, t: float) -> np.ndarray:
        """diag(Q_h) in force at time t (linear along a ramp)."""
        q = np.asarray(self.config.Q_h, float)
        for change in self.config.schedule:
            if change.Q_h is None:
                continue
            if t >= change.t_s:
                new = np.asarray(change.Q_h, float)
                if change.ramp_s > 0 and t < change.t_s + change.ramp_s:
                    new = q + (t - change.t_s) / change.ramp_s * (new - q)
                q = new
        return q

    def gain_at(self, t: float) -> float:
        """A tracker's gain in force at time t (linear along a ramp)."""
        g = float(self.config.tracker_gain)
        for change in self.config.schedule:
            if change.tracker_gain is None:
                continue
            if t >= change.t_s:
                new = float(change.tracker_gain)
                if change.ramp_s > 0 and t < change.t_s + change.ramp_s:
                    new = g + (t - change.t_s) / change.ramp_s * (new - g)
                g = new
        return g

    @property
    def q(self) -> np.ndarray:
        """diag(Q_h) in force now."""
        return self._Q_h.copy()

    @property
    def nash(self) -> NashSolution | None:
        return self._nash

    def respond_to(self, t: float, q_a: np.ndarray) -> bool:
        """Re-equilibrate if the own cost (at t) or the automation's cost changed.

        Returns True when the gain changed. A tracker has no cost: it takes its gain in force
        at t (and keeps ``nash`` None).
        """
        if self.tracker:
            g = self.gain_at(t)
            if g == self._gain:
                return False
            self._gain = g
            self.K = np.zeros((1, self.n))
            self.K[0, 0] = g
            return True
        q_h = self.cost_at(t)
        q_a = np.asarray(q_a, float)
        if (
            self._nash is not None
            and np.array_equal(q_h, self._Q_h)
            and self._Q_a is not None
            and np.array_equal(q_a, self._Q_a)
        ):
            return False
        self._nash = solve_nash(
            self.A,
            self.B,
            [np.diag(q_h), np.diag(q_a)],
            [np.array([[self.config.R_hh]]), np.eye(1)],
            K0=self._nash,
        )
        self._Q_h, self._Q_a = q_h, q_a.copy()
        self.K = self._nash.K[0]
        return True

    def wanted(self, x: np.ndarray) -> float:
        """The input the participant wants at this tick, after delay, remnant and lag (``v_k``
        of the module docstring); call once a tick (it advances the participant's state)."""
        cfg = self.config
        self._history.append(np.array(x, float))
        seen = self._history[0]
        if self.tracker:
            e = -float(seen[0])
            b0, b1, a1 = self._ll
            self._y = (
                b0 * e
                + b1 * (e if self._e is None else self._e)
                + a1 * (e if self._e is None else self._y)
            )
            self._e = e
            c = self._gain * self._y
        else:
            c = -float(self.K[0] @ seen)
        std = cfg.noise_std
        if std > 0:
            e = self.rng.standard_normal()
            if self._alpha > 0:
                self._noise = self._alpha * self._noise + math.sqrt(1 - self._alpha**2) * std * e
            else:
                self._noise = std * e
            c += self._noise
        if cfg.dead_band_m > 0 and abs(float(seen[0])) < cfg.dead_band_m:
            c = 0.0  # inside the dead band: no input, no remnant
        a = self._lag_a
        self._v = a * self._v + (1.0 - a) * c
        return self._v

    def key(self, v: float) -> int:
        """The arrow key a keyboard participant holds for the wanted input v: -1, 0 or +1."""
        th = self.config.keyboard_threshold
        return (v > th) - (v < -th)

    def act(self, x: np.ndarray) -> float:
        """u_h for the state x of this tick (seen with the reaction delay, module docstring)."""
        cfg = self.config
        v = self.wanted(x)
        if cfg.device == "keyboard":
            k = self.keys
            u = keyboard_ramp(
                self._u,
                self.key(v),
                self.dt,
                full_scale=k.keyboard_step,
                rise_per_s=k.keyboard_rise_per_s,
                fall_per_s=k.keyboard_fall_per_s,
            )
            self.saturated = abs(u) >= k.keyboard_step
        else:
            u = v
            self.saturated = cfg.u_max is not None and abs(u) > cfg.u_max
            if self.saturated:
                u = math.copysign(cfg.u_max, u)
        self._u = u
        return u
