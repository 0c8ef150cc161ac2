"""The participant's steering, from the wire to the plant: the one home of that path.

The page's message (``gamepad``, ``keys``, ``slider``: :func:`check_message`, called by the
page server's parser) becomes one :class:`Steering` event at the server's edge
(:func:`steering_of`), with its arrival time and the page's ``seq``. A
:class:`SteeringChannel` carries it to the session: in the server's process
(``serve --in-process``, ``hitl-app run``) straight to the session's :class:`InputHub`, or to
the session's own process over its socket (:mod:`hitl_app.session.process`), where the tick
takes the waiting events in before it reads the hub. The hub keeps the latest value of the
session's device (:class:`LatestValueInput`: the value's check, :func:`coerce_value`, and its
count when it is no number) and, each tick, shapes it (:func:`shape_input`), ramps the keys
(:func:`hitl_app.sim.devices.keyboard_ramp`, the keyboard's model, which the simulated
key-pressing participant shares) and signs it (:data:`U_H_PER_RIGHT`) into ``u_h``.

The hub: one active device, neutral while away. Every device's events reach one
:class:`InputHub`, from whatever thread. Only the session's active device
(``InputConfig.device``) reaches the plant, through a :class:`LatestValueInput` that checks,
shapes and flags every value; the others are only kept for the console's device test.
While the participant is away (page closed, tab hidden) the hub reads as the neutral input 0
with the flags ``away`` and ``neutral``, so the log shows why.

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

Shaping per device (see :func:`shape_input`):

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

Shaping of a raw device value :math:`v` (:func:`shape_input`), dead zone :math:`d`,
full scale :math:`F`, gain :math:`g`:

.. math:: u = \\operatorname{clip}\\Big(g\\,\\operatorname{sign}(v)\\,
          \\max(\\min(|v|, F) - d, 0)\\,\\frac{F}{F - d},\\ -u_{max},\\ u_{max}\\Big)

so the dead zone has no step at its edge, :math:`\\pm F` still maps to :math:`\\pm g F`, and
nothing beyond the device's full scale (a browser can send ``1e308``) gives more.
"""

from __future__ import annotations

import math
import threading
import time
from collections import deque
from collections.abc import Callable
from typing import Any, NamedTuple, Protocol

import numpy as np

from hitl_app.config import PERSON_DEVICES, InputConfig
from hitl_app.errors import ConfigError, MalformedMessage
from hitl_app.session.inputs import InputSample, coerce_value
from hitl_app.sim.devices import key_direction, keyboard_ramp

__all__ = [
    "DEVICES",
    "GAMEPAD_STALE_S",
    "STEERING_TYPES",
    "U_H_PER_RIGHT",
    "InputHub",
    "LatestValueInput",
    "Steering",
    "SteeringChannel",
    "check_message",
    "shape_input",
    "steering",
    "steering_of",
]

_EMPTY: frozenset[str] = frozenset()

# --------------------------------------------------------------------------- the message
#: The page's steering messages and the device each one is.
STEERING_TYPES = {"gamepad": "gamepad", "keys": "keyboard", "slider": "slider"}
MAX_AXES = 32  # a gamepad's axes and buttons, at most (the Gamepad API reports 4 and 17)


def _numbers(msg: dict, key: str) -> list:
    v = msg.get(key, [])
    if not isinstance(v, list) or len(v) > MAX_AXES:
        raise MalformedMessage(f"{key!r} must be a list of at most {MAX_AXES} values")
    return v


def check_message(msg: dict) -> None:
    """The checks of a steering message's fields (:data:`STEERING_TYPES`): the page server's
    parser calls it; :class:`MalformedMessage` with one line says what is wrong. The value
    itself is checked where it is kept (:func:`coerce_value`: a NaN or a string is counted,
    never steers), so that a bad value is in the log, not a closed socket."""
    kind = msg["type"]
    if kind == "gamepad":
        _numbers(msg, "axes")
        _numbers(msg, "buttons")
        if not isinstance(msg.get("id", ""), str):
            raise MalformedMessage("'id' must be a string")
    elif "value" not in msg:
        raise MalformedMessage(f"{kind!r} needs a 'value'")
    if "seq" in msg:
        seq = msg["seq"]
        if isinstance(seq, bool) or not isinstance(seq, int) or not 0 <= seq < 2**53:
            raise MalformedMessage("'seq' must be an integer >= 0")


# --------------------------------------------------------------------------- the event
class Steering(NamedTuple):
    """One steering input at the server's edge: what every channel carries.

    Attributes
    ----------
    value
        The device's value as it came (right positive): a number as it is, a short string
        or ``"<type>"`` for anything else (never too deep or too big to send on).
    device
        ``slider``, ``gamepad`` or ``keyboard``.
    t_received
        Its arrival at the server (``time.perf_counter``).
    seq
        The page's number of the input change it carries (-1: none), for the display
        latency.
    """

    value: object
    device: str
    t_received: float
    seq: int = -1


def _plain(value: object) -> object:
    if value is None or isinstance(value, int | float):
        return value
    if isinstance(value, str):
        return value[:32]
    return f"<{type(value).__name__}>"


def steering(
    value: object, device: str, t_received: float | None = None, seq: int = -1
) -> Steering:
    """A :class:`Steering` event of ``value`` from ``device`` (stamped now when
    ``t_received`` is None)."""
    t = time.perf_counter() if t_received is None else float(t_received)
    return Steering(_plain(value), str(device)[:32], t, int(seq))


def steering_of(msg: dict, t_received: float) -> Steering:
    """The event of a checked steering message (:func:`check_message`): the pad's first
    axis, the slider's value or the keys' direction."""
    kind = msg["type"]
    if kind == "gamepad":
        axes = msg.get("axes", [])
        value = axes[0] if axes else None
    else:
        value = msg.get("value")
    return steering(value, STEERING_TYPES[kind], t_received, msg.get("seq", -1))


class SteeringChannel(Protocol):
    """What carries the participant's steering to a session: ``LocalSession`` (to its hub,
    in this process) and ``RemoteSession`` (over the socket to its process)."""

    def steer(self, event: Steering) -> None:
        """Hand on one event (any thread); never blocks."""
        ...

    def set_away(self, away: bool) -> None:
        """The participant left (True) or came back (False): the input reads neutral."""
        ...


# --------------------------------------------------------------------------- shaping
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


# --------------------------------------------------------------------------- the latest value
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


# --------------------------------------------------------------------------- the hub

DEVICES = PERSON_DEVICES
#: u_h per unit of a device's "right": the one sign between a person's device and the model
#: (module docstring). Right on the device is right on the screen.
U_H_PER_RIGHT = -1.0
GAMEPAD_STALE_S = 0.25  # a streaming gamepad that stops sending reads as neutral after this
KEYBOARD_STALE_S = 0.5  # a held key is repeated every 0.1 s: silence this long is a release
_NO_VALUE = object()  # InputHub: no value of the session's device yet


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
        self.unstamped = 0
        """Values of the session's device that changed it without a ``seq`` (the page numbers
        every change: one without is a change the display latency cannot measure). The
        session's first value is no change (it was there before the start)."""
        self._value: object = _NO_VALUE  # the device's last accepted raw value
        self._kb_u = 0.0  # the keyboard ramp's output, device units (right positive)
        self._t_read: float | None = None

    # ------------------------------------------------------------------ producers
    def take(self, event: Steering) -> bool:
        """One steering event (any thread; what every :class:`SteeringChannel` ends in).
        Returns whether it reaches the plant: the session's device, and a number."""
        return self.push(event.value, event.device, event.t_received, event.seq)

    def push(
        self, value: object, device: str, t_received: float | None = None, seq: int = -1
    ) -> bool:
        """Offer a value from ``device`` (any thread): :meth:`take` without an event (the
        tests' and the simulated keys' way in). Returns whether it reaches the plant.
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
                elif seq < 0 and self._value is not _NO_VALUE and value != self._value:
                    self.unstamped += 1
                self._value = value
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
