r"""The linear vehicle-manipulator in its error frame, discretised exactly (zero-order hold).

Model (paper section 4, with the references as a disturbance)::

    x' = A x + B_h u_h + B_a u_a + E w(t)

    A   = [[-0.1, 0, 0  ],    B_h = [0.85, 0, 0]',    B_a = [1.95, 0, 1.25]',
           [ 0,   0, 0.9],
           [ 0,   0, 0  ]]    E   = [[-1, 0], [0, 0], [0, -1]]

(``A``, ``B_h`` and ``B_a`` come from :class:`~hitl_app.config.GameConfig`; ``E`` is fixed by
the meaning of the states.)

States, inputs and disturbance
------------------------------
=====  =======  ======  ==========================================================
index  name     unit    meaning
=====  =======  ======  ==========================================================
x[0]   d_m      m       lateral deviation of the manipulator tip from its reference
                        (positive: tip left of the reference)
x[1]   d_v      m       lateral deviation of the vehicle from the road centre line
                        (positive: vehicle left of the centre)
x[2]   psi      rad     heading of the vehicle relative to the road tangent
                        (positive: turned counter-clockwise, to the left)
u_h    --       1       human: lateral velocity command of the manipulator;
                        one unit moves the tip at 0.85 m/s
u_a    --       1       automation: steering (yaw-rate) command; one unit turns the
                        vehicle at 1.25 rad/s and swings the tip at 1.95 m/s
w[0]   dr_m/dt  m/s     rate of change of the reference offset r_m(s(t))
w[1]   v kappa  rad/s   rate of turn of the road tangent, d theta(s(t)) / dt
=====  =======  ======  ==========================================================

Sign convention, screen and devices
-----------------------------------
The participant's view looks straight down with the road's heading up the screen, so the
road's left normal, along which ``d_m``, ``d_v`` and ``r_m`` are measured, points to the
screen's LEFT: ``d_m > 0`` is drawn left of the reference and ``u_h > 0`` moves the tip left.
A person's device is mapped the other way round, once, in :mod:`hitl_app.session.steering`
(``U_H_PER_RIGHT = -1``): the slider pushed right, the → key or the stick pushed right give
``u_h < 0`` and move the tip to the RIGHT on the screen. The model, the simulated participant
and the paper's maths work in ``u_h`` as defined here and never see the device's sign.

Derivation
----------
Let the vehicle drive at constant speed ``v`` (= ``A[1][2]`` = 0.9 m/s) along the road, its
arc length ``s = v t``, and let ``theta(s)`` be the road's tangent angle, ``kappa(s)`` its
curvature (``hitl_app.sim.track``); lateral offsets are measured along the road's left normal.

* Vehicle. Its heading is ``theta(s) + psi``; it turns at the commanded yaw rate
  ``1.25 u_a`` while the road tangent turns at ``d theta/dt = v kappa``, so
  ``psi' = 1.25 u_a - v kappa``. Its lateral offset grows with the heading error,
  ``d_v' = v sin psi ~ v psi`` (small angles): the row ``[0, 0, 0.9]`` of ``A``.
* Manipulator. The tip sits at the lateral offset ``n_tip`` from the road centre and its
  reference at ``r_m(s)``, so ``d_m = n_tip - r_m``. The tip moves at
  ``n_tip' = -0.1 d_m + 0.85 u_h + 1.95 u_a``: the arm's slow passive relaxation toward the
  reference (time constant 10 s, the paper's ``A[0][0]``), the human's velocity command, and
  the swing of the arm when the vehicle yaws (a lever of 1.95 / 1.25 = 1.56 m times the yaw
  rate). As in the paper, the tip's lateral position is taken relative to the road: the
  vehicle's lateral drift ``d_v`` and heading ``psi`` do not move it. Hence
  ``d_m' = n_tip' - dr_m/dt = -0.1 d_m + 0.85 u_h + 1.95 u_a - dr_m/dt``.

With ``w = [dr_m/dt, v kappa]`` this is the model above with ``E = [[-1, 0], [0, 0], [0, -1]]``.
The world picture (:func:`world_pose`) is drawn from exactly these definitions, so what a
participant sees is the error-frame state: the tip at ``r_m(s) + d_m`` and the vehicle at
``d_v`` beside the centre line, heading ``theta(s) + psi``.

Discretisation
--------------
Inputs and disturbance are held over a tick of ``dt = 1 / rate_hz`` (zero-order hold). With
``M = [[A, B_h, B_a, E], [0, 0, 0, 0]]`` (7 x 7), ``expm(M dt) = [[Ad, Bd_h, Bd_a, Ed], [0, I]]``
and ``x[k+1] = Ad x[k] + Bd_h u_h[k] + Bd_a u_a[k] + Ed w[k]`` is exact for held values.
``Track.disturbance(t_k, t_k+1)`` gives the exact tick average of ``w``, so the integral of the
disturbance over every tick (and so over any span) is exact; only its shape within a tick is
flattened (a sudden reference step is spread over one tick).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np
from scipy.linalg import expm

from hitl_app.config import GameConfig
from hitl_app.errors import ConfigError, PlantError, ShapeError

if TYPE_CHECKING:
    from hitl_app.config import SessionConfig
    from hitl_app.sim.track import Track

STATE_NAMES: tuple[str, str, str] = ("d_m", "d_v", "psi")
STATE_UNITS: tuple[str, str, str] = ("m", "m", "rad")
DISTURBANCE_NAMES: tuple[str, str] = ("dr_m/dt", "v*kappa")
DISTURBANCE_UNITS: tuple[str, str] = ("m/s", "rad/s")

#: Disturbance input matrix: ``d_m' -= dr_m/dt``, ``psi' -= v kappa``.
E_MATRIX = np.array([[-1.0, 0.0], [0.0, 0.0], [0.0, -1.0]])
E_MATRIX.setflags(write=False)


@dataclass(frozen=True)
class ContinuousModel:
    """``x' = A x + B_h u_h + B_a u_a + E w``.

    Attributes
    ----------
    A : ndarray, shape (3, 3)
    B_h, B_a : ndarray, shape (3,)
        Input columns of the human and the automation.
    E : ndarray, shape (3, 2)
        Disturbance input matrix (:data:`E_MATRIX`).
    speed : float
        The vehicle speed the model implies, ``A[1, 2]``, m/s.
    """

    A: np.ndarray
    B_h: np.ndarray
    B_a: np.ndarray
    E: np.ndarray

    @property
    def speed(self) -> float:
        return float(self.A[1, 2])


@dataclass(frozen=True)
class DiscreteModel:
    """``x[k+1] = Ad x[k] + Bd_h u_h[k] + Bd_a u_a[k] + Ed w[k]`` at step ``dt`` [s].

    Attributes
    ----------
    Ad : ndarray, shape (3, 3)
    Bd_h, Bd_a : ndarray, shape (3,)
    Ed : ndarray, shape (3, 2)
    dt : float
    """

    Ad: np.ndarray
    Bd_h: np.ndarray
    Bd_a: np.ndarray
    Ed: np.ndarray
    dt: float

    @property
    def Bd(self) -> list[np.ndarray]:
        """Input columns per player as (3, 1) arrays, in player order (human, automation)."""
        return [self.Bd_h.reshape(-1, 1), self.Bd_a.reshape(-1, 1)]


def continuous_matrices(game: GameConfig) -> ContinuousModel:
    """The continuous model of ``game``: ``A``, ``B_h``, ``B_a`` from the config, ``E`` fixed.

    Raises
    ------
    ShapeError
        If the game is not the three-state vehicle-manipulator (``E`` needs the states
        ``[d_m, d_v, psi]``).
    """
    if game.n != 3:
        raise ShapeError(f"the vehicle-manipulator has 3 states [d_m, d_v, psi], got n = {game.n}")
    m = game.matrices()
    return ContinuousModel(
        A=m["A"], B_h=m["B"][0].ravel(), B_a=m["B"][1].ravel(), E=E_MATRIX.copy()
    )


def discretize_zoh(model: ContinuousModel, dt: float) -> DiscreteModel:
    """Exact zero-order-hold discretisation through the matrix exponential of the augmented
    matrix ``[[A, B_h, B_a, E], [0, 0, 0, 0]] dt`` (see the module docstring)."""
    if not (dt > 0 and math.isfinite(dt)):
        raise ShapeError(f"dt must be positive and finite, got {dt!r}")
    n = model.A.shape[0]
    G = np.hstack([model.B_h.reshape(n, 1), model.B_a.reshape(n, 1), model.E])
    m = G.shape[1]
    M = np.zeros((n + m, n + m))
    M[:n, :n] = model.A
    M[:n, n:] = G
    Phi = expm(M * dt)
    return DiscreteModel(
        Ad=Phi[:n, :n].copy(),
        Bd_h=Phi[:n, n].copy(),
        Bd_a=Phi[:n, n + 1].copy(),
        Ed=Phi[:n, n + 2 :].copy(),
        dt=float(dt),
    )


def step_state(
    model: DiscreteModel, x: np.ndarray, u_h: float, u_a: float, w: np.ndarray
) -> np.ndarray:
    """One tick of the discrete model, pure: ``Ad x + Bd_h u_h + Bd_a u_a + Ed w``.

    Parameters
    ----------
    model : DiscreteModel
    x : ndarray, shape (3,)
    u_h, u_a : float
    w : ndarray, shape (2,)

    Returns
    -------
    ndarray, shape (3,)
        The next state (a new array).
    """
    return model.Ad @ x + model.Bd_h * u_h + model.Bd_a * u_a + model.Ed @ w


class VehicleManipulator:
    """The plant as a stateful object with gymnasium's contract (``reset`` then ``step``).

    Deterministic and clock-free: ``step`` is a 3 x 7 matrix-vector product into a buffer.
    The state layout and units are in the module docstring.

    Parameters
    ----------
    game : GameConfig, optional
        The model's matrices; the paper's by default.
    dt : float, optional
        Tick length, s (``1 / rate_hz``); 1/25 s by default.
    x_init : array_like, shape (3,), optional
        State that :meth:`reset` starts from when given no ``x0``; zero by default (on both
        references).

    Attributes
    ----------
    continuous : ContinuousModel
    discrete : DiscreteModel
    Ad, Bd_h, Bd_a, Ed : ndarray
        The discrete matrices (read-only views of ``discrete``).
    dt : float
    np_random : numpy.random.Generator or None
        Seeded by :meth:`reset` (gymnasium's contract); the dynamics draw nothing from it.
    """

    n_states = 3

    def __init__(
        self,
        game: GameConfig | None = None,
        *,
        dt: float = 1.0 / 25.0,
        x_init: np.ndarray | list[float] | None = None,
    ) -> None:
        self.continuous = continuous_matrices(game if game is not None else GameConfig())
        self.discrete = discretize_zoh(self.continuous, dt)
        self.dt = self.discrete.dt
        d = self.discrete
        self.Ad, self.Bd_h, self.Bd_a, self.Ed = d.Ad, d.Bd_h, d.Bd_a, d.Ed
        for a in (self.Ad, self.Bd_h, self.Bd_a, self.Ed):
            a.setflags(write=False)
        self._x_init = self._check_state(np.zeros(3) if x_init is None else x_init, "x_init")
        # [Ad | Bd_h | Bd_a | Ed] times z = [x; u_h; u_a; w]
        self._M = np.hstack([d.Ad, d.Bd_h[:, None], d.Bd_a[:, None], d.Ed])
        self._z = np.zeros(7)
        self._x = np.zeros(3)
        self._ready = False
        self.k = 0
        self.np_random: np.random.Generator | None = None

    @classmethod
    def from_config(cls, config: SessionConfig) -> VehicleManipulator:
        """The plant of a session: its game at ``config.dt``.

        Raises
        ------
        ConfigError
            If the model's speed ``game.A[1][2]`` differs from ``scenario.speed_mps``.
        """
        v_model, v_track = config.game.A[1][2], config.scenario.speed_mps
        if abs(v_model - v_track) > 1e-9 * max(1.0, abs(v_track)):
            raise ConfigError(
                f"scenario.speed_mps = {v_track} m/s must equal game.A[1][2] = {v_model}"
                " (the model's lateral rate per heading error is the vehicle speed)"
            )
        return cls(config.game, dt=config.dt)

    @staticmethod
    def _check_state(x: np.ndarray | list[float], name: str) -> np.ndarray:
        arr = np.array(x, dtype=float)
        if arr.shape != (3,):
            raise ShapeError(f"{name} must have shape (3,) [d_m, d_v, psi], got {arr.shape}")
        if not np.all(np.isfinite(arr)):
            raise ShapeError(f"{name} must be finite, got {arr}")
        return arr

    @property
    def state(self) -> np.ndarray:
        """A copy of the current state ``[d_m, d_v, psi]``."""
        if not self._ready:
            raise PlantError("the plant has no state before reset()")
        return self._x.copy()

    @property
    def t(self) -> float:
        """Time since reset, s: ``k * dt`` (the plant keeps no clock)."""
        return self.k * self.dt

    def reset(
        self, *, seed: int | None = None, x0: np.ndarray | list[float] | None = None
    ) -> np.ndarray:
        """Start a run at ``x0`` (or ``x_init``); return a copy of the state.

        ``seed`` (re)seeds :attr:`np_random` as gymnasium does; the dynamics are
        deterministic and do not use it.
        """
        if seed is not None or self.np_random is None:
            self.np_random = np.random.default_rng(seed)
        self._x[:] = self._x_init if x0 is None else self._check_state(x0, "x0")
        self.k = 0
        self._ready = True
        return self._x.copy()

    def step(self, u_h: float, u_a: float, w: np.ndarray) -> np.ndarray:
        """Advance one tick with the inputs and the disturbance held; return the new state.

        Parameters
        ----------
        u_h, u_a : float
            Human and automation inputs (floats or size-1 arrays).
        w : ndarray, shape (2,)
            Disturbance over the tick, ``[dr_m/dt, v kappa]`` averaged over it
            (:meth:`hitl_app.sim.track.Track.disturbance`).

        Returns
        -------
        ndarray, shape (3,)
            A copy of the new state.

        Raises
        ------
        PlantError
            If called before :meth:`reset`, or if the new state is not finite (the state is
            then left unchanged).
        """
        if not self._ready:
            raise PlantError("step() called before reset()")
        z = self._z
        z[:3] = self._x
        z[3:4] = u_h
        z[4:5] = u_a
        z[5:7] = w
        x_new = self._M @ z
        if not math.isfinite(x_new[0] + x_new[1] + x_new[2]):
            raise PlantError(f"non-finite state after step: u_h={u_h!r}, u_a={u_a!r}, w={w!r}")
        self._x[:] = x_new
        self.k += 1
        return x_new


# --------------------------------------------------------------------------- the world picture
@dataclass(frozen=True)
class WorldPose:
    """Where things are in the world for arc length ``s`` and state ``x`` (metres, radians).

    Scalar ``s`` gives points of shape (2,) and float headings; an array of ``N`` arc lengths
    gives (N, 2) and (N,).

    Attributes
    ----------
    s : float or ndarray
        Arc length along the run, m.
    centre : ndarray
        Road centre point at ``s``.
    vehicle : ndarray
        Vehicle position: ``centre + d_v n``.
    vehicle_heading : float or ndarray
        ``theta(s) + psi``, rad (unwrapped).
    road_heading : float or ndarray
        ``theta(s)``, rad (unwrapped).
    tip : ndarray
        Manipulator tip: ``centre + (r_m(s) + d_m) n``.
    reference : ndarray
        Manipulator reference point: ``centre + r_m(s) n``.
    """

    s: float | np.ndarray
    centre: np.ndarray
    vehicle: np.ndarray
    vehicle_heading: float | np.ndarray
    road_heading: float | np.ndarray
    tip: np.ndarray
    reference: np.ndarray


def world_pose(track: Track, s: float | np.ndarray, x: np.ndarray) -> WorldPose:
    """Map the error-frame state to the world: the only place that does it.

    Parameters
    ----------
    track : Track
    s : float or ndarray, shape (N,)
        Arc length driven, m (``s = v t``; laps are handled by the track).
    x : ndarray, shape (3,) or (N, 3)
        State(s) ``[d_m, d_v, psi]``.

    Returns
    -------
    WorldPose
        The vehicle ``d_v`` along the road's left normal ``n`` from the centre line, heading
        ``theta + psi``; the reference ``r_m(s)`` along ``n`` and the tip ``r_m(s) + d_m``.
    """
    x = np.asarray(x, dtype=float)
    if x.shape[-1:] != (3,) or x.ndim > 2:
        raise ShapeError(f"x must have shape (3,) or (N, 3), got {x.shape}")
    if np.ndim(s) == 0 and x.ndim == 1:  # the per-tick path: plain floats
        cx, cy, theta = track.frame(float(s))
        r = track.r_m(float(s))  # scalar fast path
        nx, ny = -math.sin(theta), math.cos(theta)
        d_m, d_v, psi = float(x[0]), float(x[1]), float(x[2])
        return WorldPose(
            s=float(s),
            centre=np.array([cx, cy]),
            vehicle=np.array([cx + d_v * nx, cy + d_v * ny]),
            vehicle_heading=theta + psi,
            road_heading=theta,
            tip=np.array([cx + (r + d_m) * nx, cy + (r + d_m) * ny]),
            reference=np.array([cx + r * nx, cy + r * ny]),
        )
    c = track.centre(s)
    theta = track.tangent_angle(s)
    r = track.r_m(s)
    th = np.asarray(theta)
    n = np.stack([-np.sin(th), np.cos(th)], axis=-1)
    d_m, d_v, psi = x[..., 0], x[..., 1], x[..., 2]
    ref = c + np.asarray(r)[..., None] * n
    return WorldPose(
        s=s,
        centre=c,
        vehicle=c + np.asarray(d_v)[..., None] * n,
        vehicle_heading=theta + psi,
        road_heading=theta,
        tip=ref + np.asarray(d_m)[..., None] * n,
        reference=ref,
    )
