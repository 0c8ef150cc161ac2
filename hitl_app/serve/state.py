"""What ``hitl-app serve`` shows: one frozen :class:`ServeState`, replaced whole on each change.

The conductor (:mod:`hitl_app.serve.conductor`) and the study steps decide; they write a new
state with :func:`dataclasses.replace`. The display thread (:mod:`hitl_app.serve.display`)
reads the latest one, compares it with the one it drew last and draws what changed, as the
session loop publishes its :class:`~hitl_app.session.snapshot.Snapshot`. Nothing here imports
viser or the widgets.
"""

from __future__ import annotations

import enum
from dataclasses import dataclass
from typing import Any

from hitl_app.study.runner import SessionSettings

__all__ = [
    "GET_READY_SCREEN",
    "FormView",
    "Phase",
    "Said",
    "Screen",
    "ServeState",
    "WAITING_SCREEN",
]


class Phase(enum.StrEnum):
    """Where the participant is in the day: nothing running, a trial's countdown, a trial, its
    end screen, a break (the console's Break screen or a study break), or a questionnaire."""

    IDLE = "idle"
    COUNTDOWN = "countdown"
    RUNNING = "running"
    ENDED = "ended"
    BREAK = "break"
    QUESTIONNAIRE = "questionnaire"


# a participant screen: (kind, detail, text) as ParticipantView.show_screen takes them; None
# shows the scene (no screen over it)
Screen = tuple[str, str, str | None]
WAITING_SCREEN: Screen = ("waiting", "", None)
GET_READY_SCREEN: Screen = ("countdown", "", None)  # the countdown's card, before its number


@dataclass(frozen=True)
class Said:
    """A line for the console. ``n`` counts the lines said, so that the same words said twice
    are two changes (the live status overwrites the line meanwhile)."""

    text: str
    n: int


@dataclass(frozen=True)
class FormView:
    """The questionnaire item the participant page shows (screen kind ``questionnaire``).

    ``item`` is the item's definition as plain data (its ``type`` says how it is drawn);
    ``n`` of ``count`` its place; ``intro`` shows above the first item; ``error`` why the
    last answer was refused (empty: none)."""

    step: int
    title: str
    n: int
    count: int
    item: dict
    intro: str = ""
    error: str = ""


@dataclass(frozen=True)
class ServeState:
    """Everything the pages and the console show that the conductor decides.

    ``label`` None is the participant view's waiting text. ``session`` is the session whose
    snapshots are drawn (a new one: the history is cleared and its track drawn); ``ended``
    counts the sessions ended (the recorded-sessions list is read again). ``away_paused``:
    the running session was paused because the participant is away (its screen says so).
    """

    phase: Phase = Phase.IDLE
    screen: Screen | None = None
    label: str | None = None
    device: str = "none"
    away_paused: bool = False
    session: Any = None
    settings: SessionSettings | None = None
    ended: int = 0
    console: Said | None = None
    study: Said | None = None
    plan: str | None = None
    study_participant: str | None = None
    form: FormView | None = None
    notes: tuple[str, ...] = ()
    # the running person's session has had no input (u_h 0) for this long, s (0: it has);
    # set from NO_INPUT_WARN_S on, for the console's warning
    no_input_s: float = 0.0

    @property
    def active(self) -> bool:
        """A session is counting down or running."""
        return self.phase in (Phase.COUNTDOWN, Phase.RUNNING)
