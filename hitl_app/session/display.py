"""The participant's display latency, measured in every live session on the participant's machine.

The chain of one input, and who stamps each link (``static/page.js``, the wrapper page;
``static/view-probe.js``, the scene's frame; :class:`~hitl_app.session.steering.InputHub`, the
session):

1. the page stamps each change of input (a key pressed or released, the stick or the slider
   moved) with ``performance.now()`` and a sequence number ``seq``, and sends it at once
   (``t_in``, ``t_sent``: the slider waits at most 20 ms between two messages);
2. the server stamps its arrival (``time.perf_counter``); the session's tick that first
   takes it in stamps its read: ``arrival_to_tick``;
3. that tick's scene update carries ``(tick, seq)`` (the tick marker,
   :data:`hitl_app.gui.participant.TICK_NODE`); the frame stamps the websocket message that
   brings it (``t_received``: viser's worker hands the decoded message to the page) and the
   animation frame whose callback applied it and drew the scene (``t_drawn``);
4. the page sends the samples ``[seq, tick, t_sent - t_in, t_received - t_in,
   t_drawn - t_in]`` once a second, with its frame rate, its WebGL renderer string and
   the round trip of its socket.

Only the first message of a change carries its ``seq`` (a held key's repeats and a pad's
unchanged polls do not), and a sample counts only if a tick of this session read its
``seq``: an input made before the session started (the one the first tick finds waiting:
it waited for the start, not for the screen), or superseded by a newer one within the same
tick (the tick read only the newer value), measures nothing and is left out.

A session whose measurement failed says so: ``hitl_app.display`` always has ``status``
(:func:`display_status`) and ``inputs``, the input changes the session took in, beside
``samples``, those that came back drawn, and ``unstamped``, the changes of the session's
device that arrived without a ``seq`` (:attr:`~hitl_app.session.steering.InputHub.unstamped`:
the page lost their number, so they cannot be measured); ``failed: ...`` when the session
took inputs in and none came back (or the page never reported, or every change came
unstamped), ``partial: ...`` when fewer than half did or some came unstamped; ``no input``
only when no change of the device arrived at all.

Clocks. Every page stamp is on the wrapper page's own timeline (``performance.now()``): the
frame's stamps are moved onto it by the difference of the two documents'
``performance.timeOrigin`` (one browser, one monotonic clock), so ``input_to_received`` and
``input_to_drawn`` are differences on one clock and need no alignment with the server. Only
``input_to_tick`` spans both machines: it is ``(t_sent - t_in) + rtt / 2 + arrival_to_tick``,
the page's own delay, half the socket's round trip (the median of the page's last pings,
an estimate of the one-way time) and the server's arrival-to-read on the server's clock.

:class:`DisplayLatency` (one per session, on the loop's thread) keeps what the session knows
(which tick took in which ``seq``, and after how long), turns each page sample into a
``/display`` record and at the end the ``hitl_app.display`` metadata record.
"""

from __future__ import annotations

import math
from collections import OrderedDict
from typing import Any

import numpy as np

from hitl_app.log.layout import DISPLAY_METADATA, DISPLAY_TOPIC

__all__ = [
    "DISPLAY_METADATA",
    "DISPLAY_TOPIC",
    "WARN_P95_MS",
    "DisplayLatency",
    "display_stats",
    "display_status",
]

WARN_P95_MS = 100.0  # the console warns above this input-to-drawn p95
_KEEP = 4096  # ticks remembered for the page's late reports


def _finite(v: object) -> float | None:
    if isinstance(v, bool) or not isinstance(v, int | float):
        return None
    f = float(v)
    return f if math.isfinite(f) else None


def display_stats(input_to_drawn_ms) -> dict[str, float]:
    """p50, p95 and max of input-to-drawn latencies (ms), and their count."""
    a = np.asarray(input_to_drawn_ms, dtype=float)
    a = a[np.isfinite(a)]
    if not len(a):
        return {"samples": 0}
    return {
        "p50": float(np.percentile(a, 50)),
        "p95": float(np.percentile(a, 95)),
        "max": float(a.max()),
        "samples": int(len(a)),
    }


def display_status(inputs: int, samples: int, reports: int, unstamped: int = 0) -> str:
    """What a session's display measurement came to, in words for its log: ``ok``, ``no
    input`` (nothing to measure: no input change arrived at all), ``partial: ...`` (fewer
    than half of the inputs taken in came back drawn, or some input changes arrived without
    their display stamp, ``unstamped``) or ``failed: ...`` (none came back drawn, every
    change arrived unstamped, or the page never reported)."""
    if reports == 0:
        return (
            "failed: the page sent no display report (no participant page, a page without"
            " the display probe, or its socket was down)"
        )
    bare = f"{unstamped} input changes arrived without their display stamp (seq), not measured"
    if inputs == 0:
        if unstamped:
            return f"failed: the session took in no stamped input change; {bare}"
        return "no input: the session took in no input change to measure"
    if samples == 0:
        return (
            f"failed: none of the {inputs} inputs the session took in came back drawn"
            f" ({reports} reports from the page)" + (f"; {bare}" if unstamped else "")
        )
    if 2 * samples < inputs:
        return f"partial: {samples} of the {inputs} inputs the session took in came back drawn" + (
            f"; {bare}" if unstamped else ""
        )
    if unstamped:
        return f"partial: {samples} of the {inputs} stamped inputs came back drawn; {bare}"
    return "ok"


class DisplayLatency:
    """A session's display latency (see the module docstring)."""

    def __init__(self) -> None:
        self._taken: OrderedDict[int, tuple[int, float]] = OrderedDict()  # seq -> tick, wait s
        self.drawn_ms: list[float] = []
        self.fps: list[float] = []
        self.renderer = ""
        self.reports = 0
        self.seq = -1  # the newest input taken in
        self._first = True  # the next take is the session's first tick
        self.inputs = 0  # input changes taken in (measurable ones)
        self.unstamped = 0  # input changes that arrived without their seq (the source's)

    def take(self, source, tick: int) -> int:
        """After tick ``tick`` read ``source`` (an :class:`~hitl_app.session.steering.InputHub`,
        or any source with a ``taken`` (seq, wait s)): the newest input seq taken in so far
        (-1: none), noting the first tick of a new one. What the session's first tick finds
        arrived before the start: it is carried (the page learns it was taken in) but not
        measured."""
        taken = getattr(source, "taken", None)
        self.unstamped = int(getattr(source, "unstamped", 0) or 0)
        first, self._first = self._first, False
        if taken is not None and taken[0] > self.seq:
            self.seq = int(taken[0])
            if not first:
                self.taken(self.seq, tick, taken[1])
        return self.seq

    def log(self, writer, t: float, samples: list, fps=None, renderer=None, rtt_ms=None) -> None:
        """A page's report (:meth:`report`) on ``writer``'s ``/display`` at session time t."""
        for fields in self.report(samples, fps=fps, renderer=renderer, rtt_ms=rtt_ms):
            writer.log(DISPLAY_TOPIC, t, fields)

    def taken(self, seq: int, tick: int, wait_s: float | None) -> None:
        """Tick ``tick`` first took in the input ``seq``, ``wait_s`` after its arrival."""
        if int(seq) not in self._taken:
            self.inputs += 1
        self._taken[int(seq)] = (int(tick), float("nan") if wait_s is None else float(wait_s))
        while len(self._taken) > _KEEP:
            self._taken.popitem(last=False)

    def report(
        self, samples: list, *, fps: object = None, renderer: object = None, rtt_ms: object = None
    ) -> list[dict[str, Any]]:
        """One report of the page: its samples as ``/display`` fields (those that fit)."""
        self.reports += 1
        if isinstance(renderer, str) and renderer:
            self.renderer = renderer[:200]
        f = _finite(fps)
        if f is not None and f >= 0:
            self.fps.append(f)
        rtt = _finite(rtt_ms)
        out = []
        for smp in samples if isinstance(samples, list) else []:
            if not isinstance(smp, list | tuple) or len(smp) != 5:
                continue
            vals = [_finite(v) for v in smp]
            if any(v is None for v in vals):
                continue
            seq, tick, sent, received, drawn = vals
            if not (0 <= sent <= received <= drawn < 60_000):
                continue
            known = self._taken.get(int(seq))
            if known is None:  # no tick of this session read it (before the start, or
                continue  # superseded within a tick): its stamp measures nothing
            wait_ms = known[1] * 1e3
            to_tick = sent + (rtt / 2.0 if rtt is not None else float("nan")) + wait_ms
            self.drawn_ms.append(drawn)
            out.append(
                {
                    "seq": int(seq),
                    "tick": int(known[0]),
                    "tick_drawn": int(tick),
                    "input_to_tick": to_tick,
                    "input_to_received": received,
                    "input_to_drawn": drawn,
                    "input_to_sent": sent,
                    "arrival_to_tick": wait_ms,
                    "rtt": float("nan") if rtt is None else rtt,
                }
            )
        return out

    def metadata(self) -> dict[str, str]:
        """The ``hitl_app.display`` record: input-to-drawn p50 / p95 / max (ms), samples,
        the inputs taken in, the page's frames per second (median of its reports), its
        WebGL renderer and the measurement's :func:`display_status`."""
        st = display_stats(self.drawn_ms)
        fps = float(np.median(self.fps)) if self.fps else float("nan")
        out = {"samples": str(st["samples"]), "renderer": self.renderer or "unknown",
               "frames_per_s": f"{fps:.1f}", "reports": str(self.reports),
               "inputs": str(self.inputs), "unstamped": str(self.unstamped),
               "status": display_status(self.inputs, st["samples"], self.reports,
                                        self.unstamped)}  # fmt: skip
        for key in ("p50", "p95", "max"):
            out[f"input_to_drawn_ms_{key}"] = f"{st[key]:.1f}" if key in st else "nan"
        return out
