"""The study runner: one participant's plan, step by step (no viser, no event loop).

The console's Study tab collects intent (the study, the participant id, pilot, simulated
participant, auto-advance). The app asks a :class:`StudyRunner` for the next pending step and
for what a step's :class:`~hitl_app.session.runtime.LiveSession` is built from; the runner only
asks the protocol (:mod:`hitl_app.study.protocol`): the condition order, the steps, what is
done and what is left all come from the study folder's logs (:func:`scan_study`), so that a
restart of ``serve`` followed by "Assign / resume" with the same participant id goes on where
the participant stopped. The one thing the folder cannot say is which breaks this process
already held (nothing is logged for a break): the runner keeps those; after a restart a break
before a trial that never started is held again.

A simulated participant (the study's simulated population, for pilots) is only allowed for a
pilot participant: checked for a new participant it makes the participant a pilot, and a
resumed participant who is no pilot is refused (their logs would mix a person and a model).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path

from hitl_app.config import SessionConfig
from hitl_app.errors import ConfigError
from hitl_app.study.config import StudyConfig, load_study, study_names
from hitl_app.study.fields import MAX_ID_CHARS, MAX_PATH_CHARS, too_long
from hitl_app.study.protocol import (
    ParticipantPlan,
    Step,
    StudyState,
    assign_participant,
    scan_study,
    study_folder,
)

__all__ = [
    "FILE_CHOICE",
    "SessionSettings",
    "StudyRequest",
    "StudyRunner",
    "format_left",
    "resolve_study",
]

FILE_CHOICE = "(study file below)"


def resolve_study(text: str | None) -> StudyConfig | None:
    """The study ``text`` names (a built-in study, or an existing TOML/JSON file), else None.

    ``hitl-app serve --study`` keeps its older meaning, a plain study id for ad-hoc sessions,
    whenever the text is neither; text that can only be a path (a ``/`` or a ``.toml`` or
    ``.json`` ending, which no id has) must name a readable study file (:class:`ConfigError`).
    """
    if not text:
        return None
    looks_like_path = "/" in text or "\\" in text or Path(text).suffix in (".toml", ".json")
    if text in study_names() or Path(text).is_file() or looks_like_path:
        return load_study(text)
    return None


def format_left(seconds: float) -> str:
    """``m:ss`` of the time left, rounded up."""
    s = max(0, math.ceil(seconds - 1e-9))
    return f"{s // 60}:{s % 60:02d}"


@dataclass(frozen=True)
class SessionSettings:
    """What the experimenter chose for the next ad-hoc session (the console's Session tab),
    or what a study step's session is shown as."""

    participant: str
    study: str
    preset: str
    scenario: str
    condition: str
    duration_s: float | None
    device: str
    simulated: bool
    block: str  # "practice" or "trial"
    trial: int
    trials: int

    def too_long(self) -> str | None:
        """Why the ids cannot be used (a field longer than its bound), or None."""
        return too_long(self.participant, name="Participant id", limit=MAX_ID_CHARS) or (
            too_long(self.study, name="Study", limit=MAX_ID_CHARS)
        )

    @property
    def label(self) -> str:
        """``Practice``, ``Trial n of N``, or ``Session n`` for an open-ended series of
        ad-hoc sessions (``trials`` 0: serve's autostarted sessions count on)."""
        if self.block == "practice":
            return "Practice"
        return (
            f"Session {self.trial}" if self.trials == 0 else f"Trial {self.trial} of {self.trials}"
        )

    @property
    def session_id(self) -> str:
        return "practice" if self.block == "practice" else f"trial{self.trial}"

    def metadata(self) -> dict[str, object]:
        """The ad-hoc session's log metadata: what it is (``kind``; ``attempt`` 1: an
        ad-hoc session is never a redo, the next one counts on), its label and numbers."""
        return {
            "pilot": "true" if self.simulated else "false",
            "block": self.block,
            "kind": "practice" if self.block == "practice" else "trial",
            "attempt": "1",
            "label": self.label,
            "trial": self.trial,
            "trials": self.trials,
        }


@dataclass(frozen=True)
class StudyRequest:
    """What the experimenter chose in the Study tab (read when "Assign / resume" is pressed)."""

    study: str  # a built-in study name or a path
    participant: str = ""  # empty: the next participant, assigned by the protocol
    pilot: bool = False
    simulated: bool = False


@dataclass
class StudyRunner:
    """A participant's plan in a study folder, and the breaks held in this process."""

    study: StudyConfig
    folder: Path
    plan: ParticipantPlan
    state: StudyState
    simulated: bool = False
    held: set[int] = field(default_factory=set)  # indices of breaks held (or ended) here
    _numbers: dict[int, tuple[int, int]] | None = field(default=None, repr=False)

    @classmethod
    def assign(cls, req: StudyRequest, sessions_root: str | Path) -> StudyRunner:
        """Open the study, scan its folder and assign (or resume) the participant."""
        why = too_long(req.study, name="Study file", limit=MAX_PATH_CHARS) or too_long(
            req.participant, name="Participant id", limit=MAX_ID_CHARS
        )
        if why is not None:
            raise ConfigError(why)
        study = load_study(req.study.strip())
        folder = study_folder(study, sessions_root)
        state = scan_study(study, folder)
        pid = req.participant.strip() or None
        plan = assign_participant(study, folder, pid, pilot=req.pilot or req.simulated, state=state)
        if req.simulated and not plan.pilot:
            raise ConfigError(
                f"participant {plan.participant} is no pilot: the simulated participant only"
                " runs pilot participants"
            )
        return cls(study, folder, plan, state, simulated=req.simulated)

    # ------------------------------------------------------------------ the sequence
    def refresh(self) -> None:
        """Scan the folder again (after a step's log is finished)."""
        self.state = scan_study(self.study, self.folder)

    def pending(self) -> list[Step]:
        """The steps left (the protocol's), without the breaks held in this process."""
        return [s for s in self.plan.pending(self.state) if s.index not in self.held]

    def next_step(self) -> Step | None:
        """The next step to run; None when the participant is through."""
        left = self.pending()
        return left[0] if left else None

    def hold(self, step: Step) -> None:
        """A break was held (or ended early by the experimenter)."""
        self.held.add(step.index)

    def label(self, step: Step) -> str:
        """What the participant page shows: ``Practice``, ``Trial n of N`` or ``Break``."""
        if step.kind == "break":
            return "Break"
        if step.kind == "questionnaire":
            assert step.questionnaire is not None
            return step.questionnaire.title
        n, total = self._numbering()[step.index]
        if step.kind == "practice":
            return "Practice" if total == 1 else f"Practice {n} of {total}"
        return f"Trial {n} of {total}"

    def _numbering(self) -> dict[int, tuple[int, int]]:
        """Step index -> (n, N) among the steps of its kind (built once: the plan is fixed)."""
        if self._numbers is None:
            counts: dict[str, int] = {}
            seen: dict[int, tuple[str, int]] = {}
            for s in self.plan.steps:
                counts[s.kind] = counts.get(s.kind, 0) + 1
                seen[s.index] = (s.kind, counts[s.kind])
            self._numbers = {i: (n, counts[kind]) for i, (kind, n) in seen.items()}
        return self._numbers

    def session_args(self, step: Step) -> tuple[SessionConfig, dict]:
        """The step's session config, and where and how its log is named: ``sessions_dir``,
        ``ids`` (:meth:`ParticipantPlan.log_ids`) and ``extra_metadata``, as a session
        host's ``open`` takes them."""
        cfg = self.plan.session_config(step, simulated=self.simulated)
        attempt = self.state.next_attempt(self.plan.participant, step.number)
        meta = dict(self.plan.metadata(step, attempt=attempt), label=self.label(step))
        return cfg, {
            "sessions_dir": self.folder,
            "ids": self.plan.log_ids(step),
            "extra_metadata": meta,
        }

    # ------------------------------------------------------------------ display
    def status(self, step: Step, *, _pending=None, _logs=None) -> str:
        """``done``, ``pending``, ``redo`` (earlier logs, none completed), ``held``, ``passed``."""
        if step.kind == "break":
            if step.index in self.held:
                return "held"
            pending = _pending if _pending is not None else self._pending_indices()
            return "pending" if step.index in pending else "passed"
        if step.kind == "questionnaire":
            files = [
                e for e in self.state.answer_entries(self.plan.participant)
                if e.step_index == step.index
            ]  # fmt: skip
            if any(e.completed for e in files):
                return "done"
            return "redo" if files else "pending"
        logs = _logs if _logs is not None else self._logs_by_number()
        entries = logs.get(step.number, [])
        if any(e.completed for e in entries):
            return "done"
        return "redo" if entries else "pending"

    def _pending_indices(self) -> set[int]:
        return {s.index for s in self.plan.pending(self.state)}

    def _logs_by_number(self) -> dict[int | None, list]:
        out: dict[int | None, list] = {}
        for e in self.state.entries(self.plan.participant):
            out.setdefault(e.number, []).append(e)
        return out

    def markdown(self, current: Step | None = None) -> str:
        """The plan for the console: order, Latin-square row, every step with its status."""
        p, st = self.plan, self.study
        who = "resumed" if p.resumed else "new"
        flags = [f for f, on in (("pilot", p.pilot), ("simulated", self.simulated)) if on]
        pending, logs = self._pending_indices(), self._logs_by_number()  # once: linear
        done = sum(1 for s in p.trials if self.status(s, _pending=pending, _logs=logs) == "done")
        lines = [
            f"**{st.id}** · participant **{p.participant}** ({who}, index {p.index})"
            + (f" · {', '.join(flags)}" if flags else ""),
            "",
            f"Condition order: **{' → '.join(p.order)}** (row {p.row} of the study's"
            f" {st.counterbalance} design)",
            "",
            f"{done} of {len(p.trials)} logged steps done · folder `{self.folder}`",
            "",
        ]
        for s in p.steps:
            mark = self.status(s, _pending=pending, _logs=logs)
            if current is not None and s.index == current.index:
                mark = "**running**"
            elif mark == "done":
                mark = "done ✓"
            what = self.label(s)
            if s.kind == "questionnaire":
                where = f"after {s.condition}" if s.after == "condition" else f"after #{s.session}"
                lines.append(
                    f"{s.index + 1}. {what} · {where if s.after != 'end' else 'at the end'}"
                    f" · {mark}"
                )
                continue
            if s.kind != "break":
                what += f" · {s.condition}"
            extra = ""
            if s.kind != "break":
                if here := logs.get(s.number, []):
                    extra = " · " + ", ".join(
                        f"`{e.path.name}`"
                        + ("" if e.completed else " (crashed)" if e.crashed else " (stopped)")
                        for e in here
                    )
            lines.append(f"{s.index + 1}. {what} · {s.duration_s:g} s · {mark}{extra}")
        if not [i for i in pending if i not in self.held]:
            lines += ["", "**The participant's study is complete.**"]
        return "\n".join(lines)
