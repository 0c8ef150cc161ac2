"""The participant's input as a per-tick snapshot: one protocol, three sources.

The loop reads its input once a tick, synchronously, and never waits for it:

.. math:: s_k = \\text{source.read}(t_k, x_k), \\qquad u_{h,k} = s_k.u_h,

where :math:`t_k` is the tick's time (s) on the loop clock and :math:`x_k` the plant state,
shape (n,). Every :class:`InputSample` says where the value came from and what was done to
it (``flags``), so the log shows exactly what reached the plant. A source never returns a
non-finite ``u_h``: anything unusable becomes the neutral input 0 with a flag.

Flags (strings in ``InputSample.flags``):

=============  ===========================================================================
``neutral``    ``u_h`` is the neutral 0 because there is no usable value (see the others)
``no_input``   nothing usable has been received yet
``stale``      the value in hand is older than ``stale_after_s``; treated as neutral (a 0 of
               a device that sends on change never goes stale: ``stale_at_rest``)
``nonfinite``  a NaN/inf (or overflowing) value arrived since the last read and was dropped
``invalid``    a non-numeric value (str, None, bool, ...) arrived since the last read and
               was dropped
``deadzone``   the raw value lay inside the dead zone and gave 0
``clamped``    the raw value lay beyond the device's full scale (clamped to it: no real axis
               gives more), or the shaped value exceeded ``u_max`` (clamped to it)
``ended``      a scripted sequence is past its end (value held or zero)
``before``     a scripted sequence has not started yet (neutral)
=============  ===========================================================================

Shaping of a raw device value :math:`v` (:func:`shape_input`), dead zone :math:`d`,
full scale :math:`F`, gain :math:`g`:

.. math:: u = \\operatorname{clip}\\Big(g\\,\\operatorname{sign}(v)\\,
          \\max(\\min(|v|, F) - d, 0)\\,\\frac{F}{F - d},\\ -u_{max},\\ u_{max}\\Big)

so the dead zone has no step at its edge, :math:`\\pm F` still maps to :math:`\\pm g F`, and
nothing beyond the device's full scale (a browser can send ``1e308``) gives more.
"""

from __future__ import annotations

import math
import numbers
import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any, Protocol, runtime_checkable

import numpy as np

__all__ = [
    "InputSample",
    "InputSource",
    "LatestValueInput",
    "PolicyInput",
    "ScriptedInput",
    "coerce_value",
    "shape_input",
]

_EMPTY: frozenset[str] = frozenset()


@dataclass(frozen=True, slots=True)
class InputSample:
    """One tick's snapshot of the participant's input.

    Attributes
    ----------
    u_h : float
        Input fed to the plant (input units); always finite.
    device : str
        Device that produced the value ("slider", "gamepad", "keyboard", "script", ...).
    raw : object
        The value as the device gave it, before dead zone, gain and clamp (None if none).
    flags : frozenset of str
        What happened to it; see the module docstring.
    age_s : float or None
        Time since the value was received, s (None for sources without a receive time).
    """

    u_h: float
    device: str
    raw: object
    flags: frozenset[str] = _EMPTY
    age_s: float | None = None


@runtime_checkable
class InputSource(Protocol):
    """Anything the loop can read the participant's input from, once per tick."""

    def read(self, t: float, x: np.ndarray | None) -> InputSample:
        """Snapshot at loop time ``t`` (s) and plant state ``x``, shape (n,); never blocks."""
        ...


# --------------------------------------------------------------------------- pure helpers
def coerce_value(value: object) -> tuple[float | None, str | None]:
    """A device value as a finite float, or None with the flag that says why not.

    Accepts Python and numpy real numbers (and 0-d/size-1 numpy arrays); rejects bools,
    strings, None and other objects (``"invalid"``) and NaN, inf or overflowing ints
    (``"nonfinite"``). Strings are never parsed.

    Returns
    -------
    (float or None, str or None)
        The value and None, or None and ``"invalid"`` / ``"nonfinite"``.
    """
    if isinstance(value, np.ndarray) and value.size == 1:
        value = value.reshape(()).item()
    if isinstance(value, bool | np.bool_) or not isinstance(value, numbers.Real):
        return None, "invalid"
    try:
        v = float(value)
    except (OverflowError, ValueError, TypeError):
        return None, "nonfinite"
    if not math.isfinite(v):
        return None, "nonfinite"
    return v, None


def _check_shaping(dead_zone: float, gain: float, u_max: float | None, full_scale: float) -> None:
    if not (math.isfinite(full_scale) and full_scale > 0):
        raise ValueError(f"full_scale must be a finite number > 0, got {full_scale!r}")
    if not (math.isfinite(dead_zone) and 0.0 <= dead_zone < full_scale):
        raise ValueError(f"dead_zone must be in [0, full_scale={full_scale}), got {dead_zone!r}")
    if not math.isfinite(gain):
        raise ValueError(f"gain must be finite, got {gain!r}")
    if u_max is not None and not (math.isfinite(u_max) and u_max > 0):
        raise ValueError(f"u_max must be a finite number > 0 or None, got {u_max!r}")


def shape_input(
    v: float,
    *,
    dead_zone: float = 0.0,
    gain: float = 1.0,
    u_max: float | None = None,
    full_scale: float = 1.0,
) -> tuple[float, frozenset[str]]:
    """Dead zone, gain and clamp of one finite raw value (formula in the module docstring).

    Parameters
    ----------
    v : float
        Finite raw device value (device units).
    dead_zone : float, optional
        Half-width :math:`d` of the dead zone, device units, ``0 <= d < full_scale``.
    gain : float, optional
        Scale :math:`g` from device units to input units (negative flips the sign).
    u_max : float, optional
        Clamp bound, input units; None for none.
    full_scale : float, optional
        Device value :math:`F` that keeps its size through the dead zone (1 for a
        normalised gamepad axis).

    Returns
    -------
    (float, frozenset of str)
        The shaped value and its flags (``deadzone``, ``clamped``).
    """
    a = abs(v)
    beyond = a > full_scale
    if beyond:  # no real device reads more than its full scale
        a = full_scale
    if a <= dead_zone:
        if dead_zone > 0.0:
            return 0.0, frozenset({"deadzone"})
        return 0.0, _EMPTY
    mag = (a - dead_zone) * (full_scale / (full_scale - dead_zone)) if dead_zone else a
    u = gain * math.copysign(mag, v)
    if u_max is not None and abs(u) > u_max:
        return math.copysign(u_max, u), frozenset({"clamped"})
    return u, frozenset({"clamped"}) if beyond else _EMPTY


# --------------------------------------------------------------------------- scripted
class ScriptedInput:
    """A recorded or generated sequence of ``u_h`` values, indexed by tick or by time.

    By tick (``dt`` given): value ``i = floor((t - t0) / dt)``, so with the loop's
    ``t_sched = t0 + k * dt`` tick ``k`` reads ``values[k]``. By time (``times`` given,
    increasing): zero-order hold, the last value whose time is ``<= t``. The end is after
    the last tick (by tick) or at ``t_end`` (by time; None: the last value lasts forever).
    After the end the last value is held (``after_end="hold"``) or 0 is returned
    (``"zero"``), flagged ``ended``; before the start the input is neutral, flagged
    ``before``.

    Parameters
    ----------
    values : sequence of float, shape (m,)
        Finite values, input units.
    dt : float, optional
        Tick period, s (exactly one of ``dt`` and ``times``).
    times : sequence of float, shape (m,), optional
        Strictly increasing sample times, s.
    t0 : float, optional
        Time of ``values[0]`` when indexing by tick, s.
    t_end : float, optional
        End of a by-time sequence, s (> the last time).
    after_end : {"hold", "zero"}, optional
    u_max : float, optional
        Clamp bound, input units (flag ``clamped``).
    device : str, optional
    """

    def __init__(
        self,
        values: Sequence[float] | np.ndarray,
        *,
        dt: float | None = None,
        times: Sequence[float] | np.ndarray | None = None,
        t0: float = 0.0,
        t_end: float | None = None,
        after_end: str = "hold",
        u_max: float | None = None,
        device: str = "script",
    ) -> None:
        vals = np.asarray(values, dtype=np.float64)
        if vals.ndim != 1 or vals.size == 0:
            raise ValueError(f"values must be a non-empty 1-D sequence, got shape {vals.shape}")
        if not np.all(np.isfinite(vals)):
            raise ValueError("values must be finite")
        if (dt is None) == (times is None):
            raise ValueError("give exactly one of dt (index by tick) and times (index by time)")
        if dt is not None and not (math.isfinite(dt) and dt > 0):
            raise ValueError(f"dt must be a finite number > 0, got {dt!r}")
        tms: np.ndarray | None = None
        if times is not None:
            tms = np.asarray(times, dtype=np.float64)
            if tms.shape != vals.shape:
                raise ValueError(f"times must have shape {vals.shape}, got {tms.shape}")
            if not (np.all(np.isfinite(tms)) and np.all(np.diff(tms) > 0)):
                raise ValueError("times must be finite and strictly increasing")
        if t_end is not None and (tms is None or not t_end > tms[-1]):
            raise ValueError("t_end needs times and must be after the last time")
        if after_end not in ("hold", "zero"):
            raise ValueError(f"after_end must be 'hold' or 'zero', got {after_end!r}")
        if u_max is not None and not (math.isfinite(u_max) and u_max > 0):
            raise ValueError(f"u_max must be a finite number > 0 or None, got {u_max!r}")
        self.values = vals
        self.dt = dt
        self.times = tms
        self.t0 = float(t0)
        self.t_end = t_end
        self.after_end = after_end
        self.u_max = u_max
        self.device = device

    def _index(self, t: float) -> int:
        if self.times is not None:
            return int(np.searchsorted(self.times, t, side="right")) - 1
        assert self.dt is not None
        return math.floor((t - self.t0) / self.dt + 1e-9)

    def read(self, t: float, x: np.ndarray | None = None) -> InputSample:
        """The scripted value at time ``t`` (s); ``x`` is ignored."""
        i = self._index(t)
        m = self.values.size
        if i < 0:
            return InputSample(0.0, self.device, None, frozenset({"before", "neutral"}))
        flags: set[str] = set()
        if i >= m or (self.t_end is not None and t >= self.t_end):
            flags.add("ended")
            if self.after_end == "zero":
                flags.add("neutral")
                return InputSample(0.0, self.device, None, frozenset(flags))
            i = m - 1
        raw = float(self.values[i])
        u = raw
        if self.u_max is not None and abs(u) > self.u_max:
            u = math.copysign(self.u_max, u)
            flags.add("clamped")
        return InputSample(u, self.device, raw, frozenset(flags) if flags else _EMPTY)

    def describe(self) -> dict[str, Any]:
        """Settings for the session log."""
        return {
            "kind": "scripted",
            "device": self.device,
            "length": int(self.values.size),
            "dt": self.dt,
            "by": "tick" if self.dt is not None else "time",
            "t0": self.t0,
            "t_end": self.t_end,
            "after_end": self.after_end,
            "u_max": self.u_max,
        }


# --------------------------------------------------------------------------- pushed devices
class LatestValueInput:
    """Latest-value mailbox for devices that push from other threads (slider, gamepad, keys).

    :meth:`push` may be called from any thread (viser's callback pool, a gamepad server);
    it validates the value and stores one immutable tuple under a tiny lock. :meth:`read`
    (the loop, one thread) takes that tuple with a single attribute load, no lock, and
    shapes the newest accepted value. Rejected pushes (non-numeric, non-finite) never reach
    the plant: the previously accepted value stays in hand, ageing as before, and the next
    read carries ``invalid`` / ``nonfinite``.

    Parameters
    ----------
    dead_zone, gain, u_max, full_scale : float
        Shaping, see :func:`shape_input`. Applied at read time.
    stale_after_s : float or None, optional
        A value older than this (s) is flagged ``stale`` and replaced by the neutral 0.
        Use it for streaming devices (gamepad polled at 60 Hz: about 0.2 s). Keep it None
        for devices that only send on change, such as viser's slider (it sends at most
        every 50 ms and only while dragged), or a held slider would read as neutral.
    device : str, optional
        Device name reported before the first push.
    clock : callable () -> float, optional
        Stamps pushes given without ``t_received``. It must share the loop clock's time
        base (default :func:`time.perf_counter`, as :class:`~hitl_app.session.loop.
        MonotonicClock`).
    stale_at_rest : bool, optional
        Whether a value of 0 goes stale too (True: a streaming device, whose silence at rest
        means it is gone). False for a device that sends on change and repeats only while
        it steers (the arrow keys): silence after a release (a 0) is the device at rest, not
        lost input; a non-zero value still goes stale.
    """

    def __init__(
        self,
        *,
        dead_zone: float = 0.0,
        gain: float = 1.0,
        u_max: float | None = None,
        full_scale: float = 1.0,
        stale_after_s: float | None = None,
        device: str = "device",
        clock: Callable[[], float] = time.perf_counter,
        stale_at_rest: bool = True,
    ) -> None:
        _check_shaping(dead_zone, gain, u_max, full_scale)
        self.stale_at_rest = bool(stale_at_rest)
        if stale_after_s is not None and not (math.isfinite(stale_after_s) and stale_after_s > 0):
            raise ValueError(
                f"stale_after_s must be a finite number > 0 or None, got {stale_after_s!r}"
            )
        self.dead_zone = float(dead_zone)
        self.gain = float(gain)
        self.u_max = None if u_max is None else float(u_max)
        self.full_scale = float(full_scale)
        self.stale_after_s = stale_after_s
        self.device = device
        self._clock = clock
        self._lock = threading.Lock()
        # (accepted: (value, raw, t_received, device) | None, n_accepted, n_invalid,
        #  n_nonfinite): replaced as a whole, so read() sees a consistent snapshot.
        self._state: tuple[tuple[float, object, float, str] | None, int, int, int] = (None, 0, 0, 0)
        self._seen_invalid = 0
        self._seen_nonfinite = 0

    def push(
        self, value: object, device: str | None = None, t_received: float | None = None
    ) -> bool:
        """Offer a new device value; safe from any thread.

        Parameters
        ----------
        value : object
            Raw device value (device units). Non-numeric or non-finite values are dropped.
        device : str, optional
            Device name (default the source's ``device``).
        t_received : float, optional
            Receive time on the loop clock's time base, s (default ``clock()`` now).

        Returns
        -------
        bool
            Whether the value was accepted.
        """
        v, why = coerce_value(value)
        t = self._clock() if t_received is None else float(t_received)
        dev = self.device if device is None else device
        with self._lock:
            latest, n_ok, n_inv, n_nf = self._state
            if v is None:
                if why == "invalid":
                    n_inv += 1
                else:
                    n_nf += 1
                self._state = (latest, n_ok, n_inv, n_nf)
                return False
            self._state = ((v, value, t, dev), n_ok + 1, n_inv, n_nf)
            return True

    def read(self, t: float, x: np.ndarray | None = None) -> InputSample:
        """Shaped latest value at loop time ``t`` (s); ``x`` is ignored. Lock-free."""
        latest, _, n_inv, n_nf = self._state
        flags: set[str] = set()
        if n_inv != self._seen_invalid:
            flags.add("invalid")
            self._seen_invalid = n_inv
        if n_nf != self._seen_nonfinite:
            flags.add("nonfinite")
            self._seen_nonfinite = n_nf
        if latest is None:
            flags.update(("no_input", "neutral"))
            return InputSample(0.0, self.device, None, frozenset(flags), None)
        v, raw, t_rx, dev = latest
        age = max(t - t_rx, 0.0)
        stale = self.stale_after_s is not None and age > self.stale_after_s
        if stale and (v != 0.0 or self.stale_at_rest):
            flags.update(("stale", "neutral"))
            return InputSample(0.0, dev, raw, frozenset(flags), age)
        u, shape_flags = shape_input(
            v,
            dead_zone=self.dead_zone,
            gain=self.gain,
            u_max=self.u_max,
            full_scale=self.full_scale,
        )
        if shape_flags:
            flags.update(shape_flags)
        return InputSample(u, dev, raw, frozenset(flags) if flags else _EMPTY, age)

    def counts(self) -> dict[str, int]:
        """Pushes so far: ``accepted``, ``invalid``, ``nonfinite``."""
        _, n_ok, n_inv, n_nf = self._state
        return {"accepted": n_ok, "invalid": n_inv, "nonfinite": n_nf}

    def describe(self) -> dict[str, Any]:
        """Settings for the session log (device, dead zone, calibration)."""
        return {
            "kind": "latest_value",
            "device": self.device,
            "dead_zone": self.dead_zone,
            "gain": self.gain,
            "u_max": self.u_max,
            "full_scale": self.full_scale,
            "stale_after_s": self.stale_after_s,
            "stale_at_rest": self.stale_at_rest,
        }


# --------------------------------------------------------------------------- policies
class PolicyInput:
    """Adapter for a simulated participant: any callable ``policy(t, x) -> float``.

    ``u_h = policy(t, x)`` (for the optimal LQ player ``-K_h x`` plus its noise). A result
    that is not a finite number gives the neutral 0 with ``nonfinite`` / ``invalid``;
    ``u_max`` clamps (flag ``clamped``). Exceptions raised by the policy propagate (they
    are programming errors).

    Parameters
    ----------
    policy : callable ``(t: float, x: ndarray | None) -> float``
    u_max : float, optional
        Clamp bound, input units.
    device : str, optional
    """

    def __init__(
        self,
        policy: Callable[[float, np.ndarray | None], float],
        *,
        u_max: float | None = None,
        device: str = "policy",
    ) -> None:
        if not callable(policy):
            raise TypeError(f"policy must be callable, got {type(policy).__name__}")
        if u_max is not None and not (math.isfinite(u_max) and u_max > 0):
            raise ValueError(f"u_max must be a finite number > 0 or None, got {u_max!r}")
        self.policy = policy
        self.u_max = u_max
        self.device = device

    def read(self, t: float, x: np.ndarray | None) -> InputSample:
        """``policy(t, x)``, validated and clamped."""
        raw = self.policy(t, x)
        v, why = coerce_value(raw)
        if v is None:
            assert why is not None
            return InputSample(0.0, self.device, raw, frozenset({why, "neutral"}))
        if self.u_max is not None and abs(v) > self.u_max:
            return InputSample(
                math.copysign(self.u_max, v), self.device, raw, frozenset({"clamped"})
            )
        return InputSample(v, self.device, raw)

    def describe(self) -> dict[str, Any]:
        """Settings for the session log."""
        name = getattr(self.policy, "__qualname__", type(self.policy).__qualname__)
        return {"kind": "policy", "device": self.device, "policy": name, "u_max": self.u_max}
