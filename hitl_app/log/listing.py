"""One line about each session log, for lists (the console's recorded sessions)."""

from __future__ import annotations

from pathlib import Path
from typing import Any

from hitl_app.errors import LogFormatError
from hitl_app.log.layout import TICK_TOPIC
from hitl_app.log.meaning import end_kind, end_reason
from hitl_app.log.reader import read_session

__all__ = ["describe_log"]


def describe_log(path: str | Path) -> dict[str, Any]:
    """One line's worth about a session log: ``participant``, ``condition``, ``study``,
    ``duration_s`` (ticks times ``dt``), ``ended`` (:func:`~hitl_app.log.meaning.end_kind`)
    and ``end_reason``; ``error`` (one line) instead for a file that is no readable session
    log. Reads the metadata, the end record and the config; the ticks only of a crashed log
    (it has no end record)."""
    path = Path(path)
    try:
        log = read_session(path, metadata_only=True)
        if log.end is None:
            log = read_session(path, topics=(TICK_TOPIC,))
    except (LogFormatError, OSError) as err:
        return {"path": str(path), "error": str(err)}
    rate = log.config.get("rate_hz", 25.0)
    dt = 1.0 / float(rate) if isinstance(rate, int | float) and rate > 0 else 0.04
    ticks: int | None = None
    if log.end is not None:
        try:
            ticks = int(log.end.get("ticks", ""))
        except ValueError:
            ticks = None
    else:
        ticks = log.ticks
    m = log.metadata
    return {
        "path": str(path),
        "study": m.get("study", ""),
        "participant": m.get("participant", ""),
        "session": m.get("session", ""),
        "condition": m.get("condition", ""),
        "ticks": ticks,
        "duration_s": None if ticks is None else ticks * dt,
        "ended": end_kind(log.end),
        "end_reason": end_reason(log.end),
    }
