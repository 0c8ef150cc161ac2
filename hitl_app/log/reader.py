"""Reading a session log, finished or crashed: one :class:`SessionData` for every use.

:func:`read_session` is the one reader. It reads the records (:func:`hitl_app.log.records.read_raw`:
the summary's indexes of a finished file, a walk of a crashed one, damaged parts skipped
and named), folds the ``hitl_app.session``, ``hitl_app.session_start`` and ``hitl_app.display``
records into :attr:`SessionData.metadata`, parses the config attachment and the schemas, and
keeps each channel's messages as their JSON bytes. A topic's messages are JSON-decoded when
first asked for (:attr:`SessionData.messages`, one parser call per topic), so that a reader
pays only for what it uses; :meth:`SessionData.to_pandas` parses them in Arrow instead
(:mod:`hitl_app.log.tables`). Two ways to read less, as mcap's ``iter_messages(topics=)``:
``topics`` keeps only those channels' messages, ``metadata_only`` reads no message and no
chunk (a study folder's scan). A file that is not a usable hitl_app log raises
:class:`hitl_app.errors.LogFormatError` with a one-line message, never another exception;
the layout is :mod:`hitl_app.log.layout`.
"""

from __future__ import annotations

import json
import math
from collections.abc import Iterable, Iterator, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from hitl_app.errors import LogFormatError
from hitl_app.files import shown
from hitl_app.log.layout import (
    CONFIG_ATTACHMENT,
    DISPLAY_METADATA,
    END_METADATA,
    SESSION_METADATA,
    START_METADATA,
    TICK_TOPIC,
)
from hitl_app.log.meaning import RowMeaning, describe_damage, missing_ranges, row_meaning
from hitl_app.log.records import Damage, Message, read_raw

__all__ = ["SessionData", "read_session", "with_display", "with_start"]


class _Decoded(Mapping[str, list[dict[str, Any]]]):
    """Topic -> decoded messages: each topic's payloads decoded at its first access, once."""

    def __init__(self, data: SessionData) -> None:
        self._data = data
        self._cache: dict[str, list[dict[str, Any]]] = {}

    def __getitem__(self, topic: str) -> list[dict[str, Any]]:
        if topic not in self._cache:
            if topic not in self._data.payloads and topic in self._asked():
                return []  # asked for, but the log has no such channel
            msgs = self._data.payloads[topic]  # KeyError: not a channel of the log
            origin = int(self._data.metadata.get("log_time_origin_ns", "0") or 0)
            path = self._data.path
            self._cache[topic] = _decode_topic(path, topic, msgs, origin) if msgs else []
        return self._cache[topic]

    def _asked(self) -> list[str]:
        asked = self._data.read_topics or ()
        return sorted(t for t in asked if t not in self._data.payloads)

    def __iter__(self) -> Iterator[str]:
        yield from self._data.payloads
        yield from self._asked()

    def __len__(self) -> int:
        return len(self._data.payloads) + len(self._asked())

    def __repr__(self) -> str:
        return f"<messages of {', '.join(self._data.payloads) or 'no topic'}>"


@dataclass
class SessionData:
    """One session log, read (:func:`read_session`).

    Attributes
    ----------
    path
        The file read.
    metadata
        The ``hitl_app.session`` record (strings: study, participant, seed, layout, ...). For
        a live session that reached its first tick, ``start_time`` and ``log_time_origin_ns``
        are the first tick's (from ``hitl_app.session_start``, with ``waited_s``, the
        countdown) and the open's are kept as ``open_time`` and ``open_time_ns``. The
        ``hitl_app.display`` record, if any, as ``display.<key>``.
    config
        The session config from the ``config.json`` attachment (empty if it was lost).
    payloads
        Topic -> the topic's MCAP messages in log-time order (``log_time`` in ns, ``data`` the
        JSON bytes), one entry per channel of the file; the topics not read have empty lists
        (:attr:`read_topics`). :attr:`messages` also lists a topic asked for that the file
        has no channel of (with no message).
    schemas
        Topic -> the channel's jsonschema.
    end
        The ``hitl_app.session_end`` record (reason, ticks, ...), None if the session crashed.
    truncated
        The file never reached ``finish()``: it was read by a walk of its records.
    damage
        The parts of the file that could not be read and were skipped (a chunk whose CRC
        fails, an unreadable record); empty for an intact file. :attr:`missing_ticks` says
        which ticks they cost. Not seen by a ``metadata_only`` read.
    read_topics
        The topics whose messages were read: None for all of them; an empty set for a
        ``metadata_only`` read.
    """

    path: Path
    metadata: dict[str, str]
    config: dict[str, Any]
    payloads: dict[str, list[Message]]
    schemas: dict[str, dict[str, Any]] = field(default_factory=dict)
    end: dict[str, str] | None = None
    truncated: bool = False
    damage: list[Damage] = field(default_factory=list)
    read_topics: frozenset[str] | None = None
    _messages: _Decoded | None = field(default=None, init=False, repr=False, compare=False)
    _tables: dict[str, Any] = field(default_factory=dict, init=False, repr=False, compare=False)

    @property
    def messages(self) -> Mapping[str, list[dict[str, Any]]]:
        """Topic -> messages in log-time order; each a dict of the JSON payload with ``t`` (s).
        Fields dropped as non-finite are absent and named in the message's ``nonfinite``.
        Decoded at a topic's first access (:class:`LogFormatError` for a payload that is not
        a JSON object)."""
        if self._messages is None:
            self._messages = _Decoded(self)
        return self._messages

    def decode(self) -> SessionData:
        """Decode every topic read now (a payload that is not JSON raises here, not later);
        returns this :class:`SessionData`."""
        for topic in self.messages:
            self.messages[topic]
        return self

    @property
    def topics(self) -> list[str]:
        """The log's channels, in the file's order."""
        return list(self.payloads)

    @property
    def damaged(self) -> bool:
        """Some of the file could not be read (:attr:`damage`)."""
        return bool(self.damage)

    def _read(self, topic: str) -> bool:
        return self.read_topics is None or topic in self.read_topics

    @property
    def missing_ticks(self) -> list[tuple[int, int]]:
        """Ranges ``(first, last)`` of ticks missing from ``/plant/state``; see
        :func:`~hitl_app.log.meaning.missing_ranges` (empty when that topic was not read)."""
        if not self._read(TICK_TOPIC):
            return []
        ticks = [m.get("tick") for m in self.messages.get(TICK_TOPIC, [])]
        return missing_ranges(ticks, self.end)

    def describe_damage(self) -> str:
        """One line: what was skipped and which ticks it cost ("" for an intact file)."""
        return describe_damage(self.damage, self.missing_ticks)

    @property
    def crashed(self) -> bool:
        """True when the log has no end record (the session did not close its log)."""
        return self.end is None

    @property
    def completed(self) -> bool:
        """The session ran to its end (an end record with ``reason="completed"``)."""
        return self.end is not None and self.end.get("reason") == "completed"

    @property
    def recovered(self) -> bool:
        """True for a copy written by :func:`~hitl_app.log.recover.recover_session`."""
        return self.end is not None and self.end.get("recovered") == "true"

    @property
    def ticks(self) -> int:
        """Number of ``/plant/state`` messages read (one per loop tick)."""
        return len(self.payloads.get(TICK_TOPIC, []))

    @property
    def meaning(self) -> RowMeaning:
        """What the session is: kind, attempt, ended (:func:`~hitl_app.log.meaning.row_meaning`)."""
        return row_meaning(self.path, self.metadata, self.end)

    def arrays(self, topic: str) -> dict[str, np.ndarray]:
        """The messages of ``topic`` as arrays keyed by field, one row per message.

        Numbers give float arrays of shape ``(n,)``, lists of numbers ``(n, m)`` (nested
        lists one more axis), with NaN where a message lacks the field (absent, or dropped as
        non-finite). Integer fields present in every message stay integer; booleans present
        in every message stay boolean. Strings and anything mixed give object arrays with None
        where absent. Nested objects are flattened with dotted keys (``"timestamp.sec"``).
        A field named in ``nonfinite`` has a column even if no message holds a value.
        ``nonfinite`` itself is left out.
        """
        if topic not in self.messages:
            known = ", ".join(sorted(self.payloads)) or "none"
            raise KeyError(f"no topic {topic!r} in {self.path.name}; topics: {known}")
        rows = [_flatten(m) for m in self.messages[topic]]
        keys: dict[str, None] = {"t": None}
        for row in rows:
            keys.update(dict.fromkeys(row))
            keys.update(dict.fromkeys(row.get("nonfinite", ())))
        keys.pop("nonfinite", None)
        return {key: _column([row.get(key) for row in rows]) for key in keys}

    def table(self, topic: str):
        """The channel's tidy table as Arrow, units in the field metadata
        (:func:`hitl_app.log.tables.topic_table`; pyarrow is imported only here)."""
        if topic not in self._tables:
            from hitl_app.log.tables import topic_table

            self._tables[topic] = topic_table(self, topic)
        return self._tables[topic]

    def units(self, topic: str) -> dict[str, str]:
        """Column -> unit of the channel's table."""
        from hitl_app.log.tables import columns_of

        return {c.name: c.unit for c in columns_of(self.table(topic))}

    def to_pandas(self, topic: str):
        """The channel's tidy table as a pandas DataFrame (one row per message; units in
        ``df.attrs["units"]``).

        >>> import hitl_app  # doctest: +SKIP
        >>> s = hitl_app.read_session("sessions/adhoc_P01_1_adaptive.mcap")  # doctest: +SKIP
        >>> s.to_pandas("/control")[["t", "u_h", "u_a"]].describe()  # doctest: +SKIP
        """
        df = self.table(topic).to_pandas()
        df.attrs["units"] = self.units(topic)
        df.attrs["topic"] = topic
        df.attrs["notes"] = list(self.meaning.notes)  # an older log: what was inferred
        return df


def _flatten(message: dict[str, Any], prefix: str = "") -> dict[str, Any]:
    out: dict[str, Any] = {}
    for key, value in message.items():
        if isinstance(value, dict):
            out.update(_flatten(value, f"{prefix}{key}."))
        else:
            out[f"{prefix}{key}"] = value
    return out


def _column(values: list[Any]) -> np.ndarray:
    present = [v for v in values if v is not None]
    if not present:
        return np.full(len(values), np.nan)
    if all(isinstance(v, bool) for v in present):
        if len(present) == len(values):
            return np.array(values, dtype=bool)
        return np.array(values, dtype=object)
    if all(isinstance(v, int | float) and not isinstance(v, bool) for v in present):
        if len(present) == len(values) and all(isinstance(v, int) for v in present):
            return np.array(values, dtype=np.int64)
        return np.array([math.nan if v is None else v for v in values], dtype=float)
    if all(isinstance(v, list) for v in present):
        try:
            arrays = [np.asarray(v, dtype=float) for v in present]
        except (TypeError, ValueError):
            arrays = []
        if arrays and all(a.shape == arrays[0].shape for a in arrays):
            out = np.full((len(values), *arrays[0].shape), np.nan)
            it = iter(arrays)
            for i, v in enumerate(values):
                if v is not None:
                    out[i] = next(it)
            return out
    column = np.empty(len(values), dtype=object)
    column[:] = values
    return column


# --------------------------------------------------------------------------- raw records
# --------------------------------------------------------------------------- public
def _decode_topic(path: Path, topic: str, msgs: list[Message], origin: int) -> list[dict]:
    """A topic's JSON payloads decoded as one JSON array (one parser call instead of one per
    message: 3x faster); a payload that breaks it is found and named message by message."""
    try:
        payloads = json.loads(b"[" + b",".join(m.data for m in msgs) + b"]")
        if len(payloads) != len(msgs) or not all(isinstance(p, dict) for p in payloads):
            raise ValueError("not one object per message")
    except ValueError:
        payloads = []
        for m in msgs:
            try:
                payload = json.loads(m.data)
            except ValueError:
                raise LogFormatError(
                    f"{shown(path)}: message on {topic} at log time {m.log_time} ns is not"
                    " valid JSON"
                ) from None
            if not isinstance(payload, dict):
                raise LogFormatError(
                    f"{shown(path)}: message on {topic} is not a JSON object"
                ) from None
            payloads.append(payload)
    for m, payload in zip(msgs, payloads, strict=True):
        if "t" not in payload:
            payload["t"] = (m.log_time - origin) / 1e9
    return payloads


def with_start(metadata: dict[str, str], start: dict[str, str]) -> dict[str, str]:
    """The ``hitl_app.session`` record with the ``hitl_app.session_start`` one folded in: the
    first tick's ``start_time`` and ``log_time_origin_ns`` (and ``waited_s``), the open's as
    ``open_time`` and ``open_time_ns``."""
    out = dict(metadata)
    out["open_time"] = metadata.get("start_time", "")
    out["open_time_ns"] = metadata.get("log_time_origin_ns", "")
    out.update(start)
    return out


def with_display(metadata: dict[str, str], display: dict[str, str] | None) -> dict[str, str]:
    """The metadata with the ``hitl_app.display`` record folded in as ``display.<key>``
    (``display.input_to_drawn_ms_p95``, ``display.renderer``, ...); unchanged without one."""
    if not display:
        return metadata
    return {**metadata, **{f"display.{k}": v for k, v in display.items()}}


def read_session(
    path: str | Path, *, topics: Iterable[str] | None = None, metadata_only: bool = False
) -> SessionData:
    """Read a session log, finished or crashed (the module docstring).

    Parameters
    ----------
    path
        An MCAP file written by :class:`hitl_app.log.writer.SessionLogWriter`.
    topics
        Read only these topics' messages (the log's other channels are listed, empty); all
        by default.
    metadata_only
        Read no message at all: the metadata, the end record, the config and the schemas
        (the fast scan of a study folder).

    Returns
    -------
    SessionData
        Metadata, config, messages per topic (decoded at first access), end record if any;
        ``crashed`` is True when there is no end record.

    Raises
    ------
    LogFormatError
        The file is empty or not MCAP, has no ``hitl_app.session`` metadata, has a newer or
        unknown layout, a config or a schema that is not JSON, or a message on a channel it
        does not define (a message that is not valid JSON: when its topic is decoded).
    """
    path = Path(path)
    wanted = frozenset() if metadata_only else None if topics is None else frozenset(topics)
    raw = read_raw(path, None if wanted is None else set(wanted), metadata_only=metadata_only)
    metadata = dict(next(m for m in raw.metadata if m.name == SESSION_METADATA).metadata)
    starts = [m for m in raw.metadata if m.name == START_METADATA]
    if starts:
        metadata = with_start(metadata, starts[0].metadata)
    shown_display = [m for m in raw.metadata if m.name == DISPLAY_METADATA]
    metadata = with_display(metadata, dict(shown_display[-1].metadata) if shown_display else None)
    ends = [m for m in raw.metadata if m.name == END_METADATA]
    config: dict[str, Any] = {}
    for attachment in raw.attachments:
        if attachment.name == CONFIG_ATTACHMENT:
            try:
                config = json.loads(attachment.data)
            except ValueError as err:
                raise LogFormatError(
                    f"{shown(path)}: {CONFIG_ATTACHMENT} is not JSON: {err}"
                ) from None
            break
    schemas: dict[str, dict[str, Any]] = {}
    per_topic: dict[str, list[Message]] = {}
    for channel in raw.channels.values():
        per_topic[channel.topic] = []
        schema = raw.schemas.get(channel.schema_id)
        if schema is not None and schema.encoding == "jsonschema":
            try:
                schemas[channel.topic] = json.loads(schema.data)
            except ValueError:
                raise LogFormatError(
                    f"{shown(path)}: schema of {channel.topic} is not JSON"
                ) from None
    into = {  # channel id -> its topic's list, for the channels read
        cid: per_topic[ch.topic]
        for cid, ch in raw.channels.items()
        if wanted is None or ch.topic in wanted
    }
    for message in raw.messages:
        kept = into.get(message.channel_id)
        if kept is not None:
            kept.append(message)
        elif message.channel_id not in raw.channels and not raw.damage:
            # (with damage, its channel record was in a damaged part: the message is lost)
            raise LogFormatError(
                f"{shown(path)}: message on unknown channel id {message.channel_id}"
            )
    for cid, kept in into.items():
        channel = raw.channels[cid]
        if kept and channel.message_encoding != "json":
            raise LogFormatError(
                f"{shown(path)}: channel {channel.topic} has encoding {channel.message_encoding!r},"
                " expected 'json'"
            )
    return SessionData(
        path=path,
        metadata=metadata,
        config=config,
        payloads=per_topic,
        schemas=schemas,
        end=dict(ends[-1].metadata) if ends else None,
        truncated=raw.truncated,
        damage=list(raw.damage),
        read_topics=wanted,
    )
