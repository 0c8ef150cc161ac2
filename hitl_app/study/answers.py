"""Questionnaire answers as data: one JSON-lines file per questionnaire step, append only.

A questionnaire step's answers go to ``<study folder>/<study>_<participant>_<NN>_<after>-
<name>[-k].answers.jsonl`` (``NN`` the number of the trial it follows, ``after`` its place:
``trial``, ``condition`` or ``end``; a step answered again after an abort or a crash gets the
next free ``-k``). The file is created exclusively (an existing file is never overwritten)
and every line is flushed and ``fsync``-ed as it is written, so an answer given is on disk
before the next question shows. Its lines, each a JSON object with a ``record`` key:

``start``   the ids (study, participant and its index, pilot, condition and its order
            position, block, trial number and index, the step's index), the questionnaire's
            name, source and whole definition, ``t_start_s`` (Unix time, s) and ``started``
            (ISO 8601, UTC);
``answer``  ``item``, ``type``, ``value`` (null: left out, for an item that is not required),
            ``t_shown_s`` and ``t_answered_s`` (Unix time, s), ``n`` (1-based);
``end``     ``reason`` (``completed`` or why not), ``t_end_s``, ``ended``, and for a completed
            one ``answers`` (item id -> value), ``score`` and ``metric`` (the score's column).

A step is done when a file of it has an ``end`` record with ``reason="completed"``
(:func:`scan_answers`); ``study summary`` reads the scores from the same records.
"""

from __future__ import annotations

import json
import os
import time
from dataclasses import dataclass, field
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

from hitl_app.errors import ConfigError, LogFormatError
from hitl_app.files import MAX_ANSWERS_BYTES, read_text, shown
from hitl_app.log.paths import sanitize_id
from hitl_app.study.questionnaire import Questionnaire, check_answer, score_answers

__all__ = ["ANSWERS_SUFFIX", "AnswerEntry", "AnswerLog", "FormRun", "answers_path", "scan_answers"]

ANSWERS_SUFFIX = ".answers.jsonl"
FORMAT = 1


def _iso(t: float) -> str:
    return datetime.fromtimestamp(t, UTC).isoformat(timespec="milliseconds")


def answers_path(folder: Path, study: str, participant: str, stem: str) -> Path:
    """The first free ``<study>_<participant>_<stem>[-k].answers.jsonl`` in ``folder`` (ids
    made safe for a file name as the session logs' are: :func:`sanitize_id`)."""
    base = (
        f"{sanitize_id(study, name='study')}_{sanitize_id(participant, name='participant')}"
        f"_{sanitize_id(stem, name='questionnaire step')}"
    )
    path, k = folder / f"{base}{ANSWERS_SUFFIX}", 1
    while path.exists():
        k += 1
        path = folder / f"{base}-{k}{ANSWERS_SUFFIX}"
    return path


class AnswerLog:
    """An open answers file: :meth:`answer` per item, :meth:`end` once (see the module)."""

    def __init__(self, path: Path, fh) -> None:
        self.path, self._fh = path, fh
        self.ended = False

    @classmethod
    def create(
        cls, folder: str | Path, *, stem: str, ids: dict[str, Any], questionnaire: Questionnaire
    ) -> AnswerLog:
        """Create the file (never over an existing one) and write its ``start`` record."""
        folder = Path(folder)
        folder.mkdir(parents=True, exist_ok=True)
        path = answers_path(folder, str(ids["study"]), str(ids["participant"]), stem)
        fh = open(path, "x", encoding="utf-8")  # noqa: SIM115 - kept open for the step
        log = cls(path, fh)
        t = time.time()
        log._write(
            {
                "record": "start",
                "format": FORMAT,
                **ids,
                "questionnaire": questionnaire.name,
                "source": questionnaire.source,
                "t_start_s": t,
                "started": _iso(t),
                "definition": questionnaire.model_dump(mode="json"),
            }
        )
        return log

    def _write(self, rec: dict[str, Any]) -> None:
        self._fh.write(json.dumps(rec, ensure_ascii=False, allow_nan=False) + "\n")
        self._fh.flush()
        os.fsync(self._fh.fileno())

    def answer(self, n: int, item, value: Any, t_shown_s: float, t_answered_s: float) -> None:
        self._write(
            {
                "record": "answer",
                "n": n,
                "item": item.id,
                "type": item.type,
                "value": value,
                "t_shown_s": t_shown_s,
                "t_answered_s": t_answered_s,
            }
        )

    def end(self, reason: str, **extra: Any) -> None:
        """The ``end`` record, and the file closed (a second call does nothing)."""
        if self.ended:
            return
        self.ended = True
        t = time.time()
        try:
            self._write(
                {"record": "end", "reason": reason, "t_end_s": t, "ended": _iso(t), **extra}
            )
        finally:
            self._fh.close()


@dataclass
class FormRun:
    """One questionnaire being answered, item by item (no I/O but its :class:`AnswerLog`).

    :meth:`give` checks an answer to the current item, logs it and moves on; after the last
    item the log ends ``completed`` with the answers and the score. A refused answer (wrong
    type, out of range, a required item left empty) is not logged and the item stays.
    """

    questionnaire: Questionnaire
    log: AnswerLog
    step_index: int
    index: int = 0
    answers: dict[str, Any] = field(default_factory=dict)
    t_shown_s: float = field(default_factory=time.time)
    error: str = ""

    @property
    def done(self) -> bool:
        return self.index >= len(self.questionnaire.items)

    @property
    def item(self):
        return None if self.done else self.questionnaire.items[self.index]

    def give(self, item_id: str, value: Any) -> bool:
        """The participant's answer to ``item_id``; True if taken (False: ``error`` says why)."""
        item = self.item
        if item is None:
            self.error = "the questionnaire is complete"
            return False
        if item_id != item.id:
            self.error = f"an answer to {item_id!r}, but the item shown is {item.id!r}"
            return False
        stored, why = check_answer(item, value)
        if why is not None:
            self.error = why
            return False
        self.error = ""
        now = time.time()
        self.log.answer(self.index + 1, item, stored, self.t_shown_s, now)
        self.answers[item.id] = stored
        self.index += 1
        self.t_shown_s = now
        if self.done:
            q = self.questionnaire
            self.log.end(
                "completed",
                answers=self.answers,
                score=score_answers(q, self.answers),
                metric=q.metric,
            )
        return True

    def abort(self, reason: str) -> None:
        self.log.end(reason)


# --------------------------------------------------------------------------- reading
@dataclass
class AnswerEntry:
    """One answers file of a study folder."""

    path: Path
    start: dict[str, Any]
    end: dict[str, Any] | None
    answers: list[dict[str, Any]]

    @property
    def participant(self) -> str:
        return str(self.start.get("participant", ""))

    @property
    def step_index(self) -> int | None:
        v = self.start.get("step_index")
        return v if isinstance(v, int) else None

    @property
    def completed(self) -> bool:
        return self.end is not None and self.end.get("reason") == "completed"

    @property
    def score(self) -> float | None:
        return None if self.end is None else self.end.get("score")


def read_answers(path: Path) -> AnswerEntry:
    """One answers file; :class:`ConfigError` if it has no readable ``start`` record. A torn
    last line (a crash mid-write) is skipped: the file then has no end and is not done."""
    start, end, answers = None, None, []
    path = Path(path)
    # a regular file of a bounded size only: a FIFO would block open for ever, a link to
    # /dev/zero fill the memory (hitl_app.files)
    text = read_text(path, limit=MAX_ANSWERS_BYTES, what="an answers file", root=path.parent)
    for line in text.splitlines():
        try:
            rec = json.loads(line)
        except (json.JSONDecodeError, RecursionError):  # torn, or nested beyond reason
            continue
        if not isinstance(rec, dict):
            continue
        kind = rec.get("record")
        if kind == "start" and start is None:
            start = rec
        elif kind == "answer":
            answers.append(rec)
        elif kind == "end":
            end = rec
    if start is None:
        raise ConfigError(f"{shown(path)}: no start record: not an answers file")
    return AnswerEntry(path, start, end, answers)


def scan_answers(folder: str | Path, study: str) -> tuple[list[AnswerEntry], list[tuple]]:
    """The answers files of ``study`` in ``folder``, and the others with a reason."""
    out, foreign = [], []
    folder = Path(folder)
    if not folder.is_dir():
        return out, foreign
    for path in sorted(folder.glob(f"*{ANSWERS_SUFFIX}")):
        try:
            e = read_answers(path)
        except (ConfigError, LogFormatError, OSError, UnicodeDecodeError) as err:
            foreign.append((path, str(err)))
            continue
        if e.start.get("study") != study:
            foreign.append((path, f"{shown(path)}: answers of study {e.start.get('study')!r}"))
            continue
        out.append(e)
    return out, foreign
