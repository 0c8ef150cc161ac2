"""The study protocol: condition orders, the participant's sequence of steps, assignment, resume.

This is the logic the experimenter console drives; it never opens a window and never writes a
log itself. A study's logs live in one folder, ``sessions/<study-id>/`` (:func:`study_folder`),
one MCAP file per trial, named by :func:`hitl_app.log.paths.session_log_path`
(``STUDY_PARTICIPANT_NN_CONDITION[-k].mcap``, ``NN`` the trial's number in the participant's
sequence; a redone trial gets the next free ``-k``; nothing is ever overwritten).

Use::

    state = scan_study(study, folder)                 # what the folder holds
    plan = assign_participant(study, folder, pilot=False, state=state)   # new or resumed
    for step in plan.pending(state):
        if step.kind == "break":
            ...                                        # show a countdown of step.duration_s
        else:
            cfg = plan.session_config(step, simulated=False)
            writer = SessionLogWriter.create(
                folder, plan.log_ids(step), config=cfg, extra_metadata=plan.metadata(step)
            )

Counterbalancing. The condition orders are the rows of a Latin square (:func:`latin_square`:
cyclic, or Williams' design, balanced for first-order carry-over). A new participant gets the
row with the fewest *completed* participants (every trial logged to its end; pilots do not
count), ties broken by the fewest participants in progress on that row, then the lowest row:
participants who abort leave no hole in the balance. The row, the order and the trial's place
in it are written into every log's metadata (:meth:`ParticipantPlan.metadata`), so the
folder alone says who is where: :func:`scan_study` rebuilds the state from the files.

Resume. A trial is done when a log of it ended with ``reason="completed"``; a crashed or
stopped one is redone under a new file name. :meth:`ParticipantPlan.pending` gives the steps
left, keeping a break only when the trial after it was never started.

Questionnaires. A study's ``[[questionnaires]]`` become steps of their own, after each
measured trial, after a condition's last trial, or once at the end (before the break that
follows). A questionnaire step is done when its answers file (:mod:`hitl_app.study.answers`)
ended ``completed``; one left half answered is asked again, into a new file.
"""

from __future__ import annotations

import json
import sys
from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal

from hitl_app.config import ScenarioConfig, SessionConfig
from hitl_app.errors import ConfigError, LogFormatError
from hitl_app.files import shown
from hitl_app.log.layout import TICK_TOPIC
from hitl_app.log.meaning import describe_damage
from hitl_app.log.paths import SessionIds, sanitize_id
from hitl_app.log.reader import SessionData, read_session
from hitl_app.study.answers import AnswerEntry, scan_answers
from hitl_app.study.config import StudyConfig, load_study, study_names, trial_config
from hitl_app.study.questionnaire import Questionnaire

StepKind = Literal["practice", "trial", "break", "questionnaire"]


# --------------------------------------------------------------------------- orders
def latin_square(n: int, kind: str = "latin-square") -> list[list[int]]:
    """Rows of condition indices, one order per row.

    ``latin-square``: ``n`` cyclic rows, ``row r = [r, r+1, ...] mod n``; ``williams``:
    Williams' design, every condition follows every other once (``n`` rows for even ``n``,
    ``2 n`` for odd); ``none``: the one row ``[0, ..., n-1]``.
    """
    if n < 1:
        raise ConfigError(f"a Latin square needs at least one condition, got {n}")
    if kind == "none":
        return [list(range(n))]
    if kind == "latin-square":
        return [[(r + j) % n for j in range(n)] for r in range(n)]
    if kind == "williams":
        first, lo, hi = [0], 1, n - 1
        while len(first) < n:
            first.append(lo)
            lo += 1
            if len(first) < n:
                first.append(hi)
                hi -= 1
        rows = [[(c + r) % n for c in first] for r in range(n)]
        if n % 2:
            rows += [row[::-1] for row in rows]
        return rows
    raise ConfigError(f"unknown counterbalance {kind!r}; known: latin-square, williams, none")


# --------------------------------------------------------------------------- steps
@dataclass(frozen=True)
class Step:
    """One step of a participant's sequence.

    Attributes
    ----------
    index
        0-based position in the sequence (breaks included).
    kind
        ``practice``, ``trial``, ``break`` or ``questionnaire``.
    duration_s
        Length of the trial or break, s.
    number
        1-based number among the practice and trial steps (0 for a break): the log's
        ``session`` id, ``NN``; a questionnaire's is the number of the trial it follows.
    condition
        The condition's name (None for a break).
    order_position
        0-based position of the condition in the participant's order (None for a break).
    block, block_index, repetition
        The block's name and index and the repetition within it (None for practice, break).
    trial_index
        0-based index of the trial within its condition, or of the practice trial (seeds).
    scenario
        The trial's scenario (None for a break).
    questionnaire, after
        A questionnaire step's definition and place (``trial``, ``condition``, ``end``).
    """

    index: int
    kind: StepKind
    duration_s: float
    number: int = 0
    condition: str | None = None
    order_position: int | None = None
    block: str | None = None
    block_index: int | None = None
    repetition: int | None = None
    trial_index: int | None = None
    scenario: ScenarioConfig | None = field(default=None, repr=False, compare=False)
    questionnaire: Questionnaire | None = field(default=None, repr=False, compare=False)
    after: str | None = None

    @property
    def session(self) -> str:
        """The log's session id: the step's number, two digits."""
        return f"{self.number:02d}"

    @property
    def is_trial(self) -> bool:
        """A practice or a measured trial (something that is logged)."""
        return self.kind in ("practice", "trial")

    @property
    def answers_stem(self) -> str:
        """A questionnaire step's answers file: ``NN_<after>-<name>`` (:mod:`.answers`)."""
        assert self.questionnaire is not None
        return f"{self.session}_{self.after}-{self.questionnaire.name}"


def build_steps(study: StudyConfig, order: list[str]) -> list[Step]:
    """The sequence for a participant with condition ``order``: practice, trials, breaks."""
    steps: list[Step] = []
    counter = {"number": 0}
    p, b = study.practice, study.breaks
    uses = [(u.after, u.questionnaire) for u in study.questionnaires]

    def ask(after: str, like: Step | None) -> None:
        for where, q in uses:
            if where != after:
                continue
            if like is None:
                steps.append(Step(len(steps), "questionnaire", 0.0, counter["number"]))
            else:
                steps.append(
                    Step(
                        len(steps),
                        "questionnaire",
                        0.0,
                        like.number,
                        like.condition,
                        like.order_position,
                        like.block,
                        like.block_index,
                        like.repetition,
                        like.trial_index,
                    )
                )
            object.__setattr__(steps[-1], "questionnaire", q)
            object.__setattr__(steps[-1], "after", after)

    def brk() -> None:
        if b.duration_s > 0 and steps and steps[-1].kind != "break":
            steps.append(Step(len(steps), "break", b.duration_s))

    def practice(position: int, cond: str) -> None:
        sc = study.practice_scenario()
        for k in range(p.trials):
            counter["number"] += 1
            steps.append(
                Step(
                    len(steps),
                    "practice",
                    sc.duration_s,
                    counter["number"],
                    p.condition or cond,
                    position,
                    trial_index=position * p.trials + k if p.when == "each-condition" else k,
                    scenario=sc,
                )
            )
        if p.trials and b.after_practice:
            brk()

    if p.when == "start":
        practice(0, order[0])
    for pos, cond in enumerate(order):
        if pos > 0 and b.between != "none":
            brk()
        if p.when == "each-condition":
            practice(pos, cond)
        ti = 0
        for bi, block in enumerate(study.blocks):
            sc = block.resolve()
            if bi > 0 and b.between in ("blocks", "trials"):
                brk()
            for rep in range(block.trials):
                if rep > 0 and b.between == "trials":
                    brk()
                counter["number"] += 1
                steps.append(
                    Step(
                        len(steps),
                        "trial",
                        sc.duration_s,
                        counter["number"],
                        cond,
                        pos,
                        block.name or f"block{bi + 1}",
                        bi,
                        rep,
                        ti,
                        sc,
                    )
                )
                ti += 1
                ask("trial", steps[-1])
        last = next(s for s in reversed(steps) if s.kind == "trial")
        ask("condition", last)
    ask("end", None)
    return steps


# --------------------------------------------------------------------------- a participant
@dataclass
class ParticipantPlan:
    """A participant's condition order and sequence of steps (new or resumed).

    Attributes
    ----------
    study
        The study.
    participant
        The participant id (file names, metadata).
    index
        0-based participant index (seeds, simulated participant's cost).
    row
        Row of the Latin square: the condition order.
    order
        Condition names in the participant's order.
    pilot
        A pilot session: flagged in every log, excluded from balance and statistics.
    steps
        The whole sequence (:func:`build_steps`).
    resumed
        The participant already had logs in the folder.
    """

    study: StudyConfig
    participant: str
    index: int
    row: int
    order: list[str]
    pilot: bool
    steps: list[Step]
    resumed: bool = False

    @property
    def trials(self) -> list[Step]:
        """The logged steps (practice and trials)."""
        return [s for s in self.steps if s.is_trial]

    def answer_ids(self, step: Step) -> dict[str, object]:
        """The ids in a questionnaire step's answers file (its ``start`` record)."""
        if step.kind != "questionnaire":
            raise ConfigError(f"step {step.index} is no questionnaire")
        return {
            "study": self.study.id,
            "participant": self.participant,
            "participant_index": self.index,
            "pilot": self.pilot,
            "step_index": step.index,
            "after": step.after,
            "condition": step.condition,
            "order_position": step.order_position,
            "condition_order": ",".join(self.order),
            "block": step.block,
            "trial_number": step.number,
            "trial_index": step.trial_index,
            "mode": self.study.condition(step.condition).mode if step.condition else None,
        }

    def metadata(self, step: Step, *, attempt: int = 1) -> dict[str, str]:
        """String metadata for the step's log (``extra_metadata`` of the writer).

        ``kind`` (``practice`` or ``trial``) and ``attempt`` (1 for the first log of the step,
        2, 3, ... for a redo after an abort or a crash: :meth:`StudyState.next_attempt`) say
        what the log is, so that an export can tell a trial from its redo."""
        if not step.is_trial:
            raise ConfigError(f"step {step.index} is a {step.kind}: it has no session log")
        return {
            "participant_index": str(self.index),
            "condition_order": ",".join(self.order),
            "order_row": str(self.row),
            "order_position": str(step.order_position),
            "counterbalance": self.study.counterbalance,
            "trial_number": str(step.number),
            "trial_index": str(step.trial_index),
            "block": step.block or "",
            "block_index": "" if step.block_index is None else str(step.block_index),
            "repetition": "" if step.repetition is None else str(step.repetition),
            "practice": "true" if step.kind == "practice" else "false",
            "kind": "practice" if step.kind == "practice" else "trial",
            "attempt": str(int(attempt)),
            # the study file as validated: `study status DIR` rebuilds the plan from a folder
            STUDY_DEFINITION_KEY: self.study.model_dump_json(),
            "pilot": "true" if self.pilot else "false",
            "mode": self.study.condition(step.condition or "").mode,
        }

    def log_ids(self, step: Step) -> SessionIds:
        """The ids of the step's log (its metadata: :meth:`metadata`)."""
        return SessionIds(self.study.id, self.participant, step.session, step.condition)

    def session_config(self, step: Step, *, simulated: bool = False) -> SessionConfig:
        """The step's session config (:func:`hitl_app.study.config.trial_config`)."""
        if not step.is_trial or step.scenario is None or step.condition is None:
            raise ConfigError(f"step {step.index} is a break: it has no session config")
        return trial_config(
            self.study,
            condition=step.condition,
            scenario=step.scenario,
            participant_index=self.index,
            trial_index=step.trial_index or 0,
            practice=step.kind == "practice",
            simulated=simulated,
        )

    def pending(self, state: StudyState) -> list[Step]:
        """The steps still to run: trials without a completed log, questionnaires without
        completed answers, and the breaks before trials never started (a trial that crashed
        is redone without its break)."""
        done = state.done_numbers(self.participant)
        tried = state.tried_numbers(self.participant)
        answered = state.answered_steps(self.participant)
        asks = not state.headless(self.participant)
        out: list[Step] = []
        nxt: Step | None = None  # the first trial after the step (one pass from the end)
        for s in reversed(self.steps):
            if s.kind == "questionnaire":
                if asks and s.index not in answered:
                    out.append(s)
            elif s.is_trial:
                if s.number not in done:
                    out.append(s)
                nxt = s
            elif nxt is not None and nxt.number not in tried:
                out.append(s)
        out.reverse()
        return out

    def complete(self, state: StudyState) -> bool:
        """Every practice and trial step has a completed log, every questionnaire step its
        completed answers (a headless participant's questionnaires are not asked)."""
        done = state.done_numbers(self.participant)
        answered = state.answered_steps(self.participant)
        asks = not state.headless(self.participant)
        return all(s.number in done for s in self.trials) and all(
            s.index in answered for s in self.steps if s.kind == "questionnaire" and asks
        )


# --------------------------------------------------------------------------- the folder
@dataclass
class LogEntry:
    """One log of the study folder, as the protocol sees it."""

    path: Path
    participant: str
    participant_index: int
    row: int | None
    order: list[str]
    number: int | None
    pilot: bool
    completed: bool
    crashed: bool
    damage: str = ""  # a damaged log's one line (what was skipped, ticks missing), if checked
    headless: bool = False  # run by ``study simulate``: no page, no one to answer


@dataclass
class StudyState:
    """What a study folder holds: the logs of this study, by participant; foreign files."""

    study: StudyConfig
    folder: Path
    logs: list[LogEntry] = field(default_factory=list)
    foreign: list[tuple[Path, str]] = field(default_factory=list)
    answers: list[AnswerEntry] = field(default_factory=list)

    def participants(self) -> list[str]:
        """Participant ids seen, by participant index."""
        seen: dict[str, int] = {}
        for e in self.logs:
            seen.setdefault(e.participant, e.participant_index)
        return sorted(seen, key=lambda p: (seen[p], p))

    def entries(self, participant: str) -> list[LogEntry]:
        """The logs of one participant."""
        return [e for e in self.logs if e.participant == participant]

    def done_numbers(self, participant: str) -> set[int]:
        """Trial numbers with a completed log."""
        return {e.number for e in self.entries(participant) if e.completed and e.number}

    def headless(self, participant: str) -> bool:
        """Whether every log of the participant was run headless (``study simulate``): there
        is no page to answer its questionnaires on, so they are not pending. (A simulated
        pilot in ``serve`` runs on the page: its questionnaires are asked.)"""
        entries = self.entries(participant)
        return bool(entries) and all(e.headless for e in entries)

    def answered_steps(self, participant: str) -> set[int]:
        """Indices of questionnaire steps with completed answers."""
        return {
            e.step_index
            for e in self.answers
            if e.participant == participant and e.completed and e.step_index is not None
        }

    def answer_entries(self, participant: str) -> list[AnswerEntry]:
        """The answers files of one participant (completed or not)."""
        return [e for e in self.answers if e.participant == participant]

    def next_attempt(self, participant: str, number: int) -> int:
        """The ``attempt`` of the next log of trial ``number``: 1 + the logs it already has
        (completed, stopped or crashed)."""
        return 1 + sum(1 for e in self.entries(participant) if e.number == number)

    def tried_numbers(self, participant: str) -> set[int]:
        """Trial numbers with any log (completed, stopped or crashed)."""
        return {e.number for e in self.entries(participant) if e.number}

    def plan_of(self, participant: str) -> ParticipantPlan:
        """The plan of a participant seen in the folder, rebuilt from its logs' metadata."""
        entries = self.entries(participant)
        if not entries:
            raise ConfigError(f"no logs of participant {participant!r} in {self.folder}")
        e = entries[0]
        if e.row is None:
            raise LogFormatError(f"{e.path}: no order_row in its metadata")
        names = [c.name for c in self.study.conditions]
        unknown = [c for c in e.order if c not in names]
        if unknown or sorted(e.order) != sorted(names):
            raise ConfigError(
                f"{e.path}: condition order {e.order} does not match the study's {names}"
            )
        return ParticipantPlan(
            self.study,
            participant,
            e.participant_index,
            e.row,
            list(e.order),
            e.pilot,
            build_steps(self.study, list(e.order)),
            resumed=True,
        )

    def row_counts(self, *, include_pilots: bool = False) -> tuple[list[int], list[int]]:
        """Per Latin-square row: (completed participants, participants in progress)."""
        n_rows = len(latin_square(len(self.study.conditions), self.study.counterbalance))
        done, busy = [0] * n_rows, [0] * n_rows
        for pid in self.participants():
            plan = self.plan_of(pid)
            if (plan.pilot and not include_pilots) or not 0 <= plan.row < n_rows:
                continue
            (done if plan.complete(self) else busy)[plan.row] += 1
        return done, busy

    def next_index(self) -> int:
        """The participant index a new participant gets."""
        return max((e.participant_index for e in self.logs), default=-1) + 1


STUDY_DEFINITION_KEY = "study_definition"


def study_of_folder(folder: str | Path) -> StudyConfig:
    """The study whose logs ``folder`` holds (``study status DIR``): the study definition
    its newest log carries (:data:`STUDY_DEFINITION_KEY`), or, for logs older than that key,
    the built-in study of the logs' study id. :class:`ConfigError` in one line otherwise."""
    from hitl_app.study.config import validate_study

    folder = Path(folder)
    if not folder.is_dir():
        raise ConfigError(f"{folder}: no such folder")
    ids: list[str] = []
    for path in sorted(folder.glob("*.mcap"), key=lambda p: p.stat().st_mtime, reverse=True):
        try:
            meta = read_session(path, metadata_only=True).metadata
        except (LogFormatError, OSError):
            continue
        if "condition_order" not in meta:
            continue
        if text := meta.get(STUDY_DEFINITION_KEY):
            try:
                return validate_study(json.loads(text), source=f"{path.name}'s study definition")
            except ValueError:
                pass
        ids.append(meta.get("study", ""))
    if not ids:
        raise ConfigError(f"{folder}: no session log of a study trial in the folder")
    if ids[0] in study_names():
        return load_study(ids[0])
    raise ConfigError(
        f"{folder}: its logs are of study {ids[0]!r}, which is no built-in study and the logs"
        " are older than the study definition in their metadata: give the study file instead"
        f" (hitl-app study status FILE --sessions {folder.parent})"
    )


def study_folder(study: StudyConfig, sessions_root: str | Path = "sessions") -> Path:
    """``sessions_root/<study id>``: where the study's logs go."""
    return Path(sessions_root) / study.id


def _int(meta: dict[str, str], key: str) -> int | None:
    try:
        return int(meta[key])
    except (KeyError, ValueError):
        return None


def entry_of(scan: SessionData) -> LogEntry:
    """The protocol's view of one scanned log."""
    m = scan.metadata
    order = [c for c in m.get("condition_order", "").split(",") if c]
    return LogEntry(
        scan.path,
        m.get("participant", ""),
        _int(m, "participant_index") or 0,
        _int(m, "order_row"),
        order,
        _int(m, "trial_number"),
        m.get("pilot") == "true",
        scan.completed,
        scan.crashed,
        describe_damage(scan.damage, scan.missing_ticks),
        m.get("headless") == "true",
    )


def scan_study(
    study: StudyConfig, folder: str | Path, *, warn: bool = False, check: bool = False
) -> StudyState:
    """Read the metadata of every ``*.mcap`` in ``folder`` (chunks skipped: fast).

    Logs of another study, recovered copies and files that are no session log go to
    ``foreign`` (with a one-line reason; printed on stderr when ``warn``). With ``check``
    every chunk is read and CRC-checked too, so that damaged logs are named
    (:attr:`LogEntry.damage`).

    A damaged trial (its log readable, some chunks lost) counts as its end record says: a
    completed one is done and not run again; ``study summary`` keeps it too, flagged, with
    its measures over the ticks read.
    """
    folder = Path(folder)
    state = StudyState(study, folder)
    if not folder.is_dir():
        return state
    for path in sorted(folder.glob("*.mcap")):
        try:
            scan = (
                read_session(path, topics=[TICK_TOPIC])
                if check
                else read_session(path, metadata_only=True)
            )
        except (LogFormatError, OSError) as err:
            state.foreign.append((path, str(err)))
            continue
        if scan.metadata.get("study") != study.id:
            state.foreign.append(
                (path, f"{shown(path)}: a log of study {scan.metadata.get('study')!r}")
            )
            continue
        if scan.end is not None and scan.end.get("recovered") == "true":
            state.foreign.append((path, f"{shown(path)}: a recovered copy (its original counts)"))
            continue
        entry = entry_of(scan)
        if entry.row is None or entry.number is None:
            state.foreign.append((path, f"{shown(path)}: no study protocol metadata"))
            continue
        state.logs.append(entry)
    state.answers, foreign = scan_answers(folder, study.id)
    state.foreign += foreign
    if warn:
        for _, reason in state.foreign:
            print(f"warning: skipped {reason}", file=sys.stderr)
    return state


def choose_row(state: StudyState) -> int:
    """The Latin-square row for the next participant (fewest completed, then fewest busy)."""
    done, busy = state.row_counts()
    return min(range(len(done)), key=lambda r: (done[r], busy[r], r))


def order_of(study: StudyConfig, row: int) -> list[str]:
    """Condition names in the order of row ``row``."""
    rows = latin_square(len(study.conditions), study.counterbalance)
    return [study.conditions[i].name for i in rows[row % len(rows)]]


def assign_participant(
    study: StudyConfig,
    folder: str | Path,
    participant: str | None = None,
    *,
    pilot: bool = False,
    state: StudyState | None = None,
) -> ParticipantPlan:
    """The plan of ``participant``: resumed if the folder has their logs, else a new one.

    Parameters
    ----------
    study, folder
        The study and its folder (:func:`study_folder`).
    participant
        The participant id; None: a new one, ``P001``, ``P002``, ... by participant index.
    pilot
        Mark a new participant's logs as pilot (a resumed participant keeps the flag logged).
    state
        A scan of the folder (:func:`scan_study`); scanned if None.
    """
    state = state if state is not None else scan_study(study, folder)
    if participant is not None:
        sanitize_id(participant, name="participant")
        if participant in state.participants():
            return state.plan_of(participant)
    index = state.next_index()
    pid, k = participant, index + 1
    while pid is None or (participant is None and pid in state.participants()):
        pid, k = f"P{k:03d}", k + 1
    row = choose_row(state)
    order = order_of(study, row)
    return ParticipantPlan(study, pid, index, row, order, pilot, build_steps(study, order))
