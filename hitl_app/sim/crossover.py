"""McRuer's crossover model, fitted to this plant with the automation in the loop.

The manual-control literature's rule (McRuer & Jex 1967, "A review of quasi-linear pilot
models", IEEE Trans. Human Factors in Electronics HFE-8(3); McRuer 1974, "Mathematical
models of human pilot behavior", AGARDograph 188): an operator who closes a compensatory loop
around a controlled element ``Y_c`` adapts the equalisation of their describing function

    Y_p(s) = K_p (1 + T_L s) / (1 + T_I s) e^(-tau s) / (1 + T_N s)

so that near the crossover frequency the open loop looks like an integrator with a delay,

    Y_p(jw) Y_c(jw) ~ w_c e^(-j w tau_e) / (jw),

with a crossover frequency ``w_c`` of 2-5 rad/s for such tasks (lower for harder elements)
and a phase margin of some 20-60 degrees. Here the participant sees the tip's deviation
``d_m`` and steers its velocity, with the automation's offline design in the loop, so the
element is

    Y_c(s) = e_1' (s I - A + B_a K_a)^-1 B_h

(``hitl_app.sim.plant``: about 0.09 at -54 degrees at 2.5 rad/s, between a gain and an
integrator). :func:`fit_crossover` finds the equalisation ``K_p, T_L, T_I`` whose open loop
without the operator's limitations (``tau``, ``T_N``) is closest to ``w_c / (jw)`` over a
band around ``w_c`` (least squares on the complex log), and :func:`loop_margins` measures the
crossover frequency and phase margin of the whole open loop, delay and neuromuscular lag
included. The ``crossover`` participant model (``hitl_app/presets/participants``) holds the
fit's numbers; a test recomputes them.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.optimize import brentq, least_squares

from hitl_app.config import SessionConfig

__all__ = ["CrossoverFit", "controlled_element", "fit_crossover", "loop_margins", "operator"]


@dataclass(frozen=True)
class CrossoverFit:
    """The operator's equalisation: ``tracker_gain`` K_p, ``tracker_lead_s`` T_L and
    ``tracker_lag_s`` T_I."""

    gain: float
    lead_s: float
    lag_s: float


def controlled_element(config: SessionConfig, K_a: np.ndarray, omega) -> np.ndarray:
    """``Y_c(jw) = e_1' (jw I - A + B_a K_a)^-1 B_h``: from u_h to d_m with the automation's
    gain K_a (1 x n) in the loop, at the frequencies ``omega`` (rad/s)."""
    g = config.game.matrices()
    A_cl = g["A"] - g["B"][1] @ np.asarray(K_a, float).reshape(1, -1)
    B_h = g["B"][0]
    n = A_cl.shape[0]
    return np.array([np.linalg.solve(1j * w * np.eye(n) - A_cl, B_h)[0, 0] for w in omega])


def operator(omega, *, gain, lead_s, lag_s, delay_s=0.0, neuromuscular_s=0.0) -> np.ndarray:
    """``Y_p(jw)`` of the module docstring at the frequencies ``omega``."""
    s = 1j * np.asarray(omega, float)
    return (
        gain * (1 + lead_s * s) / (1 + lag_s * s) * np.exp(-delay_s * s) / (1 + neuromuscular_s * s)
    )


def fit_crossover(
    config: SessionConfig, K_a: np.ndarray, *, omega_c: float = 2.5, band: float = 2.5
) -> CrossoverFit:
    """The equalisation whose ``Y_p Y_c`` (without delay and neuromuscular lag) is closest
    to ``omega_c / (jw)`` over ``omega_c / band .. omega_c * band`` (module docstring)."""
    omega = omega_c * np.logspace(-np.log10(band), np.log10(band), 41)
    Y_c = controlled_element(config, K_a, omega)
    target = np.log(omega_c / (1j * omega))

    def residual(p):
        k, t_l, t_i = np.exp(p)
        r = np.log(operator(omega, gain=k, lead_s=t_l, lag_s=t_i) * Y_c) - target
        return np.concatenate([r.real, r.imag])

    sol = least_squares(residual, np.log([1.0 / abs(Y_c[20]) / 2, 0.1, 0.5]), xtol=1e-12)
    k, t_l, t_i = np.exp(sol.x)
    return CrossoverFit(float(k), float(t_l), float(t_i))


def loop_margins(config: SessionConfig, K_a: np.ndarray, human=None) -> tuple[float, float]:
    """(crossover frequency rad/s, phase margin degrees) of the open loop ``Y_p Y_c`` of the
    tracker ``human`` (default ``config.human``: gain, lead, lag, reaction delay and
    neuromuscular lag) around the element with the automation's gain K_a."""
    h = config.human if human is None else human

    def L(w):
        y_p = operator(
            [w],
            gain=h.tracker_gain,
            lead_s=h.tracker_lead_s,
            lag_s=h.tracker_lag_s,
            delay_s=h.reaction_delay_s,
            neuromuscular_s=h.lag_s,
        )
        return (y_p * controlled_element(config, K_a, [w]))[0]

    grid = np.logspace(-1, 2, 600)
    mag = np.array([abs(L(w)) for w in grid])
    above = np.flatnonzero(mag >= 1.0)
    if len(above) == 0 or above[-1] == len(grid) - 1:
        raise ValueError("the open loop has no crossover in 0.1 .. 100 rad/s")
    i = above[-1]  # the last crossing from above: the loop's crossover
    w_c = brentq(lambda w: abs(L(w)) - 1.0, grid[i], grid[i + 1], xtol=1e-12)
    phase = np.degrees(np.angle(L(w_c) * np.exp(1j * w_c * h.reaction_delay_s)))
    phase -= np.degrees(w_c * h.reaction_delay_s)  # the delay's phase, unwrapped
    return float(w_c), float(180.0 + phase)
