"""The track: the road centre line and the manipulator reference beside it, in world coordinates.

A :class:`Track` is built once from a :class:`~hitl_app.config.ScenarioConfig` and a seed by
:func:`build_track`; after that it is immutable and every query is pure arithmetic.

Geometry
--------
The road centre line is parametrised by its arc length ``s`` [m] and starts at the world origin
heading along +x. Its tangent angle ``theta(s)`` [rad] integrates the curvature ``kappa(s)``
[1/m] of the segments (straight: ``kappa = 0``; arc: constant ``kappa``; clothoid: ``kappa``
linear in ``s`` from ``curvature`` to ``curvature_end``), so ``theta`` is piecewise quadratic
and exact. The position ``c(s) = int_0^s (cos theta, sin theta) ds`` is integrated with an
8-point Gauss-Legendre rule over cells of at most 1 m that never straddle a segment boundary
(error at machine precision). The left normal is ``n(s) = (-sin theta, cos theta)``; positive
lateral offsets are to the left of the direction of travel, positive curvature turns left.

Laps
----
The scenario drives the track ``laps`` times within ``duration_s`` at ``speed_mps``, so one
lap is ``lap_length = duration_s * speed_mps / laps`` metres. **Scaling rule:** the segments
are designed in their own units and the lap is scaled to fit: with
``c = lap_length / sum(length_m)`` every length (segment lengths, the events' ``s_m`` and
``transition_m``) is multiplied by ``c`` and every curvature divided by ``c``. The lap keeps
its shape and its heading changes; the presets are written with ``c = 1`` exactly. A reference
change that does not end within the designed road length is an error.

Lap ``k`` (``s`` in ``[k L, (k+1) L)``) is lap 0 moved by the rigid motion ``T^k``, where ``T``
maps the start pose of the lap onto its end pose. The world picture is therefore continuous
at a lap boundary (an open road simply continues, a closed circuit has ``T = I``), the
curvature and the reference offset repeat every lap, and ``theta`` is unwrapped:
``theta(s + L) = theta(s) + Theta_lap``.

Manipulator reference
---------------------
``r_m(s)`` [m] is the reference's lateral offset from the road centre (positive left):
``initial_offset_m`` at the start of each lap, then every :class:`ReferenceEvent` moves it to
its ``offset_m``, suddenly (``transition_m = 0``, a step, right-continuous) or with the C1
smoothstep blend ``3 u^2 - 2 u^3``, ``u = (s - s_m) / transition_m``. Overlapping blends add
(superposition of the changes), so the offset after all of them is the last ``offset_m``.
If the lap ends at another offset than it starts, the next lap begins with a step back.

Disturbance
-----------
The vehicle moves at constant speed, ``s(t) = v t``. :meth:`Track.disturbance` returns the
reference rates the plant needs, averaged over a tick ``[t0, t1]``::

    w = [ (r_m(s1) - r_m(s0)) / (t1 - t0),         # m/s,   average of d r_m / dt
          (theta(s1) - theta(s0)) / (t1 - t0) ]     # rad/s, average of v kappa(s(t))

with ``s_i = v t_i`` (note ``int v kappa dt = int kappa ds``: no extra factor ``v``). The plant
(``hitl_app.sim.plant``) subtracts them: ``d_m' = ... - w_1`` and ``psi' = ... - w_2``. Summed
over ticks the averages telescope, so the integral of ``w`` over any span is exact.

Randomness
----------
``curvature_noise`` adds one draw of ``N(0, curvature_noise^2)`` to each segment (to its start
and end curvature alike), ``offset_noise_m`` one draw of ``N(0, offset_noise_m^2)`` to the
initial offset and to every event's offset. Both are drawn once per build (every lap is the
same track) from their own stream ``SeedSequence([seed, 0x545241434B])``, always in the same
order and amount whatever the noise levels, so the same seed gives bit-identical arrays.
"""

from __future__ import annotations

import bisect
import math
from dataclasses import dataclass

import numpy as np

from hitl_app.config import ScenarioConfig
from hitl_app.errors import ConfigError, ShapeError

_TRACK_STREAM = 0x545241434B  # "TRACK": the track's own random stream under the session seed
_MAX_CELL_M = 1.0  # longest integration cell of the centre line, m (before scaling)
_GL_X, _GL_W = np.polynomial.legendre.leggauss(8)
_GL_X = 0.5 * (_GL_X + 1.0)  # nodes on [0, 1]
_GL_W = 0.5 * _GL_W  # weights summing to 1


@dataclass(frozen=True)
class Segment:
    """A built road segment (after scaling and noise).

    Attributes
    ----------
    s0 : float
        Arc length of the segment start within the lap, m.
    length : float
        Arc length, m.
    kappa0, kappa1 : float
        Curvature at the start and the end, 1/m (equal for straights and arcs).
    theta0 : float
        Tangent angle at the start, rad (lap 0).
    """

    s0: float
    length: float
    kappa0: float
    kappa1: float
    theta0: float


@dataclass(frozen=True)
class Event:
    """A built reference change (after scaling and noise): from ``s0`` over ``transition`` m
    the offset moves by ``delta`` to ``offset`` (all in metres, within the lap)."""

    s0: float
    transition: float
    offset: float
    delta: float


@dataclass(frozen=True)
class TrackSamples:
    """Polylines of the whole run for drawing and reports, all sampled at the same ``s``.

    At every sudden change of the reference ``s`` holds the step's position twice (the left
    limit, then the new value), so the reference polyline draws the step exactly.

    Attributes
    ----------
    s : ndarray, shape (N,)
        Arc length, m, non-decreasing from 0 to ``total_length``.
    centre, left_edge, right_edge, reference : ndarray, shape (N, 2)
        World points (x, y), m, of the road centre line, its edges and the manipulator
        reference.
    heading : ndarray, shape (N,)
        Unwrapped road tangent angle, rad.
    curvature : ndarray, shape (N,)
        Road curvature, 1/m.
    offset : ndarray, shape (N,)
        Reference offset ``r_m``, m.
    """

    s: np.ndarray
    centre: np.ndarray
    left_edge: np.ndarray
    right_edge: np.ndarray
    reference: np.ndarray
    heading: np.ndarray
    curvature: np.ndarray
    offset: np.ndarray


def _smoothstep(u: np.ndarray) -> np.ndarray:
    """C1 blend ``3 u^2 - 2 u^3`` of ``u`` clipped to [0, 1]."""
    u = np.clip(u, 0.0, 1.0)
    return u * u * (3.0 - 2.0 * u)


class ReferenceProfile:
    """The manipulator reference offset ``r_m`` over one lap (the module's *Manipulator
    reference*): ``initial_offset`` at the lap start, moved by each :class:`Event` in turn,
    by a step or a smoothstep blend. Queried by lap-local arc length (:meth:`of_lap`, arrays)
    or by any arc length (:meth:`at`, the scalar hot path that :meth:`Track.disturbance`
    calls twice a tick)."""

    def __init__(self, initial_offset: float, events: tuple[Event, ...], lap_length: float):
        self.initial_offset = float(initial_offset)
        self.events = events
        self.lap_length = float(lap_length)
        self._s0 = np.array([e.s0 for e in events])
        self._tr = np.array([e.transition for e in events])
        self._delta = np.array([e.delta for e in events])
        self._rows = [(e.s0, e.transition, e.delta) for e in events]
        self._s0_list = [e.s0 for e in events]
        self._cum = [self.initial_offset]
        for e in events:
            self._cum.append(self._cum[-1] + e.delta)
        self._max_transition = max((e.transition for e in events), default=0.0)

    @property
    def final_offset(self) -> float:
        """The offset after every change of the lap, m."""
        return self._cum[-1]

    def of_lap(self, sl: np.ndarray) -> np.ndarray:
        """``r_m`` at lap-local arc lengths ``sl`` in ``[0, lap_length]``, m."""
        out = np.full(sl.shape, self.initial_offset)
        if self.events:
            sl_ = sl[..., None]
            tr = np.where(self._tr > 0.0, self._tr, 1.0)
            blend = np.where(
                self._tr > 0.0,
                _smoothstep((sl_ - self._s0) / tr),
                (sl_ >= self._s0).astype(float),
            )
            out = out + blend @ self._delta
        return out

    def at(self, s: float) -> float:
        """``r_m`` at the arc length ``s`` of any lap, m (plain floats, no arrays)."""
        L = self.lap_length
        sl = s - math.floor(s / L) * L
        if sl >= L:
            sl -= L
        n = bisect.bisect_right(self._s0_list, sl)  # events started
        r = self._cum[n]
        # subtract the part of started changes still blending in
        lo = sl - self._max_transition
        j = n - 1
        while j >= 0:
            e0, tr, delta = self._rows[j]
            if e0 < lo:
                break
            if tr > 0.0:
                u = (sl - e0) / tr
                if u < 1.0:
                    r -= delta * (1.0 - u * u * (3.0 - 2.0 * u))
            j -= 1
        return r


class LapMotion:
    """The rigid motions ``T^k`` that carry lap 0 onto lap ``k`` (the module's *Laps*).

    ``T`` turns by the lap's heading change ``Theta`` and moves by its end point ``p``:
    ``T X = R(Theta) X + p``. :meth:`of` gives ``T^k`` for any integer ``k`` (negative:
    laps before the start) as its rotation angle and translation, each computed once from
    its neighbour towards ``k = 0`` and kept."""

    def __init__(self, heading_change: float, lap_end: np.ndarray) -> None:
        self.heading_change = float(heading_change)
        self.lap_end = lap_end
        self._known: dict[int, tuple[float, np.ndarray]] = {0: (0.0, np.zeros(2))}

    def of(self, k: int) -> tuple[float, np.ndarray]:
        """Rotation angle and translation of ``T^k`` (lap 0 -> lap k)."""
        if k not in self._known:
            th, p = self.heading_change, self.lap_end
            c, sn = math.cos(th), math.sin(th)
            R = np.array([[c, -sn], [sn, c]])
            if k > 0:
                ang, q = self.of(k - 1)
                # T^k = T^(k-1) o T: X -> R^(k-1) (R X + p) + q
                ca, sa = math.cos(ang), math.sin(ang)
                self._known[k] = (ang + th, np.array([[ca, -sa], [sa, ca]]) @ p + q)
            else:
                ang, q = self.of(k + 1)
                # T^k = T^(k+1) o T^-1, T^-1: X -> R' (X - p)
                ca, sa = math.cos(ang), math.sin(ang)
                Rk1 = np.array([[ca, -sa], [sa, ca]])
                self._known[k] = (ang - th, q - Rk1 @ (R.T @ p))
        return self._known[k]


class Track:
    """A built scenario: road centre line, road edges and manipulator reference (see module).

    Construct with :func:`build_track`. Every method taking ``s`` accepts a float or an array
    of arc lengths along the whole run (any lap, in metres) and returns float(s) or arrays of
    the matching shape (points get a trailing axis of 2).

    Attributes
    ----------
    name : str
        Scenario name.
    seed : int
        Seed the track was built from.
    speed : float
        Vehicle speed ``v``, m/s.
    duration : float
        Length of the run, s.
    laps : int
        Laps driven within ``duration``.
    lap_length : float
        Arc length of one lap, m (``duration * speed / laps``).
    total_length : float
        Arc length of the whole run, m.
    scale : float
        Factor the designed lengths were multiplied by to fit the lap (1 for the presets).
    road_width : float
        Road width, m.
    segments : tuple of Segment
        The built segments of one lap.
    events : tuple of Event
        The built reference changes of one lap.
    initial_offset : float
        Reference offset at the start of each lap, m.
    reference : ReferenceProfile
        The reference offset of one lap (:meth:`r_m` reads it).
    motion : LapMotion
        The rigid motions from lap 0 to lap ``k`` (:meth:`centre` and :meth:`frame` use it).
    lap_heading_change : float
        ``theta(L) - theta(0)``, rad.
    """

    def __init__(
        self,
        *,
        name: str,
        seed: int,
        speed: float,
        duration: float,
        laps: int,
        scale: float,
        road_width: float,
        segments: tuple[Segment, ...],
        events: tuple[Event, ...],
        initial_offset: float,
    ) -> None:
        self.name = name
        self.seed = seed
        self.speed = float(speed)
        self.duration = float(duration)
        self.laps = int(laps)
        self.scale = float(scale)
        self.road_width = float(road_width)
        self.segments = segments
        self.events = events
        self.initial_offset = float(initial_offset)
        self.lap_length = segments[-1].s0 + segments[-1].length
        self.total_length = self.lap_length * self.laps

        # segment tables (arrays for vectorised queries, lists for the scalar hot path)
        self._seg_s0 = np.array([g.s0 for g in segments])
        self._seg_len = np.array([g.length for g in segments])
        self._seg_k0 = np.array([g.kappa0 for g in segments])
        self._seg_dk = np.array([(g.kappa1 - g.kappa0) / g.length for g in segments])
        self._seg_th0 = np.array([g.theta0 for g in segments])
        self._seg_s0_list = [g.s0 for g in segments]
        self._seg_rows = [
            (g.s0, g.theta0, g.kappa0, 0.5 * (g.kappa1 - g.kappa0) / g.length) for g in segments
        ]
        last = segments[-1]
        self.lap_heading_change = last.theta0 + 0.5 * (last.kappa0 + last.kappa1) * last.length

        self.reference = ReferenceProfile(self.initial_offset, events, self.lap_length)

        # integration knots of the centre line (lap 0): cells of at most _MAX_CELL_M * scale
        # (every segment's first knot is exactly its s0, so a cell never straddles a boundary)
        knots: list[float] = []
        for g in segments:
            m = max(1, math.ceil(g.length / (_MAX_CELL_M * self.scale) - 1e-9))
            knots.extend((g.s0 + g.length * np.arange(m) / m).tolist())
        knots.append(self.lap_length)
        self._knot_s = np.array(knots)
        starts = self._knot_s[:-1]
        h = np.diff(self._knot_s)
        steps = self._local_integral(starts, h, self._segment_index(starts))
        self._knot_xy = np.vstack([np.zeros((1, 2)), np.cumsum(steps, axis=0)])
        self._lap_end = self._knot_xy[-1].copy()
        self._knot_s_list = self._knot_s.tolist()
        self._knot_xy_list = [tuple(p) for p in self._knot_xy.tolist()]
        self._gl = list(zip(_GL_X.tolist(), _GL_W.tolist(), strict=True))
        self.motion = LapMotion(self.lap_heading_change, self._lap_end)

    # ------------------------------------------------------------------ lap bookkeeping
    def lap_of(self, s: float | np.ndarray) -> np.ndarray | int:
        """Index of the lap (0-based) that arc length ``s`` [m] lies in."""
        k = np.floor(np.asarray(s, dtype=float) / self.lap_length).astype(int)
        return int(k) if k.ndim == 0 else k

    def arc_length(self, t: float | np.ndarray) -> float | np.ndarray:
        """Arc length driven at time ``t`` [s]: ``s = v t``, m."""
        if np.ndim(t):
            return self.speed * np.asarray(t, dtype=float)
        return self.speed * float(t)

    def _split(self, s: float | np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        s = np.asarray(s, dtype=float)
        k = np.floor(s / self.lap_length)
        sl = s - k * self.lap_length
        # guard against rounding putting sl at L (or a hair below 0)
        over = sl >= self.lap_length
        k = np.where(over, k + 1, k)
        sl = np.where(over, sl - self.lap_length, sl)
        return k.astype(int), np.clip(sl, 0.0, self.lap_length)

    # ------------------------------------------------------------------ road
    def _segment_index(self, sl: np.ndarray) -> np.ndarray:
        i = np.searchsorted(self._seg_s0, sl, side="right") - 1
        return np.clip(i, 0, len(self.segments) - 1)

    def _theta_lap(self, sl: np.ndarray, i: np.ndarray) -> np.ndarray:
        d = sl - self._seg_s0[i]
        return self._seg_th0[i] + d * (self._seg_k0[i] + 0.5 * self._seg_dk[i] * d)

    def _local_integral(self, s0: np.ndarray, h: np.ndarray, i: np.ndarray) -> np.ndarray:
        """``int_{s0}^{s0+h} (cos theta, sin theta) ds`` within segment ``i`` (lap 0)."""
        nodes = s0[:, None] + h[:, None] * _GL_X[None, :]
        d = nodes - self._seg_s0[i][:, None]
        th = self._seg_th0[i][:, None] + d * (
            self._seg_k0[i][:, None] + 0.5 * self._seg_dk[i][:, None] * d
        )
        out = np.empty((s0.shape[0], 2))
        out[:, 0] = h * (np.cos(th) @ _GL_W)
        out[:, 1] = h * (np.sin(th) @ _GL_W)
        return out

    def curvature(self, s: float | np.ndarray) -> float | np.ndarray:
        """Road curvature ``kappa(s)``, 1/m (right-continuous at segment boundaries)."""
        _, sl = self._split(s)
        i = self._segment_index(sl)
        out = self._seg_k0[i] + self._seg_dk[i] * (sl - self._seg_s0[i])
        return float(out) if out.ndim == 0 else out

    def tangent_angle(self, s: float | np.ndarray) -> float | np.ndarray:
        """Unwrapped tangent angle ``theta(s)`` of the centre line, rad (``theta(0) = 0``)."""
        if isinstance(s, float | int):
            return self._theta_scalar(float(s))
        k, sl = self._split(s)
        out = self._theta_lap(sl, self._segment_index(sl)) + k * self.lap_heading_change
        return float(out) if out.ndim == 0 else out

    def normal(self, s: float | np.ndarray) -> np.ndarray:
        """Unit left normal ``(-sin theta, cos theta)`` of the centre line, shape (..., 2)."""
        th = np.asarray(self.tangent_angle(s))
        return np.stack([-np.sin(th), np.cos(th)], axis=-1)

    def centre(self, s: float | np.ndarray) -> np.ndarray:
        """World point (x, y) of the road centre line at arc length ``s``, m, shape (..., 2)."""
        s = np.asarray(s, dtype=float)
        k, sl = self._split(s.reshape(-1))
        j = np.clip(np.searchsorted(self._knot_s, sl, side="right") - 1, 0, len(self._knot_s) - 2)
        base = self._knot_s[j]
        xy = self._knot_xy[j] + self._local_integral(base, sl - base, self._segment_index(base))
        for kk in np.unique(k):
            if kk == 0:
                continue
            ang, q = self.motion.of(int(kk))
            c, sn = math.cos(ang), math.sin(ang)
            m = k == kk
            p = xy[m]
            xy[m] = np.stack([c * p[:, 0] - sn * p[:, 1], sn * p[:, 0] + c * p[:, 1]], -1) + q
        return xy.reshape(s.shape + (2,))

    def lateral_point(self, s: float | np.ndarray, offset: float | np.ndarray) -> np.ndarray:
        """World point at lateral ``offset`` [m] (positive left) from the centre at ``s``."""
        off = np.asarray(offset, dtype=float)[..., None]
        return self.centre(s) + off * self.normal(s)

    def edges(self, s: float | np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """World points (left, right) of the road edges at ``s``, each shape (..., 2)."""
        c, n = self.centre(s), self.normal(s)
        half = 0.5 * self.road_width
        return c + half * n, c - half * n

    # ------------------------------------------------------------------ manipulator reference
    def r_m(self, s: float | np.ndarray) -> float | np.ndarray:
        """Manipulator reference offset ``r_m(s)`` from the road centre, m (positive left)."""
        if isinstance(s, float | int):
            return self.reference.at(float(s))
        out = self.reference.of_lap(self._split(s)[1])
        return float(out) if out.ndim == 0 else out

    def reference_point(self, s: float | np.ndarray) -> np.ndarray:
        """World point (x, y) of the manipulator reference at ``s``, m, shape (..., 2)."""
        return self.lateral_point(s, self.r_m(s))

    # ------------------------------------------------------------------ hot path (scalars)
    def _theta_scalar(self, s: float) -> float:
        L = self.lap_length
        k = math.floor(s / L)
        sl = s - k * L
        if sl >= L:
            k, sl = k + 1, sl - L
        i = bisect.bisect_right(self._seg_s0_list, sl) - 1
        if i < 0:
            i = 0
        g0, th0, k0, half_dk = self._seg_rows[i]
        d = sl - g0
        return th0 + d * (k0 + half_dk * d) + k * self.lap_heading_change

    def frame(self, s: float) -> tuple[float, float, float]:
        """Centre point and tangent angle ``(x, y, theta)`` at a scalar ``s``: the fast path
        of :meth:`centre` and :meth:`tangent_angle` (plain floats, no arrays)."""
        L = self.lap_length
        k = math.floor(s / L)
        sl = s - k * L
        if sl >= L:
            k, sl = k + 1, sl - L
        if sl < 0.0:
            sl = 0.0
        ks = self._knot_s_list
        j = bisect.bisect_right(ks, sl) - 1
        j = min(max(j, 0), len(ks) - 2)
        base = ks[j]
        i = bisect.bisect_right(self._seg_s0_list, base) - 1
        if i < 0:
            i = 0
        g0, th0, k0, half_dk = self._seg_rows[i]
        h = sl - base
        cx = cy = 0.0
        for xg, wg in self._gl:
            d = base + h * xg - g0
            th = th0 + d * (k0 + half_dk * d)
            cx += wg * math.cos(th)
            cy += wg * math.sin(th)
        px, py = self._knot_xy_list[j]
        px += h * cx
        py += h * cy
        d = sl - g0
        theta = th0 + d * (k0 + half_dk * d)
        if k != 0:
            ang, q = self.motion.of(k)
            c, sn = math.cos(ang), math.sin(ang)
            px, py = c * px - sn * py + q[0], sn * px + c * py + q[1]
            theta += k * self.lap_heading_change
        return px, py, theta

    def disturbance(self, t0: float, t1: float, out: np.ndarray | None = None) -> np.ndarray:
        """Average reference rates over the tick ``[t0, t1]`` (s), for the plant's ``E w``.

        ``w = [(r_m(s1) - r_m(s0)) / dt, (theta(s1) - theta(s0)) / dt]`` with ``s = v t`` and
        ``dt = t1 - t0``: the exact averages of ``d r_m/dt`` [m/s] and ``v kappa`` [rad/s].

        Parameters
        ----------
        t0, t1 : float
            Start and end of the tick, s, ``t1 > t0``.
        out : ndarray, shape (2,), optional
            Written in place and returned (no allocation).

        Returns
        -------
        ndarray, shape (2,)
        """
        dt = t1 - t0
        if not dt > 0.0:
            raise ShapeError(f"disturbance needs t1 > t0, got t0={t0!r}, t1={t1!r}")
        v = self.speed
        s0, s1 = v * t0, v * t1
        if out is None:
            out = np.empty(2)
        out[0] = (self.reference.at(s1) - self.reference.at(s0)) / dt
        out[1] = (self._theta_scalar(s1) - self._theta_scalar(s0)) / dt
        return out

    # ------------------------------------------------------------------ drawing
    def sample(self, *, ds: float = 0.25, length: float | None = None) -> TrackSamples:
        """The polylines that draw the track: :func:`sample_track` of this track."""
        return sample_track(self, ds=ds, length=length)


def sample_track(track: Track, *, ds: float = 0.25, length: float | None = None) -> TrackSamples:
    """The drawing of ``track``: polylines of the whole run ``[0, total_length]`` (or
    ``[0, length]``: a session longer than the scenario drives on, lap after lap) at spacing
    at most ``ds`` [m], with every sudden reference change drawn as an exact step."""
    if not ds > 0:
        raise ShapeError(f"ds must be positive, got {ds!r}")
    total = track.total_length if length is None else float(length)
    if not total > 0:
        raise ShapeError(f"length must be positive, got {length!r}")
    n = max(2, math.ceil(total / ds) + 1)
    s = np.linspace(0.0, total, n)
    steps = [e.s0 for e in track.events if e.transition == 0.0]
    if track.events and abs(track.reference.final_offset - track.initial_offset) > 0.0:
        steps.append(0.0)  # the step back to the initial offset at each lap start
    extra = np.array(
        [
            k * track.lap_length + x
            for k in range(math.ceil(total / track.lap_length))
            for x in steps
            if 0.0 < k * track.lap_length + x < total
        ]
    )
    left = np.nextafter(extra, -np.inf)
    s_all = np.concatenate([s, left, extra])
    order = np.argsort(s_all, kind="stable")
    s_all = s_all[order]
    centre, normal = track.centre(s_all), track.normal(s_all)
    offset = np.asarray(track.r_m(s_all))
    half = 0.5 * track.road_width
    return TrackSamples(
        s=s_all,
        centre=centre,
        left_edge=centre + half * normal,
        right_edge=centre - half * normal,
        reference=centre + offset[:, None] * normal,
        heading=np.asarray(track.tangent_angle(s_all)),
        curvature=np.asarray(track.curvature(s_all)),
        offset=offset,
    )


def tick_disturbances(track: Track, n: int, dt: float) -> np.ndarray:
    """``Track.disturbance`` over the ticks ``[k dt, (k + 1) dt]``, k = 0..n-1, at once: shape
    ``(n, 2)``, the tick averages of ``w = [dr_m/dt, v kappa]`` (for a whole pass of the track,
    where a tick's call each would be slow)."""
    s = track.speed * dt * np.arange(n + 1)
    r_m, theta = np.asarray(track.r_m(s)), np.asarray(track.tangent_angle(s))
    return np.stack([np.diff(r_m), np.diff(theta)], axis=1) / dt


def build_track(scenario: ScenarioConfig, seed: int) -> Track:
    """Build the track of ``scenario`` with the random variation drawn from ``seed``.

    Parameters
    ----------
    scenario : ScenarioConfig
        Road segments, reference events, duration, laps, speed and noise levels.
    seed : int
        Seed of the track's random stream (see the module docstring); same seed, same track.

    Returns
    -------
    Track

    Raises
    ------
    ConfigError
        If the scenario has no road, or a reference change (``s_m`` to
        ``s_m + transition_m``) does not fit within the road's designed length, or the events
        are not sorted by ``s_m``.
    """
    if not scenario.road:
        raise ConfigError("scenario.road: at least one road segment is needed")
    designed = float(sum(seg.length_m for seg in scenario.road))
    starts = [ev.s_m for ev in scenario.reference]
    if starts != sorted(starts):
        raise ConfigError(f"scenario.reference: events must be sorted by s_m, got {starts}")
    for i, ev in enumerate(scenario.reference):
        if ev.s_m + ev.transition_m > designed or ev.s_m >= designed:
            raise ConfigError(
                f"scenario.reference.{i}: the change over [{ev.s_m}, {ev.s_m + ev.transition_m}]"
                f" m does not fit within the road ({designed} m long)"
            )
    lap_length = scenario.duration_s * scenario.speed_mps / scenario.laps
    c = lap_length / designed

    rng = np.random.default_rng(np.random.SeedSequence([int(seed), _TRACK_STREAM]))
    dk = rng.standard_normal(len(scenario.road)) * scenario.curvature_noise
    doff = rng.standard_normal(len(scenario.reference) + 1) * scenario.offset_noise_m

    segments: list[Segment] = []
    s0 = theta = 0.0
    for seg, noise in zip(scenario.road, dk, strict=True):
        k0 = seg.curvature / c + noise
        k1 = (seg.curvature if seg.curvature_end is None else seg.curvature_end) / c + noise
        length = seg.length_m * c
        segments.append(Segment(s0=s0, length=length, kappa0=k0, kappa1=k1, theta0=theta))
        theta += 0.5 * (k0 + k1) * length
        s0 += length
    # the last segment ends exactly at the lap length
    last = segments[-1]
    segments[-1] = Segment(
        s0=last.s0,
        length=lap_length - last.s0,
        kappa0=last.kappa0,
        kappa1=last.kappa1,
        theta0=last.theta0,
    )

    initial = scenario.initial_offset_m + float(doff[0])
    events: list[Event] = []
    prev = initial
    for ev, noise in zip(scenario.reference, doff[1:], strict=True):
        offset = ev.offset_m + float(noise)
        events.append(
            Event(s0=ev.s_m * c, transition=ev.transition_m * c, offset=offset, delta=offset - prev)
        )
        prev = offset

    return Track(
        name=scenario.name,
        seed=int(seed),
        speed=scenario.speed_mps,
        duration=scenario.duration_s,
        laps=scenario.laps,
        scale=c,
        road_width=scenario.road_width_m,
        segments=tuple(segments),
        events=tuple(events),
        initial_offset=initial,
    )
