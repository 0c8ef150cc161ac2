"""The participant's input as the session reads it: one active device, neutral while away.

Every device (the viser slider, a gamepad and the arrow keys over the page server's
websocket) pushes into one :class:`InputHub` from whatever thread it runs on. Only the
session's active device (``InputConfig.device``) reaches the plant, through a
:class:`~hitl_app.session.inputs.LatestValueInput` that validates, shapes and flags every
value; the others are only kept for the console's device test. While the participant is away
(page closed, tab hidden) the hub reads as the neutral input 0 with the flags ``away`` and
``neutral``, so the log shows why.

The hub also measures the input latency: for each accepted value, the time from its arrival
at the server (``t_received``) to the tick that first reads it.

Sign convention (one place, :data:`U_H_PER_RIGHT`). A device's "right" (the slider pushed
right, the → key, the stick pushed right) moves the tip to the RIGHT on the participant's
screen. The model measures lateral offsets along the road's left normal (``d_m > 0``: the tip
left of its reference, :mod:`hitl_app.sim.plant`) and ``u_h > 0`` increases ``d_m``; the
participant's view looks down with the road's heading up the screen
(:mod:`hitl_app.gui.participant`), so the left normal is screen-left. Hence a device reading
``v`` (right positive, shaped as below) reaches the plant as ``u_h = U_H_PER_RIGHT * v`` with
``U_H_PER_RIGHT = -1``. The log keeps both: ``raw`` in device units (right positive) and
``u_h`` in the model's. The simulated participant works in ``u_h`` and never meets this.

Shaping per device (see :func:`hitl_app.session.inputs.shape_input`):

============  ===========================================================================
slider        dead zone, gain, ``u_max`` and full scale from ``InputConfig``; held value
gamepad       the same, axis 0 (the left stick's horizontal axis in the browser's standard
              mapping; any other pad's first axis); stale after ``stale_after_s`` (0.25 s
              when unset)
keyboard      the held direction -1, 0 or +1 (left, none, right; the page sends a release
              at once and repeats a held key every 100 ms: a HELD key is stale after
              ``stale_after_s``, 0.5 s when unset, and silence after a release is not lost
              input, only the keys at rest) RAMPS each tick
              (:func:`hitl_app.sim.devices.keyboard_ramp`) towards ``keyboard_step`` at
              ``keyboard_rise_per_s`` and back to 0 at ``keyboard_fall_per_s``; clamped to
              ``u_max``
============  ===========================================================================

The gamepad's response is linear outside the dead zone (:func:`~hitl_app.session.inputs.
shape_input`): ``u = gain sign(v) (|v| - d) F / (F - d)``, no step at the dead zone's edge.
"""

from __future__ import annotations

import math
import threading
import time
from collections import deque
from collections.abc import Callable
from typing import Any

import numpy as np

from hitl_app.config import PERSON_DEVICES, InputConfig
from hitl_app.errors import ConfigError
from hitl_app.session.inputs import InputSample, LatestValueInput
from hitl_app.sim.devices import key_direction, keyboard_ramp

__all__ = ["DEVICES", "GAMEPAD_STALE_S", "U_H_PER_RIGHT", "InputHub"]

DEVICES = PERSON_DEVICES
#: u_h per unit of a device's "right": the one sign between a person's device and the model
#: (module docstring). Right on the device is right on the screen.
U_H_PER_RIGHT = -1.0
GAMEPAD_STALE_S = 0.25  # a streaming gamepad that stops sending reads as neutral after this
KEYBOARD_STALE_S = 0.5  # a held key is repeated every 0.1 s: silence this long is a release


def make_mailbox(cfg: InputConfig, clock: Callable[[], float]) -> LatestValueInput:
    """The :class:`LatestValueInput` of the active device, shaped as the module table says."""
    if cfg.device == "keyboard":  # the held direction; InputHub.read ramps it
        stale_kb = cfg.stale_after_s if cfg.stale_after_s is not None else KEYBOARD_STALE_S
        return LatestValueInput(
            stale_after_s=stale_kb, device="keyboard", clock=clock, stale_at_rest=False
        )
    stale = cfg.stale_after_s
    if cfg.device == "gamepad" and stale is None:
        stale = GAMEPAD_STALE_S
    return LatestValueInput(
        dead_zone=cfg.dead_zone,
        gain=cfg.gain,
        u_max=cfg.u_max,
        full_scale=cfg.full_scale,
        stale_after_s=stale,
        device=cfg.device,
        clock=clock,
    )


class InputHub:
    """Input source of a session with a person (:class:`~hitl_app.session.inputs.InputSource`).

    Parameters
    ----------
    cfg : InputConfig
        The session's input settings; ``cfg.device`` is the active device.
    clock : callable () -> float, optional
        Time base of ``t_received``; the loop clock's (:func:`time.perf_counter`).
    dt : float, optional
        The session's tick, s: the keyboard ramps by one ``dt`` a read. None: by the time
        between reads (at most 0.1 s).
    """

    def __init__(
        self,
        cfg: InputConfig,
        *,
        clock: Callable[[], float] = time.perf_counter,
        dt: float | None = None,
    ) -> None:
        if cfg.device not in DEVICES:
            raise ConfigError(
                f"input.device must be one of {DEVICES} for a person, got {cfg.device!r}"
            )
        self.cfg = cfg
        self.device = cfg.device
        self.mailbox = make_mailbox(cfg, clock)
        self._clock = clock
        self.away = False
        self._rx_lock = threading.Lock()
        self._last_rx: float | None = None  # arrival time of the newest accepted value
        self._seen_rx: float | None = None
        self.latency_s: deque[float] = deque(maxlen=100_000)
        self.last_latency_s: float | None = None  # set by a read that took in a new value
        self.last_sample: InputSample | None = None
        self.latest_by_device: dict[str, tuple[object, float]] = {}
        self.dt = dt
        self._rx_seq: tuple[int, float] = (-1, 0.0)  # newest input change: seq, first arrival
        self.taken: tuple[int, float] | None = None
        """(seq, arrival-to-read s) of the newest input change taken in so far, or None."""
        self._kb_u = 0.0  # the keyboard ramp's output, device units (right positive)
        self._t_read: float | None = None

    # ------------------------------------------------------------------ producers
    def push(
        self, value: object, device: str, t_received: float | None = None, seq: int = -1
    ) -> bool:
        """Offer a value from ``device`` (any thread). Returns whether it reaches the plant.
        ``seq``: the page's number of the input change it carries (-1: none), for the
        display latency (:attr:`taken`)."""
        t = self._clock() if t_received is None else float(t_received)
        self.latest_by_device[device] = (value, t)
        if device != self.device:
            return False
        ok = self.mailbox.push(value, device, t)
        if ok:
            with self._rx_lock:
                self._last_rx = t
                if seq > self._rx_seq[0]:  # the first arrival of a new change
                    self._rx_seq = (int(seq), t)
        return ok

    def set_away(self, away: bool) -> None:
        """Count the input as neutral (True) or live again (False); any thread."""
        self.away = bool(away)

    # ------------------------------------------------------------------ the loop
    def read(self, t: float, x: np.ndarray | None = None) -> InputSample:
        """The active device's shaped latest value at loop time ``t`` (s); neutral if away."""
        sample = self.mailbox.read(t, x)
        if self.device == "keyboard":
            sample = self._ramp(t, sample)
        if sample.u_h != 0.0:  # device units, right positive -> the model's u_h
            sample = InputSample(
                U_H_PER_RIGHT * sample.u_h, sample.device, sample.raw, sample.flags, sample.age_s
            )
        seq, t_seq = self._rx_seq
        if seq >= 0 and (self.taken is None or seq > self.taken[0]):
            self.taken = (seq, max(t - t_seq, 0.0))
        rx = self._last_rx
        self.last_latency_s = None
        if rx is not None and rx != self._seen_rx:
            self._seen_rx = rx
            self.last_latency_s = max(t - rx, 0.0)
            self.latency_s.append(self.last_latency_s)
        if self.away:
            self._kb_u = 0.0
            sample = InputSample(
                0.0, sample.device, sample.raw, sample.flags | {"away", "neutral"}, sample.age_s
            )
        self.last_sample = sample
        return sample

    def _ramp(self, t: float, sample: InputSample) -> InputSample:
        """The keyboard's tick: ramp towards the held direction, clamp to ``u_max``."""
        if self.dt is not None:
            dt = self.dt
        else:
            dt = 0.0 if self._t_read is None else min(max(t - self._t_read, 0.0), 0.1)
        self._t_read = t
        c = self.cfg
        direction = 0 if "neutral" in sample.flags else key_direction(sample.u_h)
        self._kb_u = u = keyboard_ramp(
            self._kb_u,
            direction,
            dt,
            full_scale=c.keyboard_step,
            rise_per_s=c.keyboard_rise_per_s,
            fall_per_s=c.keyboard_fall_per_s,
        )
        flags = sample.flags - {"clamped"}  # of the held direction: no meaning here
        if u != 0.0:
            flags = flags - {"neutral"}  # still ramping down
        if abs(u) >= c.keyboard_step:  # a key held at full scale is at the keys' end stop
            flags = flags | {"clamped"}
        if abs(u) > c.u_max:
            u = math.copysign(c.u_max, u)
            flags = flags | {"clamped"}
        return InputSample(u, sample.device, sample.raw, flags, sample.age_s)

    # ------------------------------------------------------------------ reporting
    def latency_ms(self) -> np.ndarray:
        """Arrival-to-read latencies of the accepted values so far, ms, shape (n,)."""
        return np.array(self.latency_s) * 1e3

    def describe(self) -> dict[str, Any]:
        """Settings for the session log: device, shaping, staleness."""
        d = self.mailbox.describe()
        d["kind"] = "person"
        d["u_h_per_right"] = U_H_PER_RIGHT
        if self.device == "keyboard":
            d["keyboard_step"] = self.cfg.keyboard_step
            d["keyboard_rise_per_s"] = self.cfg.keyboard_rise_per_s
            d["keyboard_fall_per_s"] = self.cfg.keyboard_fall_per_s
            d["u_max"] = self.cfg.u_max
            d["ramp_dt"] = self.dt
        if self.device == "gamepad":
            d["axis"] = 0
        return d
