"""A study's steps on top of the conductor: assign, next, abort, auto-advance and breaks.

:class:`StudySteps` asks a :class:`~hitl_app.study.runner.StudyRunner` which step is next and
what its session is built from (the protocol's config, ids and metadata, logged under
``sessions/<study id>/``), has the :class:`~hitl_app.serve.conductor.Conductor` open and run
a trial's session, and counts a break down on the participant page itself. With
auto-advance on, the next step starts a second after one *completes*; an aborted trial (its
log ends "aborted by the experimenter", so resume redoes it) or a break ended early stops
the advance. No viser, no threads: it runs on the app's loop and writes the conductor's state.

A questionnaire step shows its items on the participant page one at a time
(:class:`~hitl_app.serve.state.FormView`, phase ``questionnaire``); each answer the page
sends is checked, written to the step's answers file at once
(:class:`~hitl_app.study.answers.FormRun`; a refused one stays on the item with the reason)
and the next item shown; after the last the step is done. Abort ends the file "aborted by
the experimenter" and the step is asked again, into a new file, on resume.
"""

from __future__ import annotations

import asyncio
import math

from hitl_app.config import SessionConfig
from hitl_app.errors import HitlError
from hitl_app.serve.conductor import Conductor, Session
from hitl_app.serve.state import WAITING_SCREEN, FormView, Phase
from hitl_app.study.answers import AnswerLog, FormRun
from hitl_app.study.protocol import Step
from hitl_app.study.runner import SessionSettings, StudyRequest, StudyRunner, format_left

__all__ = ["StudySteps"]


#: Files of the study folder skipped at Assign that get a console note each (then a count).
FOREIGN_NOTES = 5


def note_skipped(c: Conductor, skipped: list[tuple]) -> None:
    """The study folder's skipped files (a FIFO, a device, a foreign log): a console line
    each, up to :data:`FOREIGN_NOTES`, then how many more."""
    for _, why in skipped[:FOREIGN_NOTES]:
        c.note(f"study folder: skipped {why}", level="warning", log=False)
    if len(skipped) > FOREIGN_NOTES:
        c.note(
            f"study folder: {len(skipped) - FOREIGN_NOTES} more files skipped"
            " (`hitl-app study status` lists them)",
            level="warning",
            log=False,
        )


class StudySteps:
    """The Study tab's actions (see the module docstring); every method runs on the loop.

    Parameters
    ----------
    conductor : Conductor
    advance_delay_s : float
        How long after a completed step auto-advance starts the next.
    """

    def __init__(self, conductor: Conductor, *, advance_delay_s: float = 1.0) -> None:
        self.c = conductor
        self.advance_delay_s = advance_delay_s
        self.runner: StudyRunner | None = None  # the assigned participant's plan
        self.step: Step | None = None  # the study step running (trial or break)
        self.auto = False
        self._assigning = False  # a participant is being assigned (off the loop)
        self._assign_task: asyncio.Task | None = None
        self._break_task: asyncio.Task | None = None
        self._break_cut = False
        self._advance: asyncio.TimerHandle | None = None
        self.form: FormRun | None = None  # the questionnaire being answered
        conductor.busy_elsewhere = lambda: self._assigning or self.in_break or self.asking
        conductor.step_ended = self._step_ended
        conductor.on_answer = self.answer

    @property
    def in_break(self) -> bool:
        return self._break_task is not None and not self._break_task.done()

    @property
    def asking(self) -> bool:
        """A questionnaire is on the participant's page."""
        return self.form is not None

    def _says(self, text: str) -> None:
        self.c.update(study=self.c.said(text))

    def _show_plan(self) -> None:
        if self.runner is not None:
            self.c.update(plan=self.runner.markdown(self.step))

    # ------------------------------------------------------------------ assign
    def assign(self, req: StudyRequest) -> None:
        """Open the study, assign or resume the participant and show the plan: the folder's
        scan and the plan run off the loop (a big study must not stall pages and sockets)."""
        if self.c.busy:
            self._says("A session or break is running: abort it first.")
            return
        self._assigning = True
        self._assign_task = asyncio.create_task(self._assign(req))

    async def _assign(self, req: StudyRequest) -> None:
        try:
            runner = await asyncio.to_thread(StudyRunner.assign, req, self.c.sessions_dir)
            text = await asyncio.to_thread(runner.markdown, None)
        except (HitlError, ValueError, OSError) as err:
            self._says(f"Cannot assign: {err}")
            return
        finally:
            self._assigning = False
        self.runner, self.step = runner, None
        self.c.instructed = not self.c.instructions  # a new participant reads them first
        self.c.on_ready = None
        plan = runner.plan
        nxt = runner.next_step()
        what = "resumed" if plan.resumed else "assigned"
        self.c.update(study_participant=plan.participant)
        self._says(
            f"Participant **{plan.participant}** {what}; "
            + (f"next: **{runner.label(nxt)}**." if nxt else "nothing left to run.")
        )
        self.c.note(f"study {runner.study.id}: participant {plan.participant} {what}")
        note_skipped(self.c, runner.state.foreign)
        self.c.update(plan=text)

    # ------------------------------------------------------------------ next
    def set_auto(self, on: bool) -> None:
        """The auto-advance box changed (unchecked: the current step is the last)."""
        self.auto = on
        if not on and self._advance is not None:
            self._advance.cancel()
            self._advance = None

    def next(self, *, auto: bool = False) -> None:
        """Run the participant's next pending step."""
        self._advance = None
        r = self.runner
        if r is None:
            self._says("Assign a participant first (**Assign / resume**).")
            return
        if self.c.busy:
            self._says("A session or break is running: wait or abort it first.")
            return
        self.auto = auto
        r.refresh()
        step = r.next_step()
        if step is None:
            self.step, self.auto = None, False
            self._says(f"Participant **{r.plan.participant}** has finished the study.")
            self.c.update(label="Thank you", screen=("done", "", None))
            self._show_plan()
            return
        label = r.label(step)
        first_practice = next((x for x in r.plan.steps if x.kind == "practice"), None)
        if (
            not r.simulated
            and step is first_practice
            and self.c.instruct(
                lambda: self.next(auto=auto),
                r.study.instructions,
                device=r.study.input.device,
                spring=r.study.input.slider_spring,
            )
        ):
            self._says(
                f"Instructions on the participant's page before **{label}**:"
                " waiting for the participant to press Start (again: skip them)."
            )
            return
        if step.kind == "break":
            self.step, self._break_cut = step, False
            self._break_task = asyncio.create_task(self._run_break(step))
            self._show_plan()
            return
        if step.kind == "questionnaire":
            self._ask(r, step)
            return

        def fail(err: Exception) -> None:
            self.auto = False
            self._says(f"Cannot start {label}: {err}")

        try:
            cfg, args = r.session_args(step)
        except (HitlError, ValueError, OSError) as err:
            fail(err)
            return
        args["extra_metadata"] |= {"served_by": "hitl-app serve"}
        self.c.open_then(
            lambda session: self._launch(r, step, cfg, session),
            fail,
            cfg,
            person=not r.simulated,
            **args,
        )

    def _launch(self, r: StudyRunner, step: Step, cfg: SessionConfig, session: Session) -> None:
        trials = [s for s in r.plan.steps if s.kind == step.kind]
        st = SessionSettings(
            participant=r.plan.participant,
            study=r.study.id,
            preset=r.study.id,
            scenario=r.study.id,
            condition=step.condition or "",
            duration_s=session.duration_s,
            device="simulated" if r.simulated else cfg.input.device,
            simulated=r.simulated,
            block=step.kind,
            trial=next(i for i, s in enumerate(trials) if s.index == step.index) + 1,
            trials=len(trials),
        )
        self.step = step
        self._says(f"**{r.label(step)}** ({step.condition}) running · log `{session.path.name}`")
        self.c.launch(session, st)
        self._show_plan()

    # ------------------------------------------------------------------ questionnaires
    def _ask(self, r: StudyRunner, step: Step) -> None:
        q = step.questionnaire
        assert q is not None
        try:
            log = AnswerLog.create(
                r.folder, stem=step.answers_stem, ids=r.plan.answer_ids(step), questionnaire=q
            )
        except (HitlError, ValueError, OSError) as err:
            self.auto = False
            self._says(f"Cannot start the questionnaire {q.name}: {err}")
            return
        self.step, self.form = step, FormRun(q, log, step.index)
        self.c.note(f"questionnaire {q.name}: answers to {log.path.name}", log=False)
        self._says(f"**{q.title}** on the participant's page · answers `{log.path.name}`")
        self._show_form()
        self._show_plan()

    def _show_form(self) -> None:
        f = self.form
        assert f is not None and f.item is not None
        q = f.questionnaire
        view = FormView(
            step=f.step_index,
            title=q.title,
            n=f.index + 1,
            count=len(q.items),
            item=f.item.model_dump(mode="json"),
            intro=q.intro if f.index == 0 else "",
            error=f.error,
        )
        self.c.update(
            phase=Phase.QUESTIONNAIRE, screen=("questionnaire", "", None), form=view, label=None
        )

    def answer(self, step: int, item: str, value: object) -> None:
        """The page's answer to the item shown (another step's, or none shown: ignored)."""
        f = self.form
        if f is None or step != f.step_index:
            return
        try:
            taken = f.give(item, value)
        except OSError as err:  # the disk: the experimenter must know, the page stays
            self._says(f"Cannot write the answers: {err}")
            return
        if not taken:
            self._show_form()  # the reason under the item
            return
        if not f.done:
            self._show_form()
            return
        self.form = None
        q = f.questionnaire
        self.c.update(phase=Phase.IDLE, screen=WAITING_SCREEN, form=None)
        self.c.note(f"questionnaire {q.name} answered")
        self._step_ended(True, f"{q.title}: answered")

    def _stop_form(self, reason: str) -> None:
        f, self.form = self.form, None
        if f is None:
            return
        try:
            f.abort(reason)
        except OSError as err:
            self.c.note(f"questionnaire: cannot end the answers file: {err}", level="warning")
        self.c.update(phase=Phase.IDLE, screen=WAITING_SCREEN, form=None)

    # ------------------------------------------------------------------ abort, breaks
    def abort(self) -> None:
        """End the running step: a trial's log ends "aborted by the experimenter" (it is redone
        on resume); a break ends now. Auto-advance stops either way."""
        self.set_auto(False)
        if self.in_break:
            self._break_cut = True
            assert self._break_task is not None
            self._break_task.cancel()
        elif self.asking:
            self._stop_form("aborted by the experimenter")
            self.c.note("questionnaire aborted by the experimenter")
            self._step_ended(False, "Questionnaire aborted")
        elif self.step is not None and self.c.active:
            self.c.abort()
        else:
            self._says("No study step is running.")

    def cancel(self) -> None:
        """The server stops: no advance, no break."""
        self.auto = False
        if self._advance is not None:
            self._advance.cancel()
            self._advance = None
        if self.in_break:
            assert self._break_task is not None
            self._break_task.cancel()
        self._stop_form("the server stopped")

    async def _run_break(self, step: Step) -> None:
        assert self.runner is not None
        loop = asyncio.get_running_loop()
        self.c.update(phase=Phase.BREAK, label="Break")
        end = loop.time() + step.duration_s
        try:
            while (left := end - loop.time()) > 0:
                self.c.update(screen=("break", format_left(left), None))
                self._says(f"**Break**: {format_left(left)} left")
                await asyncio.sleep(left - math.ceil(left - 1e-9) + 1.0)  # to the next second
        except asyncio.CancelledError:
            if not self._break_cut:
                raise
        self.runner.hold(step)
        self.c.update(phase=Phase.IDLE, screen=None, label=None)
        how = "ended early by the experimenter" if self._break_cut else "over"
        self.c.note(f"break {how}")
        self._step_ended(not self._break_cut, f"Break {how}")

    def _step_ended(self, completed: bool, what: str = "") -> None:
        """After a study step: show the plan; with auto-advance go on after a completed one."""
        if self.step is None or self.runner is None:
            return
        self.step = None
        self.runner.refresh()
        nxt = self.runner.next_step()
        self._show_plan()
        then = f"next: **{self.runner.label(nxt)}**" if nxt else "the participant is through"
        self._says(f"{what} · {then}")
        if completed and self.auto:
            loop = asyncio.get_running_loop()
            self._advance = loop.call_later(self.advance_delay_s, lambda: self.next(auto=self.auto))
        elif nxt is None and completed:
            self.c.update(screen=("done", "", None))
