"""Where a session's log goes: its file name from the session's ids, never one that exists.

``STUDY_PARTICIPANT_SESSION_CONDITION[-N].mcap``: ids made safe for a file name
(:func:`sanitize_id`), a suffix ``-2``, ``-3``, ... when the name is taken (:func:`free_path`).
"""

from __future__ import annotations

import hashlib
import re
from dataclasses import dataclass
from pathlib import Path

from hitl_app.errors import SessionLogError

_UNSAFE = re.compile(r"[^A-Za-z0-9_-]+")
_MAX_ID = 64


def sanitize_id(value: object, *, name: str) -> str:
    """``value`` as a file-name part: runs of characters outside ``[A-Za-z0-9_-]`` become ``-``.

    An id that had to change gets ``-`` and 6 hex digits of a hash of the id as typed, so that
    ids differing only in punctuation (``P 01``, ``P.01``, ``P-01``) keep distinct names;
    an id that is already safe stays as it is. Raises :class:`SessionLogError` naming
    ``name`` when nothing usable is left.
    """
    raw = str(value)
    text = _UNSAFE.sub("-", raw).strip("-")
    if not text:
        raise SessionLogError(f"{name} {value!r} has no character usable in a file name")
    if text == raw and len(text) <= _MAX_ID:
        return text
    digest = hashlib.sha256(raw.encode("utf-8", "surrogatepass")).hexdigest()[:6]
    return f"{text[: _MAX_ID - 7]}-{digest}"


@dataclass(frozen=True)
class SessionIds:
    """The ids that name one session's log: its file name and its ``hitl_app.session``
    metadata. ``condition`` None: the session's controller mode (:meth:`with_condition`)."""

    study: str = "adhoc"
    participant: str = "P00"
    session: str | int = 1
    condition: str | None = None

    def with_condition(self, default: str) -> SessionIds:
        """These ids, with ``default`` as the condition if none is set."""
        if self.condition:
            return self
        return SessionIds(self.study, self.participant, self.session, default)


ADHOC_IDS = SessionIds()  # a session that names nothing: adhoc_P00_1_<its mode>


def session_log_path(sessions_dir: str | Path, ids: SessionIds) -> Path:
    """The first free log path ``STUDY_PARTICIPANT_SESSION_CONDITION[-N].mcap``.

    Ids are sanitised with :func:`sanitize_id`. A name that exists gets the suffix ``-2``,
    ``-3``, ... The file is not created: open it with exclusive creation (mode ``"xb"``), as
    :meth:`SessionLogWriter.create` does, so that a race cannot overwrite either.
    """
    stem = "_".join(
        sanitize_id(v, name=n)
        for n, v in (
            ("study", ids.study),
            ("participant", ids.participant),
            ("session", ids.session),
            ("condition", ids.condition or ""),
        )
    )
    return free_path(Path(sessions_dir), stem, ".mcap")


def free_path(directory: Path, stem: str, suffix: str) -> Path:
    """``directory/stem+suffix``, or with ``-2``, ``-3``, ... appended to ``stem`` if taken."""
    candidate = directory / f"{stem}{suffix}"
    n = 2
    while candidate.exists():
        candidate = directory / f"{stem}-{n}{suffix}"
        n += 1
    return candidate
