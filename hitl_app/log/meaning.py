"""What a session log is: how it ended, what its rows are, which ticks it lost.

:func:`end_kind` reads the end record into the closed vocabulary of :data:`END_KINDS`;
:func:`row_meaning` gives every exported row its ``kind`` (practice or trial), ``attempt`` and
``ended``; :func:`missing_ranges` and :func:`describe_damage` say what a damaged log lost.
"""

from __future__ import annotations

import re
from collections.abc import Iterable, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from hitl_app.log.records import Damage

END_KINDS = ("completed", "aborted", "stopped", "error", "not started", "crashed", "recovered")


def end_kind(end: dict[str, str] | None) -> str:
    """How a session ended, from its ``hitl_app.session_end`` record (:data:`END_KINDS`).

    ``crashed``: no end record (the process died: kill, power loss); ``recovered``: a copy
    written by :func:`recover_session`; ``completed``: it ran its whole duration;
    ``aborted``: by the experimenter; ``stopped``: cut short otherwise (Ctrl-C or SIGTERM,
    the server stopping, the interpreter exiting); ``error``: an exception ended it;
    ``not started``: the log was opened but no tick ran.
    """
    if end is None:
        return "crashed"
    if end.get("recovered") == "true":
        return "recovered"
    reason = end.get("reason", "")
    for prefix, kind in (
        ("completed", "completed"),
        ("aborted", "aborted"),
        ("error", "error"),
        ("exception", "error"),
        ("not started", "not started"),
        ("recovered", "recovered"),
    ):
        if reason.startswith(prefix):
            return kind
    return "stopped"


KINDS = ("practice", "trial")
ENDINGS = ("completed", "aborted", "crashed")
_REDO_SUFFIX = re.compile(r"-(\d+)$")


@dataclass(frozen=True)
class RowMeaning:
    """What every row of a session's tables is: ``kind`` (practice or trial), ``attempt``
    (1, 2, ... for a redo), ``ended`` (completed, aborted, crashed) and, for a log older than
    these metadata keys, ``notes`` saying what was inferred and from what."""

    kind: str
    attempt: int
    ended: str
    notes: tuple[str, ...] = ()


def ended_of(end: Mapping[str, str] | None) -> str:
    """``completed``, ``aborted`` or ``crashed`` from a log's end record
    (:func:`~hitl_app.log.meaning.end_kind`): no end record, an error or a recovered copy
    of a crashed log is ``crashed``; a session cut short by the experimenter, a Ctrl-C or the
    server stopping is ``aborted`` (it ran, but not to its end)."""
    kind = end_kind(dict(end) if end is not None else None)
    if kind == "completed":
        return "completed"
    if kind in ("crashed", "error"):
        return "crashed"
    if kind == "recovered":
        reason = (end or {}).get("reason", "")
        return "crashed" if "crash" in reason or "(" not in reason else "aborted"
    return "aborted"  # aborted, stopped, not started


def row_meaning(path: Path, meta: Mapping[str, str], end: Mapping[str, str] | None) -> RowMeaning:
    """The ``kind``, ``attempt`` and ``ended`` of a session log (see :class:`RowMeaning`).

    The study runner and ``serve`` write ``kind`` and ``attempt`` into the log's metadata. An
    older log has neither: ``kind`` is then read from its ``practice`` flag or ``block``
    (else ``trial``), and ``attempt`` from the file name, which the app gives a redo's log
    (``..._02_fixed-2.mcap`` is attempt 2; no suffix, attempt 1); ``notes`` says so."""
    notes = []
    kind = str(meta.get("kind", ""))
    if kind not in KINDS:
        if meta.get("practice") == "true" or meta.get("block") == "practice":
            kind, why = "practice", "its practice flag"
        else:
            kind = "trial"
            why = "its practice flag" if "practice" in meta or "block" in meta else "no metadata"
        notes.append(f"kind {kind} inferred from {why}")
    try:
        attempt = int(meta["attempt"])
    except (KeyError, ValueError):
        stem = path.name[: -len(".mcap")] if path.name.endswith(".mcap") else path.stem
        m = _REDO_SUFFIX.search(stem)
        attempt = int(m.group(1)) if m else 1
        notes.append(f"attempt {attempt} inferred from the file name")
    ended = ended_of(end)
    if notes:
        notes = [f"{path.name}: a log without kind/attempt metadata (older): " + "; ".join(notes)]
    return RowMeaning(kind, attempt, ended, tuple(notes))


def end_reason(end: dict[str, str] | None) -> str:
    """The end record's reason as written (``"stopped by SIGINT"``, ``"recovered
    (crashed)"``, ...), ``"crashed"`` when there is none."""
    return "crashed" if end is None else end.get("reason", "") or end_kind(end)


def missing_ranges(ticks: Iterable[Any], end: dict[str, str] | None) -> list[tuple[int, int]]:
    """Ranges ``(first, last)`` (inclusive) of the tick numbers absent from ``ticks``:
    between 0 and the last tick read, and up to the end record's ``ticks`` count when the
    log has one (without it, the ticks after the last one read are a crash's, not missing)."""
    have = sorted({int(k) for k in ticks if isinstance(k, int) and not isinstance(k, bool)})
    last = have[-1] if have else -1
    if end is not None:
        try:
            last = max(last, int(end.get("ticks", "")) - 1)
        except ValueError:
            pass
    out, expect = [], 0
    for k in [*have, last + 1]:
        if k > expect:
            out.append((expect, k - 1))
        expect = max(expect, k + 1)
    return out


def describe_damage(damage: list[Damage], missing: list[tuple[int, int]]) -> str:
    """One line about the damage and the ticks it cost; "" when there is none."""
    if not damage:
        return ""
    kinds = sorted({d.reason for d in damage})
    n = sum(b - a + 1 for a, b in missing)
    ticks = f"; {n} ticks missing: {format_ranges(missing)}" if missing else "; no tick missing"
    return f"{len(damage)} damaged part(s) skipped ({'; '.join(kinds)}){ticks}"


def format_ranges(ranges: list[tuple[int, int]], *, at_most: int = 6) -> str:
    """``"201-213, 800"``: tick ranges for people (the first ``at_most``)."""
    text = ", ".join(f"{a}" if a == b else f"{a}-{b}" for a, b in ranges[:at_most])
    return text + (f" and {len(ranges) - at_most} more" if len(ranges) > at_most else "")
