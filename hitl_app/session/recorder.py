"""What a tick puts into the session log: one function per kind of record, shared by live
sessions and headless runs, so both write the same layout (``hitl_app.log.layout.CHANNELS``).

The recorder only builds plain dicts and hands them to the writer's queue; it does no I/O.
"""

from __future__ import annotations

import math

import numpy as np

from hitl_app.log.writer import SessionLogWriter
from hitl_app.sim.controller import Adaptation, ControlStep
from hitl_app.sim.plant import WorldPose, world_pose
from hitl_app.sim.track import Track


def _vec(a) -> list[float]:
    return np.asarray(a, dtype=float).ravel().tolist()


class SessionRecorder:
    """Turns ticks, adaptations and events into log messages.

    Parameters
    ----------
    writer : SessionLogWriter
    track : Track, for the world coordinates of ``/track/reference``
    """

    def __init__(self, writer: SessionLogWriter, track: Track) -> None:
        self.writer = writer
        self.track = track

    def tick(
        self,
        k: int,
        t: float,
        s: float,
        x: np.ndarray,
        w: np.ndarray,
        u_h: float,
        step: ControlStep,
        *,
        device: str,
        raw: float,
        flags=(),
        age: float | None = None,
        truth: tuple[np.ndarray, np.ndarray] | None = None,
        end_stop: bool = False,
    ) -> WorldPose:
        """The per-tick channels: state, references, input, control, estimate, eigenvalues.

        Returns the tick's world pose (for the display, so it is computed once)."""
        log = self.writer.log
        pose = world_pose(self.track, s, x)
        log("/plant/state", t, {"tick": k, "x": _vec(x), "s": float(s), "w": _vec(w)})
        log(
            "/track/reference",
            t,
            {
                "vehicle_ref": _vec(pose.centre),
                "manipulator_ref": _vec(pose.reference),
                "vehicle": _vec(pose.vehicle),
                "tip": _vec(pose.tip),
                "heading": float(pose.vehicle_heading),
            },
        )
        inp = {"tick": k, "device": device, "raw": float(raw), "u_h": float(u_h)}
        inp["flags"] = sorted(flags)
        if age is not None:
            inp["age"] = float(age)
        log("/input/raw", t, inp)
        control = {"tick": k, "u_h": float(u_h), "u_a": float(step.u_a), "K_a": _vec(step.K_a)}
        if end_stop:
            control["end_stop"] = True
        log("/control", t, control)
        est = {
            "tick": k,
            "K_h_hat": _vec(step.K_h_hat),
            "P_trace": step.rls_trace,
            "updated": step.rls_updated,
            "delay": float(step.delay_s),
            "lag": float(step.lag_s),
        }
        for key in ("fit", "sustained_fit"):
            if math.isfinite(getattr(step, key)):
                est[key] = float(getattr(step, key))
        if step.restarted:
            est["restarted"] = True
        if step.K_a_hat is not None:
            est["K_a_hat"] = _vec(step.K_a_hat)
        log("/estimate", t, est)
        if step.eig_real is not None:
            log("/eigenvalues", t, {"tick": k, "real": _vec(step.eig_real)})
        if truth is not None:
            log("/sim/human", t, {"tick": k, "K_h": _vec(truth[0]), "Q_h": _vec(truth[1])})
        return pose

    def adaptation(self, t: float, a: Adaptation, *, compute_s: float | None = None) -> None:
        """``/identification`` (when one ran) and ``/design`` for one adaptation result."""
        log = self.writer.log
        if a.estimate is not None:
            e = a.estimate
            log(
                "/identification",
                t,
                {
                    "tick": a.tick,
                    "Q_h_hat": _vec(e.q),
                    "status": e.status,
                    "found": bool(e.found),
                    "identifiability": float(e.identifiability),
                    "residual": float(e.residual),
                },
            )
        d = {
            "tick": a.tick,
            "tick_applied": a.tick_applied,
            "accepted": bool(a.accepted),
            "code": a.code,
            "reason": a.reason,
            "route": a.route,
            "route_why": a.route_why,
        }
        for key in (
            "max_eig_real", "J_g_before", "J_g_gain", "J_g_spread",
            "error_before", "error_gain", "error_spread", "J_g_rise", "J_g_above_offline",
        ):  # fmt: skip
            if math.isfinite(getattr(a, key)):
                d[key] = float(getattr(a, key))
        if a.design is not None:
            d |= {
                "Q_a": _vec(a.design.q_a),
                "K_a": _vec(a.design.K_a),
                "K_h_pred": _vec(a.design.K_h),
                "J_g": float(a.design.J_g),
            }
        if compute_s is not None:
            d["compute"] = float(compute_s)
        log("/design", t, d)

    def timing(
        self, k: int, t: float, loop_tick: int, scheduled: float, wake: float, compute: float
    ) -> None:
        self.writer.log(
            "/timing",
            t,
            {
                "tick": k,
                "loop_tick": loop_tick,
                "scheduled": scheduled,
                "wake": wake,
                "jitter": wake - scheduled,
                "compute": compute,
            },
        )

    def event(self, t: float, message: str, *, level: str = "info") -> None:
        self.writer.log_event(t, message, level=level, name="hitl_app.session")
