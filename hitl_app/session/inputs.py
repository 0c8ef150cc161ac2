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

Shaping, the latest value of a pushed device and the participant's hub are in
:mod:`hitl_app.session.steering`.
"""

from __future__ import annotations

import math
import numbers
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any, Protocol, runtime_checkable

import numpy as np

__all__ = [
    "InputSample",
    "InputSource",
    "PolicyInput",
    "ScriptedInput",
    "coerce_value",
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
