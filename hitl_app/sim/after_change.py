"""What follows a change of the participant: the estimate's restart, a hold, an undo.

The change detector (:mod:`hitl_app.games.change`) restarts the estimate when the input it
leaves unexplained jumps: the participant changed. Two things follow, in every route but the
model route's (``controller.change_hold_s``, ``controller.change_undoes_cost_designs``):

- **No design for** ``change_hold_s`` **(2 s)**: the first seconds' estimate mixes the
  participant before and after the change, and a cost identified from it can be far off. At
  fresh seeds 9806 and 9808 of the grid's ``Q_g x 0.3`` the cost identified 1.4 s after the
  restart had Q_h,1 = 5.3 where the participant's was 0.5, and its design ended J_g after
  the change at 1.025 and 1.022 x fixed (with the true cost, the same prediction rejects
  it). These verdicts are ``unsettled``; the controller's timers and starts ignore them.
- **The cost designs in force are undone**: they were for the cost of the participant
  before. The design in force before them comes back, the last law or model design, or else
  the offline design (code ``fallback``). At fresh seed 9800 of ``typical`` a cost design of
  57 s stayed in force for the changed participant and J_g after the change ended at 1.021 x
  fixed (0.967 undone). A law or model design stays: it answers a law, not a cost. Restoring
  the offline design over the law designs as well took the heavy remnant's fresh seed 9900
  from 0.949 to 1.032 x fixed: its law designs before the change served the participant
  after it too.

:func:`settling_verdict` is the adaptation's side (pure, on the job); :class:`ChangeMemory`
the controller's (the time since the restart, the design before the cost designs).
"""

from __future__ import annotations

import math

import numpy as np

from hitl_app.games import LawDesign

__all__ = ["ChangeMemory", "settling_verdict"]


def settling_verdict(job, hold_s: float, restores: bool, accepted, rejected):
    """The verdict on ``job`` while the estimate settles after a restart (None: it has
    settled, ``hold_s`` or more ago). ``accepted(design, reason, code)`` and
    ``rejected(code, reason)`` build the :class:`~hitl_app.sim.controller.Adaptation`."""
    if not job.since_restart_s < hold_s:
        return None
    warm = job.warm
    base = job.before_cost if job.before_cost is not None else job.offline
    ago = f"the estimate restarted {job.since_restart_s:.1f} s ago (a change of the participant)"
    cost_design = warm is not None and not isinstance(warm, LawDesign)
    if restores and base is not None and cost_design and not np.array_equal(warm.K_a, base.K_a):
        what = "the law design" if isinstance(base, LawDesign) else "the offline design"
        reason = f"{ago}: the cost designs in force were for the participant before; {what}"
        return accepted(base, f"{reason} in force before them", "fallback")
    return rejected("unsettled", f"{ago}: no design within change_hold_s {hold_s:g} s")


class ChangeMemory:
    """The controller's memory of the last restart of its estimate: the samples since it,
    and the design in force before the cost designs since the last law or model design (the
    offline design at first, and after every fallback)."""

    def __init__(self, offline, dt: float) -> None:
        self.dt = dt
        self.before_cost = offline
        self._samples = math.inf  # samples since the estimate last restarted (inf: never)

    @property
    def since_restart_s(self) -> float:
        return self._samples * self.dt

    def sample(self, restarted: bool) -> None:
        """One sample folded into the estimate; ``restarted``: it restarted the estimate."""
        self._samples = 0 if restarted else self._samples + 1

    def taken(self, design, code: str) -> None:
        """A design is now in force (accepted with ``code``)."""
        if code == "fallback" or isinstance(design, LawDesign):
            self.before_cost = design
