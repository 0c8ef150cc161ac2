"""A simulated participant as the input source of a live session (``source="sim"``): the LQ
player reading its own input, or the key-presser whose keys go through the same
:class:`~hitl_app.session.steering.InputHub` as a person's."""

from __future__ import annotations

import numpy as np

from hitl_app.config import SessionConfig
from hitl_app.session.inputs import InputSample
from hitl_app.session.steering import U_H_PER_RIGHT, InputHub
from hitl_app.sim.controller import SharedController
from hitl_app.sim.human import SimulatedHuman

__all__ = ["SimulatedKeyboardParticipant", "SimulatedParticipant"]

_CLAMPED = frozenset({"clamped"})


class SimulatedParticipant:
    """The optimal LQ participant as an input source of a live session."""

    device = "simulated"

    def __init__(self, human: SimulatedHuman, controller: SharedController, session_time) -> None:
        self.human = human
        self.controller = controller
        self.session_time = session_time  # the participant lives in session time, not clock time

    def read(self, t: float, x: np.ndarray | None) -> InputSample:
        self.human.respond_to(self.session_time(), self.controller.q_a)
        u = self.human.act(x)
        flags = _CLAMPED if self.human.saturated else frozenset()
        return InputSample(u_h=u, device=self.device, raw=u, flags=flags)


class SimulatedKeyboardParticipant(SimulatedParticipant):
    """A simulated keyboard participant (``human.device = "keyboard"``) pressing the arrow
    keys of the live session's keyboard input: the held key goes into an
    :class:`~hitl_app.session.steering.InputHub`, which ramps, signs and flags it exactly as it
    does a person's keys from the page."""

    device = "keyboard"

    def __init__(self, human, controller, session_time, config: SessionConfig) -> None:
        super().__init__(human, controller, session_time)
        self.hub = InputHub(
            config.input.model_copy(update={"device": "keyboard"}),
            clock=session_time,
            dt=config.dt,
        )
        self._right = 1.0 if U_H_PER_RIGHT > 0 else -1.0  # the key for u_h > 0

    def read(self, t: float, x: np.ndarray | None) -> InputSample:
        now = self.session_time()
        self.human.respond_to(now, self.controller.q_a)
        key = self.human.key(self.human.wanted(x))  # in u_h's direction
        self.hub.push(self._right * key, "keyboard", now)
        return self.hub.read(now, x)
