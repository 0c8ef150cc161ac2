"""Reading session logs: finished or crashed, into plain dicts and arrays; recovery of crashes.

:func:`read_session` reads a finished log with mcap's seeking reader (its summary and
indexes) and falls back to a linear scan of the records when the file never reached
``finish()`` (a crash, ``kill -9``, a full disk): the scan stops at the first incomplete
record and keeps every complete chunk. :func:`recover_session` writes an indexed copy of a
crashed log that any MCAP reader opens. A file that is not a usable hitl_app log raises
:class:`hitl_app.errors.LogFormatError` with a one-line message, never another exception.
The layout is described in :mod:`hitl_app.session.log`.
"""

from __future__ import annotations

import io
import json
import math
import struct
import zlib
from collections.abc import Iterable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import zstandard
from mcap.reader import SeekingReader
from mcap.records import Attachment, Channel, Header, Message, Metadata, Schema
from mcap.stream_reader import StreamReader
from mcap.writer import CompressionType, Writer

from hitl_app.errors import LogFormatError
from hitl_app.session.log import (
    CONFIG_ATTACHMENT,
    END_METADATA,
    LAYOUT_NAME,
    LAYOUT_NUMBER,
    LAYOUT_VERSION,
    SESSION_METADATA,
    TICK_TOPIC,
    free_path,
)

MCAP_MAGIC = b"\x89MCAP0\r\n"


@dataclass
class SessionData:
    """One session log, decoded.

    Attributes
    ----------
    path
        The file read.
    metadata
        The ``hitl_app.session`` record (strings: study, participant, seed, layout, ...).
    config
        The session config from the ``config.json`` attachment (empty if it was lost).
    messages
        Topic -> messages in log-time order; each a dict of the JSON payload with ``t`` (s).
        Fields dropped as non-finite are absent and named in the message's ``nonfinite``.
    schemas
        Topic -> the channel's jsonschema.
    end
        The ``hitl_app.session_end`` record (reason, ticks, ...), None if the session crashed.
    truncated
        The file never reached ``finish()``: it was read by a linear scan.
    """

    path: Path
    metadata: dict[str, str]
    config: dict[str, Any]
    messages: dict[str, list[dict[str, Any]]]
    schemas: dict[str, dict[str, Any]] = field(default_factory=dict)
    end: dict[str, str] | None = None
    truncated: bool = False

    @property
    def crashed(self) -> bool:
        """True when the log has no end record (the session did not close its log)."""
        return self.end is None

    @property
    def recovered(self) -> bool:
        """True for a copy written by :func:`recover_session`."""
        return self.end is not None and self.end.get("recovered") == "true"

    @property
    def ticks(self) -> int:
        """Number of ``/plant/state`` messages read (one per loop tick)."""
        return len(self.messages.get(TICK_TOPIC, []))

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
            known = ", ".join(sorted(self.messages)) or "none"
            raise KeyError(f"no topic {topic!r} in {self.path.name}; topics: {known}")
        rows = [_flatten(m) for m in self.messages[topic]]
        keys: dict[str, None] = {"t": None}
        for row in rows:
            keys.update(dict.fromkeys(row))
            keys.update(dict.fromkeys(row.get("nonfinite", ())))
        keys.pop("nonfinite", None)
        return {key: _column([row.get(key) for row in rows]) for key in keys}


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
@dataclass
class _RawLog:
    header: Header | None = None
    schemas: dict[int, Schema] = field(default_factory=dict)
    channels: dict[int, Channel] = field(default_factory=dict)
    messages: list[Message] = field(default_factory=list)
    metadata: list[Metadata] = field(default_factory=list)
    attachments: list[Attachment] = field(default_factory=list)
    truncated: bool = False


def _chunk_messages(f: io.BufferedReader, index, wanted: set[int] | None) -> list[Message]:
    """The messages of one chunk (MCAP spec: Chunk record 0x06, Message record 0x05), parsed
    with ``struct`` on the decompressed records; about 20x faster than the generic reader,
    which matters for replay (18,000 messages for 120 s). Other records are skipped."""
    f.seek(index.chunk_start_offset)
    blob = f.read(index.chunk_length)
    if len(blob) != index.chunk_length or blob[0] != 0x06:
        raise ValueError("not a chunk record")
    o = 9 + 8 + 8  # opcode, record length, message start and end time
    uncompressed_size, crc = struct.unpack_from("<QI", blob, o)
    o += 12
    (n,) = struct.unpack_from("<I", blob, o)
    compression = blob[o + 4 : o + 4 + n].decode()
    o += 4 + n
    (n,) = struct.unpack_from("<Q", blob, o)
    records = blob[o + 8 : o + 8 + n]
    if compression == "zstd":
        records = zstandard.ZstdDecompressor().decompress(
            records, max_output_size=uncompressed_size
        )
    elif compression == "lz4":
        import lz4.frame

        records = lz4.frame.decompress(records)
    elif compression != "":
        raise ValueError(f"unknown chunk compression {compression!r}")
    if crc and zlib.crc32(records) != crc:
        raise ValueError("chunk CRC mismatch")
    out = []
    o, end = 0, len(records)
    unpack = struct.unpack_from
    while o < end:
        op = records[o]
        (length,) = unpack("<Q", records, o + 1)
        if op == 0x05:
            channel_id, sequence, log_time, publish_time = unpack("<HIQQ", records, o + 9)
            if wanted is None or channel_id in wanted:
                data = records[o + 31 : o + 9 + length]
                out.append(Message(channel_id, log_time, data, publish_time, sequence))
        o += 9 + length
    return out


def _read_indexed(f: io.BufferedReader, topics: set[str] | None = None) -> _RawLog | None:
    """The records of a finished file through its summary; None if it has none.

    With ``topics``, only those topics' messages are kept."""
    f.seek(-len(MCAP_MAGIC), io.SEEK_END)
    if f.read(len(MCAP_MAGIC)) != MCAP_MAGIC:
        return None
    f.seek(0)
    try:
        reader = SeekingReader(f)
        summary = reader.get_summary()
        if summary is None:
            return None
        raw = _RawLog(
            header=reader.get_header(),
            schemas=dict(summary.schemas),
            channels=dict(summary.channels),
        )
        wanted = None
        if topics is not None:
            wanted = {cid for cid, ch in raw.channels.items() if ch.topic in topics}
        try:
            for index in summary.chunk_indexes:
                raw.messages.extend(_chunk_messages(f, index, wanted))
        except (ValueError, struct.error, zstandard.ZstdError):
            f.seek(0)  # anything unexpected: the generic reader, file order
            raw.messages = [m for _, _, m in SeekingReader(f).iter_messages(log_time_order=False)]
        raw.messages.sort(key=lambda m: m.log_time)  # stable: ties keep the file order
        raw.metadata = list(reader.iter_metadata())
        raw.attachments = list(reader.iter_attachments())
    except Exception:  # noqa: BLE001 - any damage: read it linearly instead
        return None
    return raw


def _read_linear(f: io.BufferedReader, size: int) -> _RawLog:
    """Every complete record up to the first incomplete or damaged one."""
    f.seek(0)
    raw = _RawLog(truncated=True)
    try:
        for record in StreamReader(f, record_size_limit=size).records:
            if isinstance(record, Header):
                raw.header = record
            elif isinstance(record, Schema):
                raw.schemas[record.id] = record
            elif isinstance(record, Channel):
                raw.channels[record.id] = record
            elif isinstance(record, Message):
                raw.messages.append(record)
            elif isinstance(record, Metadata):
                raw.metadata.append(record)
            elif isinstance(record, Attachment):
                raw.attachments.append(record)
        raw.truncated = False  # reached the footer: complete but without a usable summary
    except Exception:  # noqa: BLE001 - the end of what was written before the crash
        pass
    raw.messages.sort(key=lambda m: m.log_time)
    return raw


def _read_raw(path: Path, topics: set[str] | None = None) -> _RawLog:
    """The records of ``path``; :class:`LogFormatError` if it is no hitl_app session log."""
    with open(path, "rb") as f:
        size = f.seek(0, io.SEEK_END)
        if size == 0:
            raise LogFormatError(f"{path}: empty file, not an MCAP session log")
        f.seek(0)
        if f.read(len(MCAP_MAGIC)) != MCAP_MAGIC:
            raise LogFormatError(f"{path}: not an MCAP file (it does not start with MCAP magic)")
        raw = _read_indexed(f, topics) if size > 2 * len(MCAP_MAGIC) else None
        if raw is None:
            raw = _read_linear(f, size)
    if raw.header is None:
        raise LogFormatError(f"{path}: MCAP file damaged before its header record")
    session = [m for m in raw.metadata if m.name == SESSION_METADATA]
    if not session:
        raise LogFormatError(
            f"{path}: an MCAP file but not a hitl_app session log"
            f" (no {SESSION_METADATA!r} metadata record)"
        )
    _check_layout(path, session[0].metadata.get("layout", ""))
    return raw


def _check_layout(path: Path, layout: str) -> None:
    name, _, number = layout.partition("/")
    if name != LAYOUT_NAME or not number.isdigit():
        raise LogFormatError(f"{path}: unknown log layout {layout!r}, expected {LAYOUT_VERSION}")
    if int(number) > LAYOUT_NUMBER:
        raise LogFormatError(
            f"{path}: log layout {layout} is newer than this hitl_app reads"
            f" ({LAYOUT_VERSION}); upgrade hitl_app to read it"
        )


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
                    f"{path}: message on {topic} at log time {m.log_time} ns is not valid JSON"
                ) from None
            if not isinstance(payload, dict):
                raise LogFormatError(f"{path}: message on {topic} is not a JSON object") from None
            payloads.append(payload)
    for m, payload in zip(msgs, payloads, strict=True):
        if "t" not in payload:
            payload["t"] = (m.log_time - origin) / 1e9
    return payloads


def read_session(path: str | Path, *, topics: Iterable[str] | None = None) -> SessionData:
    """Read a session log, finished or crashed.

    Parameters
    ----------
    path
        An MCAP file written by :class:`hitl_app.session.log.SessionLogWriter`.
    topics
        Decode only these topics (the others are listed with no messages); all by default.

    Returns
    -------
    SessionData
        Metadata, config, messages per topic (dicts with ``t`` in s), end record if any;
        ``crashed`` is True when there is no end record.

    Raises
    ------
    LogFormatError
        The file is empty or not MCAP, has no ``hitl_app.session`` metadata, has a newer or
        unknown layout, or holds a message that is not valid JSON.
    """
    path = Path(path)
    raw = _read_raw(path, None if topics is None else set(topics))
    metadata = dict(next(m for m in raw.metadata if m.name == SESSION_METADATA).metadata)
    ends = [m for m in raw.metadata if m.name == END_METADATA]
    config: dict[str, Any] = {}
    for attachment in raw.attachments:
        if attachment.name == CONFIG_ATTACHMENT:
            try:
                config = json.loads(attachment.data)
            except ValueError as err:
                raise LogFormatError(f"{path}: {CONFIG_ATTACHMENT} is not JSON: {err}") from None
            break
    origin = int(metadata.get("log_time_origin_ns", "0") or 0)
    schemas: dict[str, dict[str, Any]] = {}
    messages: dict[str, list[dict[str, Any]]] = {}
    for channel in raw.channels.values():
        messages[channel.topic] = []
        schema = raw.schemas.get(channel.schema_id)
        if schema is not None and schema.encoding == "jsonschema":
            try:
                schemas[channel.topic] = json.loads(schema.data)
            except ValueError:
                raise LogFormatError(f"{path}: schema of {channel.topic} is not JSON") from None
    wanted = None if topics is None else set(topics)
    per_topic: dict[str, list[Message]] = {}
    for message in raw.messages:
        channel = raw.channels.get(message.channel_id)
        if wanted is not None and channel is not None and channel.topic not in wanted:
            continue
        if channel is None:
            raise LogFormatError(f"{path}: message on unknown channel id {message.channel_id}")
        if channel.message_encoding != "json":
            raise LogFormatError(
                f"{path}: channel {channel.topic} has encoding {channel.message_encoding!r},"
                " expected 'json'"
            )
        per_topic.setdefault(channel.topic, []).append(message)
    for topic, msgs in per_topic.items():
        messages[topic] = _decode_topic(path, topic, msgs, origin)
    return SessionData(
        path=path,
        metadata=metadata,
        config=config,
        messages=messages,
        schemas=schemas,
        end=dict(ends[-1].metadata) if ends else None,
        truncated=raw.truncated,
    )


def recover_session(path: str | Path) -> Path:
    """Write an indexed, finished copy of a crashed log beside it; return the copy's path.

    The copy, ``NAME.recovered.mcap`` (``NAME.recovered-2.mcap``, ... if taken; never
    overwritten), holds every recoverable message byte for byte, the metadata, the config
    attachment and a ``hitl_app.session_end`` record with ``reason="recovered"`` and
    ``recovered="true"``. A log that is complete (finished, with an end record) is returned
    as is.

    Raises
    ------
    LogFormatError
        As :func:`read_session`.
    """
    path = Path(path)
    raw = _read_raw(path)
    ends = [m for m in raw.metadata if m.name == END_METADATA]
    if ends and not raw.truncated:
        return path
    stem = path.name[: -len(".mcap")] if path.name.endswith(".mcap") else path.name
    target = free_path(path.parent, f"{stem}.recovered", ".mcap")
    with open(target, "xb") as f:
        writer = Writer(f, compression=CompressionType.ZSTD)
        assert raw.header is not None  # checked by _read_raw
        writer.start(profile=raw.header.profile, library=raw.header.library)
        for record in raw.metadata:
            if record.name != END_METADATA:
                writer.add_metadata(record.name, dict(record.metadata))
        for a in raw.attachments:
            writer.add_attachment(a.create_time, a.log_time, a.name, a.media_type, a.data)
        schema_ids = {
            old: writer.register_schema(s.name, s.encoding, s.data)
            for old, s in raw.schemas.items()
        }
        channel_ids = {
            old: writer.register_channel(
                c.topic, c.message_encoding, schema_ids.get(c.schema_id, 0), dict(c.metadata)
            )
            for old, c in raw.channels.items()
        }
        ticks = 0
        t_end = 0
        for m in raw.messages:
            channel_id = channel_ids[m.channel_id]
            writer.add_message(channel_id, m.log_time, m.data, m.publish_time, m.sequence)
            ticks += raw.channels[m.channel_id].topic == TICK_TOPIC
            t_end = max(t_end, m.log_time)
        origin = 0
        for record in raw.metadata:
            if record.name == SESSION_METADATA:
                origin = int(record.metadata.get("log_time_origin_ns", "0") or 0)
        previous = ends[-1].metadata.get("reason", "") if ends else ""
        writer.add_metadata(
            END_METADATA,
            {
                "reason": "recovered" + (f" (ended: {previous})" if previous else " (crashed)"),
                "recovered": "true",
                "source": path.name,
                "ticks": str(ticks),
                "messages": str(len(raw.messages)),
                "t_end_s": repr((t_end - origin) / 1e9 if raw.messages else 0.0),
            },
        )
        writer.finish()
    return target
