"""What an input device does to a participant's intent, as pure arithmetic.

The same rules shape the real devices in a live session (``hitl_app.session.steering``) and the
simulated participant's devices (``hitl_app.sim.human``), so a simulated keyboard participant
meets exactly the keyboard a person meets.

Keyboard ramp. A held arrow key ``d`` in {-1, 0, +1} drives the input towards ``d * F``
(``F`` the keyboard's full scale, ``InputConfig.keyboard_step``) at a bounded rate, one tick
of length ``dt`` at a time::

    target = d F
    rate   = rise   if d != 0 and u d >= 0        (pressing, from rest or further out)
             fall   otherwise                      (released, or reversing through 0)
    u_next = u + clip(target - u, -rate dt, rate dt)

so a tap gives a small input, a held key reaches full scale after ``F / rise`` seconds, and
a released key returns to 0 within ``|u| / fall`` seconds, never overshooting it.
"""

from __future__ import annotations

import math

__all__ = ["keyboard_ramp", "key_direction"]


def key_direction(value: object) -> int:
    """The held direction -1, 0 or +1 of a keyboard reading (its sign; 0 for none)."""
    if isinstance(value, bool) or not isinstance(value, int | float) or not math.isfinite(value):
        return 0
    return (value > 0) - (value < 0)


def keyboard_ramp(
    u: float, direction: int, dt: float, *, full_scale: float, rise_per_s: float, fall_per_s: float
) -> float:
    """One tick of the keyboard ramp (module docstring).

    Parameters
    ----------
    u : float
        The keyboard's output at the previous tick (input units).
    direction : int
        The held key: -1, 0 (none) or +1.
    dt : float
        Tick length, s.
    full_scale, rise_per_s, fall_per_s : float
        ``F`` (input units), the pressing rate and the releasing rate (input units per s).

    Returns
    -------
    float
        The output at this tick, in ``[-full_scale, full_scale]``.
    """
    target = direction * full_scale
    rate = rise_per_s if direction != 0 and u * direction >= 0 else fall_per_s
    step = rate * dt
    return u + min(max(target - u, -step), step)
