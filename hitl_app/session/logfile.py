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

import contextlib
import json
import math
import re
import struct
import zlib
from collections.abc import Iterable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import zstandard
from mcap.records import Attachment, Channel, Header, Message, Metadata, Schema
from mcap.writer import CompressionType, Writer

from hitl_app.errors import LogFormatError
from hitl_app.files import MAX_LOG_BYTES, open_regular, shown
from hitl_app.session.display import DISPLAY_METADATA
from hitl_app.session.log import (
    CONFIG_ATTACHMENT,
    END_METADATA,
    LAYOUT_NAME,
    LAYOUT_NUMBER,
    LAYOUT_VERSION,
    SESSION_METADATA,
    START_METADATA,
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
        The ``hitl_app.session`` record (strings: study, participant, seed, layout, ...). For
        a live session that reached its first tick, ``start_time`` and ``log_time_origin_ns``
        are the first tick's (from ``hitl_app.session_start``, with ``waited_s``, the
        countdown) and the open's are kept as ``open_time`` and ``open_time_ns``.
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
    damage
        The parts of the file that could not be read and were skipped (a chunk whose CRC
        fails, an unreadable record); empty for an intact file. :attr:`missing_ticks` says
        which ticks they cost.
    """

    path: Path
    metadata: dict[str, str]
    config: dict[str, Any]
    messages: dict[str, list[dict[str, Any]]]
    schemas: dict[str, dict[str, Any]] = field(default_factory=dict)
    end: dict[str, str] | None = None
    truncated: bool = False
    damage: list[Damage] = field(default_factory=list)

    @property
    def damaged(self) -> bool:
        """Some of the file could not be read (:attr:`damage`)."""
        return bool(self.damage)

    @property
    def missing_ticks(self) -> list[tuple[int, int]]:
        """Ranges ``(first, last)`` of ticks missing from ``/plant/state``; see
        :func:`missing_ranges`."""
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


#: How a log ended (:func:`end_kind`): the closed vocabulary of ``ended`` in replay, the
#: summary and the console.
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
    (:func:`~hitl_app.session.logfile.end_kind`): no end record, an error or a recovered copy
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
@dataclass(frozen=True)
class Damage:
    """A part of a log that could not be read (and was skipped).

    Attributes
    ----------
    offset, length
        Where in the file (bytes).
    reason
        What was wrong ("chunk CRC mismatch", "unreadable bytes", ...).
    log_start_ns, log_end_ns
        The log times the lost part covered, when known (a chunk's range).
    """

    offset: int
    length: int
    reason: str
    log_start_ns: int | None = None
    log_end_ns: int | None = None


@dataclass
class _RawLog:
    header: Header | None = None
    schemas: dict[int, Schema] = field(default_factory=dict)
    channels: dict[int, Channel] = field(default_factory=dict)
    messages: list[Message] = field(default_factory=list)
    metadata: list[Metadata] = field(default_factory=list)
    attachments: list[Attachment] = field(default_factory=list)
    truncated: bool = False
    damage: list[Damage] = field(default_factory=list)


class _Bad(ValueError):
    """A record that does not parse (the message says how)."""


_OP_HEADER, _OP_FOOTER, _OP_SCHEMA, _OP_CHANNEL, _OP_MESSAGE, _OP_CHUNK = 1, 2, 3, 4, 5, 6
_OP_MESSAGE_INDEX, _OP_CHUNK_INDEX, _OP_ATTACHMENT, _OP_ATTACHMENT_INDEX = 7, 8, 9, 10
_OP_METADATA, _OP_METADATA_INDEX, _OP_DATA_END = 12, 13, 15
_COMPRESSIONS = (b"", b"zstd", b"lz4")


def _str(buf, o: int, end: int) -> tuple[str, int]:
    (n,) = struct.unpack_from("<I", buf, o)
    if o + 4 + n > end:
        raise _Bad("string past the end of its record")
    return bytes(buf[o + 4 : o + 4 + n]).decode(), o + 4 + n


def _strmap(buf, o: int, end: int) -> tuple[dict[str, str], int]:
    (n,) = struct.unpack_from("<I", buf, o)
    stop = o + 4 + n
    if stop > end:
        raise _Bad("map past the end of its record")
    o += 4
    out = {}
    while o < stop:
        k, o = _str(buf, o, stop)
        v, o = _str(buf, o, stop)
        out[k] = v
    return out, stop


def _record(buf, op: int, o: int, end: int):
    """The record of opcode ``op`` whose body is ``buf[o:end]`` (the kinds a reader needs;
    None for the others). :class:`_Bad` (or struct.error, UnicodeDecodeError) if it does not
    parse."""
    if op == _OP_MESSAGE:
        channel_id, sequence, log_time, publish_time = struct.unpack_from("<HIQQ", buf, o)
        return Message(channel_id, log_time, bytes(buf[o + 22 : end]), publish_time, sequence)
    if op == _OP_SCHEMA:
        (sid,) = struct.unpack_from("<H", buf, o)
        name, p = _str(buf, o + 2, end)
        encoding, p = _str(buf, p, end)
        (n,) = struct.unpack_from("<I", buf, p)
        return Schema(id=sid, name=name, encoding=encoding, data=bytes(buf[p + 4 : p + 4 + n]))
    if op == _OP_CHANNEL:
        cid, sid = struct.unpack_from("<HH", buf, o)
        topic, p = _str(buf, o + 4, end)
        encoding, p = _str(buf, p, end)
        meta, _ = _strmap(buf, p, end)
        return Channel(id=cid, schema_id=sid, topic=topic, message_encoding=encoding, metadata=meta)
    if op == _OP_METADATA:
        name, p = _str(buf, o, end)
        meta, _ = _strmap(buf, p, end)
        return Metadata(name=name, metadata=meta)
    if op == _OP_ATTACHMENT:
        log_time, create_time = struct.unpack_from("<QQ", buf, o)
        name, p = _str(buf, o + 16, end)
        media_type, p = _str(buf, p, end)
        (n,) = struct.unpack_from("<Q", buf, p)
        if p + 8 + n + 4 != end:
            raise _Bad("attachment of the wrong length")
        payload = bytes(buf[p + 8 : p + 8 + n])
        (crc,) = struct.unpack_from("<I", buf, p + 8 + n)
        if crc and zlib.crc32(buf[o : p + 8 + n]) != crc:
            raise _Bad("attachment CRC mismatch")
        return Attachment(
            log_time=log_time,
            create_time=create_time,
            name=name,
            media_type=media_type,
            data=payload,
        )
    if op == _OP_HEADER:
        profile, p = _str(buf, o, end)
        library, _ = _str(buf, p, end)
        return Header(profile=profile, library=library)
    return None


def _chunk_records(data: bytes, o: int, end: int) -> tuple[bytes, int, int]:
    """A chunk's records, decompressed and CRC-checked; with its log-time range."""
    start_t, end_t, usize, crc = struct.unpack_from("<QQQI", data, o)
    compression, p = _str(data, o + 28, end)
    (n,) = struct.unpack_from("<Q", data, p)
    if p + 8 + n != end:
        raise _Bad("chunk of the wrong length")
    records = data[p + 8 : end]
    try:
        if compression == "zstd":
            records = zstandard.ZstdDecompressor().decompress(records, max_output_size=usize)
        elif compression == "lz4":
            import lz4.frame

            records = lz4.frame.decompress(records)
        elif compression != "":
            raise _Bad(f"unknown chunk compression {compression!r}")
    except zstandard.ZstdError as err:
        raise _Bad(f"chunk does not decompress ({err})") from None
    if len(records) != usize:
        raise _Bad("chunk of the wrong decompressed size")
    if crc and zlib.crc32(records) != crc:
        raise _Bad("chunk CRC mismatch")
    return records, start_t, end_t


def _chunk_length(data: bytes, pos: int) -> int | None:
    """A chunk record's length as its own fields add it up (its record length may be the
    damaged byte); None when they do not."""
    try:
        (k,) = struct.unpack_from("<I", data, pos + 9 + 28)
        if data[pos + 9 + 32 : pos + 9 + 32 + k] not in _COMPRESSIONS:
            return None
        (m,) = struct.unpack_from("<Q", data, pos + 9 + 32 + k)
    except struct.error:
        return None
    n = 32 + k + 8 + m
    return n if pos + 9 + n <= len(data) else None


def _repaired(raw: _RawLog, data: bytes, pos: int, length: int) -> int:
    """The chunk at ``pos``'s length: ``length``, or the one its fields give when ``length``
    cannot be right and theirs can (the next record starts there); noted in ``raw.damage``."""
    n = _chunk_length(data, pos)
    if n is None or n == length:
        return length
    end = pos + 9 + n
    if end == len(data) or _plausible(data, end):
        raw.damage.append(Damage(pos, 9 + n, "chunk length field wrong (repaired, nothing lost)"))
        return n
    return length


def _read_chunk(raw: _RawLog, data: bytes, pos: int, length: int, wanted) -> None:
    """The schemas, channels and messages of the chunk record at ``pos`` into ``raw``, all of
    them or none (a damaged chunk is noted in ``raw.damage``). Messages are parsed with
    ``struct`` on the decompressed records, about 20x faster than the generic reader (replay
    reads 18,000 messages for 120 s); ``wanted(channel_id)`` says which to keep."""
    o, end = pos + 9, pos + 9 + length
    t0 = t1 = None
    try:
        t0, t1 = struct.unpack_from("<QQ", data, o)
        records, t0, t1 = _chunk_records(data, o, end)
        found: list = []
        q, stop = 0, len(records)
        unpack = struct.unpack_from
        while q < stop:
            if q + 9 > stop:
                raise _Bad("record past the end of its chunk")
            op, n = unpack("<BQ", records, q)
            body, q = q + 9, q + 9 + n
            if q > stop:
                raise _Bad("record past the end of its chunk")
            if op == _OP_MESSAGE:
                (cid,) = unpack("<H", records, body)
                if wanted(cid):
                    found.append(_record(records, op, body, q))
            elif op in (_OP_SCHEMA, _OP_CHANNEL):
                found.append(_record(records, op, body, q))
    except (_Bad, struct.error, UnicodeDecodeError) as err:
        raw.damage.append(Damage(pos, 9 + length, str(err) or "chunk unreadable", t0, t1))
        return
    for rec in found:
        if isinstance(rec, Message):
            raw.messages.append(rec)
        elif isinstance(rec, Schema):
            raw.schemas.setdefault(rec.id, rec)
        else:
            raw.channels.setdefault(rec.id, rec)


def _plausible(data: bytes, p: int) -> bool:
    """Whether a record of a kind that follows chunks starts at ``p`` (after damage, the
    walk looks for the next one): its structure must add up exactly."""
    size = len(data)
    if p + 9 > size:
        return False
    op, n = struct.unpack_from("<BQ", data, p)
    o, end = p + 9, p + 9 + n
    if end > size:
        return False
    try:
        if op == _OP_CHUNK:
            (k,) = struct.unpack_from("<I", data, o + 28)
            if data[o + 32 : o + 32 + k] not in _COMPRESSIONS:
                return False
            (m,) = struct.unpack_from("<Q", data, o + 32 + k)
            return o + 32 + k + 8 + m == end
        if op == _OP_MESSAGE_INDEX:
            (m,) = struct.unpack_from("<I", data, o + 2)
            return n == 6 + m and m % 16 == 0
        if op == _OP_METADATA:
            _record(data, op, o, end)
            _, q = _str(data, o, end)
            (m,) = struct.unpack_from("<I", data, q)
            return q + 4 + m == end
        if op == _OP_DATA_END:
            return n == 4
    except (_Bad, struct.error, UnicodeDecodeError):
        return False
    return False


def _resync(data: bytes, p: int) -> int | None:
    """The offset of the next plausible record at or after ``p``; None if there is none."""
    while True:
        hits = [q for q in (data.find(bytes([op]), p) for op in (6, 7, 12, 15)) if q >= 0]
        if not hits:
            return None
        q = min(hits)
        if _plausible(data, q):
            return q
        p = q + 1


def _read_records(raw: _RawLog, data: bytes, wanted) -> None:
    """Every record in file order, by the records' own boundaries (a crashed file, or one
    whose summary is unusable). A record that does not parse is skipped and noted; a broken
    boundary (a length or opcode that cannot be) is skipped to the next plausible record.
    The walk ends at the data section's end, or at the incomplete record a crash leaves
    (``raw.truncated``)."""
    size, pos = len(data), len(MCAP_MAGIC)
    raw.truncated = True
    while pos < size:
        if pos + 9 > size:
            return
        op, length = struct.unpack_from("<BQ", data, pos)
        if op == _OP_CHUNK:
            length = _repaired(raw, data, pos, length)
        end = pos + 9 + length
        if not 1 <= op <= 0x0F or end > size:
            nxt = _resync(data, pos + 1)
            if nxt is None:
                return  # the incomplete last record of a crash, or damage up to it
            raw.damage.append(Damage(pos, nxt - pos, "unreadable bytes"))
            pos = nxt
            continue
        if op in (_OP_DATA_END, _OP_FOOTER):  # finished if the file ends as MCAP does
            raw.truncated = data[-len(MCAP_MAGIC) :] != MCAP_MAGIC or size < pos + 2 * 9
            return
        if op == _OP_CHUNK:
            _read_chunk(raw, data, pos, length, wanted)
        elif op in (_OP_HEADER, _OP_SCHEMA, _OP_CHANNEL, _OP_MESSAGE, _OP_METADATA, _OP_ATTACHMENT):
            try:
                rec = _record(data, op, pos + 9, end)
            except (_Bad, struct.error, UnicodeDecodeError) as err:
                raw.damage.append(Damage(pos, 9 + length, str(err) or "record unreadable"))
            else:
                _keep(raw, rec, wanted)
        pos = end


def _keep(raw: _RawLog, rec, wanted) -> None:
    if isinstance(rec, Header):
        raw.header = raw.header or rec
    elif isinstance(rec, Schema):
        raw.schemas.setdefault(rec.id, rec)
    elif isinstance(rec, Channel):
        raw.channels.setdefault(rec.id, rec)
    elif isinstance(rec, Message):
        if wanted(rec.channel_id):
            raw.messages.append(rec)
    elif isinstance(rec, Metadata):
        raw.metadata.append(rec)
    elif isinstance(rec, Attachment):
        raw.attachments.append(rec)


@dataclass
class _Summary:
    chunks: list[tuple[int, int, int, int]]  # offset, length, log start, log end
    records: list[int]  # offsets of indexed metadata and attachment records
    schemas: dict[int, Schema]
    channels: dict[int, Channel]


def _read_summary(data: bytes) -> _Summary | None:
    """The summary section of a finished file, CRC-checked; None when absent or damaged."""
    size, tail = len(data), len(MCAP_MAGIC) + 9 + 20
    if size < len(MCAP_MAGIC) + tail or data[-len(MCAP_MAGIC) :] != MCAP_MAGIC:
        return None
    footer = size - tail
    op, n, start, _, crc = struct.unpack_from("<BQQQI", data, footer)
    if op != _OP_FOOTER or n != 20 or not len(MCAP_MAGIC) <= start < footer:
        return None
    if crc and zlib.crc32(data[start : footer + 9 + 16]) != crc:
        return None
    out = _Summary([], [], {}, {})
    pos = start
    try:
        while pos < footer:
            op, length = struct.unpack_from("<BQ", data, pos)
            o, end = pos + 9, pos + 9 + length
            if end > footer:
                return None
            if op == _OP_CHUNK_INDEX:
                t0, t1, offset, chunk_length = struct.unpack_from("<QQQQ", data, o)
                out.chunks.append((offset, chunk_length, t0, t1))
            elif op in (_OP_METADATA_INDEX, _OP_ATTACHMENT_INDEX):
                out.records.append(struct.unpack_from("<Q", data, o)[0])
            elif op == _OP_SCHEMA:
                rec = _record(data, op, o, end)
                out.schemas[rec.id] = rec
            elif op == _OP_CHANNEL:
                rec = _record(data, op, o, end)
                out.channels[rec.id] = rec
            pos = end
    except (_Bad, struct.error, UnicodeDecodeError):
        return None
    return out


def _read_indexed(raw: _RawLog, data: bytes, summary: _Summary, wanted) -> None:
    """A finished file through its summary: each chunk and record at its indexed offset, so
    a damaged one is skipped and the others are read."""
    raw.schemas.update(summary.schemas)
    raw.channels.update(summary.channels)
    size = len(data)
    try:
        op, n = struct.unpack_from("<BQ", data, len(MCAP_MAGIC))
        if op == _OP_HEADER:
            raw.header = _record(data, op, len(MCAP_MAGIC) + 9, len(MCAP_MAGIC) + 9 + n)
    except (_Bad, struct.error, UnicodeDecodeError):
        raw.damage.append(Damage(len(MCAP_MAGIC), 0, "header record unreadable"))
    for offset, length, t0, t1 in summary.chunks:
        ok = offset + 9 <= size and data[offset] == _OP_CHUNK
        n = struct.unpack_from("<Q", data, offset + 1)[0] if ok else 0
        if ok and 9 + n != length:
            n = _repaired(raw, data, offset, n)
        if not ok or 9 + n != length or offset + length > size:
            raw.damage.append(Damage(offset, length, "chunk record unreadable", t0, t1))
            continue
        _read_chunk(raw, data, offset, n, wanted)
    for offset in summary.records:
        try:
            op, n = struct.unpack_from("<BQ", data, offset)
            if op not in (_OP_METADATA, _OP_ATTACHMENT) or offset + 9 + n > size:
                raise _Bad("not the indexed record")
            rec = _record(data, op, offset + 9, offset + 9 + n)
        except (_Bad, struct.error, UnicodeDecodeError) as err:
            raw.damage.append(Damage(offset, 0, f"metadata or attachment unreadable ({err})"))
            continue
        _keep(raw, rec, wanted)


def _read_raw(path: Path, topics: set[str] | None = None) -> _RawLog:
    """The records of ``path``; :class:`LogFormatError` if it is no hitl_app session log.

    With ``topics``, only those topics' messages are kept. A finished file is read through
    its summary's indexes; a crashed one, or one whose summary is damaged, by its records'
    boundaries. Either way a damaged chunk (CRC mismatch, undecodable) or record is skipped
    and noted in ``damage``, and everything else is read.
    """
    # a regular file of a bounded size only (no FIFO, device, link out of its folder),
    # and its magic checked before the whole file is read
    f, size = open_regular(path, limit=MAX_LOG_BYTES, what="a session log", root=path.parent)
    with f:
        head = f.read(len(MCAP_MAGIC))
        if not head:
            raise LogFormatError(f"{shown(path)}: empty file, not an MCAP session log")
        if head != MCAP_MAGIC:
            raise LogFormatError(
                f"{shown(path)}: not an MCAP file (it does not start with MCAP magic)"
            )
        data = head + f.read(size)
    raw = _RawLog()
    keep: dict[int, bool] = {}

    def wanted(cid: int) -> bool:
        if topics is None:
            return True
        if cid not in keep:
            ch = raw.channels.get(cid)
            if ch is None:
                return True  # not known yet (a crashed file): filtered when decoded
            keep[cid] = ch.topic in topics
        return keep[cid]

    summary = _read_summary(data)
    if summary is not None:
        _read_indexed(raw, data, summary, wanted)
    else:
        _read_records(raw, data, wanted)
    raw.messages.sort(key=lambda m: m.log_time)  # stable: ties keep the file order
    if raw.header is None:
        raise LogFormatError(f"{shown(path)}: MCAP file damaged before its header record")
    session = [m for m in raw.metadata if m.name == SESSION_METADATA]
    if not session:
        raise LogFormatError(
            f"{shown(path)}: an MCAP file but not a hitl_app session log"
            f" (no {SESSION_METADATA!r} metadata record)"
        )
    _check_layout(path, session[0].metadata.get("layout", ""))
    return raw


def _check_layout(path: Path, layout: str) -> None:
    name, _, number = layout.partition("/")
    if name != LAYOUT_NAME or not number.isdigit():
        raise LogFormatError(
            f"{shown(path)}: unknown log layout {layout!r}, expected {LAYOUT_VERSION}"
        )
    if int(number) > LAYOUT_NUMBER:
        raise LogFormatError(
            f"{shown(path)}: log layout {layout} is newer than this hitl_app reads"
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


@dataclass
class SessionPayloads:
    """A session log read but not JSON-decoded: what :func:`read_session` decodes, and the
    input of :mod:`hitl_app.session.export` (which parses the payloads in Arrow).

    Attributes as :class:`SessionData`, except ``messages``: topic -> the topic's MCAP
    messages in log-time order (``log_time`` in ns, ``data`` the JSON payload bytes), for the
    channels of the file (empty lists for channels without messages). ``topics``: every
    channel's topic, in the file's order.
    """

    path: Path
    metadata: dict[str, str]
    config: dict[str, Any]
    messages: dict[str, list[Message]]
    schemas: dict[str, dict[str, Any]] = field(default_factory=dict)
    end: dict[str, str] | None = None
    truncated: bool = False
    damage: list[Damage] = field(default_factory=list)


def read_payloads(path: str | Path, *, topics: Iterable[str] | None = None) -> SessionPayloads:
    """Read a session log, finished or crashed, without decoding the messages.

    ``topics``: keep only these topics' messages (the others are listed, empty). Raises
    :class:`LogFormatError` as :func:`read_session` does (but a payload that is not JSON is
    found only when it is decoded).
    """
    path = Path(path)
    raw = _read_raw(path, None if topics is None else set(topics))
    metadata = dict(next(m for m in raw.metadata if m.name == SESSION_METADATA).metadata)
    starts = [m for m in raw.metadata if m.name == START_METADATA]
    if starts:
        metadata = with_start(metadata, starts[0].metadata)
    shown = [m for m in raw.metadata if m.name == DISPLAY_METADATA]
    metadata = with_display(metadata, dict(shown[-1].metadata) if shown else None)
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
    wanted = None if topics is None else set(topics)
    for message in raw.messages:
        channel = raw.channels.get(message.channel_id)
        if wanted is not None and channel is not None and channel.topic not in wanted:
            continue
        if channel is None:
            if raw.damage:  # its channel record was in a damaged part: the message is lost
                continue
            raise LogFormatError(
                f"{shown(path)}: message on unknown channel id {message.channel_id}"
            )
        if channel.message_encoding != "json":
            raise LogFormatError(
                f"{shown(path)}: channel {channel.topic} has encoding {channel.message_encoding!r},"
                " expected 'json'"
            )
        per_topic[channel.topic].append(message)
    return SessionPayloads(
        path=path,
        metadata=metadata,
        config=config,
        messages=per_topic,
        schemas=schemas,
        end=dict(ends[-1].metadata) if ends else None,
        truncated=raw.truncated,
        damage=list(raw.damage),
    )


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
    raw = read_payloads(path, topics=topics)
    origin = int(raw.metadata.get("log_time_origin_ns", "0") or 0)
    messages = {
        topic: _decode_topic(raw.path, topic, msgs, origin) if msgs else []
        for topic, msgs in raw.messages.items()
    }
    return SessionData(
        path=raw.path,
        metadata=raw.metadata,
        config=raw.config,
        messages=messages,
        schemas=raw.schemas,
        end=raw.end,
        truncated=raw.truncated,
        damage=raw.damage,
    )


def recover_session(path: str | Path) -> Path:
    """Write an indexed, finished copy of a crashed log beside it; return the copy's path.

    The copy, ``NAME.recovered.mcap`` (``NAME.recovered-2.mcap``, ... if taken; never
    overwritten), holds every recoverable message byte for byte, the metadata, the config
    attachment and a ``hitl_app.session_end`` record with ``reason="recovered"`` and
    ``recovered="true"``; for a damaged log also ``damage`` (what was skipped) and
    ``missing_ticks``. A log that is complete (finished, with an end record, undamaged) is
    returned as is.

    Raises
    ------
    LogFormatError
        As :func:`read_session`.
    """
    path = Path(path)
    raw = _read_raw(path)
    ends = [m for m in raw.metadata if m.name == END_METADATA]
    if ends and not raw.truncated and not raw.damage:
        return path
    stem = path.name[: -len(".mcap")] if path.name.endswith(".mcap") else path.name
    target = free_path(path.parent, f"{stem}.recovered", ".mcap")
    try:
        _write_copy(target, path, raw, ends)
    except OSError as err:  # a full disk: no empty or partial copy is left
        target.unlink(missing_ok=True)
        raise OSError(err.errno, err.strerror, str(target)) from None
    except BaseException:  # an interrupt: the same
        target.unlink(missing_ok=True)
        raise
    return target


def _last_session_time(messages: list[Message]) -> float:
    """The largest session time ``t`` of the last messages (log time is wall time: a pause
    or the countdown is in it, not in ``t``); 0 without messages."""
    t_end = 0.0
    for m in messages[-64:]:
        with contextlib.suppress(ValueError, AttributeError, TypeError):
            t = json.loads(m.data).get("t")
            if isinstance(t, int | float) and math.isfinite(t):
                t_end = max(t_end, float(t))
    return t_end


def copy_records(writer: Writer, raw: _RawLog, *, extra_metadata=(), skip=()) -> dict[int, int]:
    """Start ``writer`` as a copy of a read log: its header, metadata (but the records named
    in ``skip``; then ``extra_metadata``, ``(name, values)`` pairs), attachments, schemas
    and channels. Returns the channel ids, old -> new, for the messages the caller adds."""
    assert raw.header is not None  # checked by _read_raw
    writer.start(profile=raw.header.profile, library=raw.header.library)
    for record in raw.metadata:
        if record.name not in skip:
            writer.add_metadata(record.name, dict(record.metadata))
    for name, values in extra_metadata:
        writer.add_metadata(name, values)
    for a in raw.attachments:
        writer.add_attachment(a.create_time, a.log_time, a.name, a.media_type, a.data)
    schema_ids = {
        old: writer.register_schema(s.name, s.encoding, s.data) for old, s in raw.schemas.items()
    }
    return {
        old: writer.register_channel(
            c.topic, c.message_encoding, schema_ids.get(c.schema_id, 0), dict(c.metadata)
        )
        for old, c in raw.channels.items()
    }


def _write_copy(target: Path, path: Path, raw: _RawLog, ends: list[Metadata]) -> None:
    with open(target, "xb") as f:
        writer = Writer(f, compression=CompressionType.ZSTD)
        channel_ids = copy_records(writer, raw, skip=(END_METADATA,))
        ticks = 0
        for m in raw.messages:
            channel_id = channel_ids[m.channel_id]
            writer.add_message(channel_id, m.log_time, m.data, m.publish_time, m.sequence)
            ticks += raw.channels[m.channel_id].topic == TICK_TOPIC
        previous = ends[-1].metadata.get("reason", "") if ends else ""
        extra = {}
        if raw.damage:
            tick_ids = [cid for cid, c in raw.channels.items() if c.topic == TICK_TOPIC]
            seen = []
            for m in raw.messages:
                if m.channel_id in tick_ids:
                    with contextlib.suppress(ValueError, AttributeError):
                        seen.append(json.loads(m.data).get("tick"))
            missing = missing_ranges(seen, dict(ends[-1].metadata) if ends else None)
            extra = {
                "damage": describe_damage(raw.damage, missing),
                "missing_ticks": format_ranges(missing, at_most=10**9),
            }
        writer.add_metadata(
            END_METADATA,
            {
                **extra,
                "reason": "recovered" + (f" (ended: {previous})" if previous else " (crashed)"),
                "recovered": "true",
                "source": path.name,
                "ticks": str(ticks),
                "messages": str(len(raw.messages)),
                "t_end_s": repr(_last_session_time(raw.messages)),
            },
        )
        writer.finish()
