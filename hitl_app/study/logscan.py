"""Fast reading of session logs: only the records and channels a study needs.

A study folder holds hundreds of session logs; :func:`hitl_app.session.logfile.read_session`
decodes every record of every channel (about 1 s for a 120 s log). :func:`scan_log` walks the
file's top-level MCAP records once (finished and crashed files alike: it stops at the first
incomplete record, as the crash reader does), reads the ``hitl_app.session`` metadata, the end
record and the config attachment, skips every chunk unread when no topic is asked for, and
otherwise decompresses the chunks and JSON-decodes only the messages of the requested topics
(message records of other channels are skipped by their channel id, never decoded). The
protocol's folder scan asks for no topic; the summary asks for five.

Anything this reader does not expect (an unknown compression, a chunk whose CRC fails, a
walk that does not reach the data section's end of a finished file) falls back to
:func:`read_session`, so the result is always the one the reference reader gives: a damaged
chunk is skipped and named in ``damage``, the rest is read. Without topics the chunks are not
read, so their damage is not seen (``damage`` stays empty); the end record is found either way.
The layout is described in :mod:`hitl_app.session.log`.
"""

from __future__ import annotations

import json
import struct
import zlib
from collections.abc import Iterable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import zstandard

from hitl_app.errors import LogFormatError
from hitl_app.files import MAX_LOG_BYTES, open_regular, shown
from hitl_app.session.display import DISPLAY_METADATA
from hitl_app.session.log import (
    CONFIG_ATTACHMENT,
    END_METADATA,
    LAYOUT_NAME,
    SESSION_METADATA,
    START_METADATA,
    TICK_TOPIC,
)
from hitl_app.session.logfile import (
    MCAP_MAGIC,
    Damage,
    end_kind,
    end_reason,
    missing_ranges,
    read_session,
    with_display,
    with_start,
)

_U8_U64 = struct.Struct("<BQ")
_U16 = struct.Struct("<H")
_U32 = struct.Struct("<I")
_U64 = struct.Struct("<Q")
_CHUNK = struct.Struct("<QQQI")
OP_CHANNEL, OP_MESSAGE, OP_CHUNK, OP_ATTACHMENT, OP_METADATA, OP_DATA_END = 4, 5, 6, 9, 12, 15


@dataclass
class LogScan:
    """What :func:`scan_log` read from one session log.

    Attributes
    ----------
    path
        The file.
    metadata
        The ``hitl_app.session`` record.
    end
        The ``hitl_app.session_end`` record; None when the session crashed.
    config
        The logged session config (``config.json``), {} if not asked for or lost.
    messages
        Topic -> decoded messages (dicts with ``t`` in s), for the requested topics only.
    damage
        The damaged parts skipped (:class:`~hitl_app.session.logfile.Damage`); only seen
        when topics were read.
    """

    path: Path
    metadata: dict[str, str]
    end: dict[str, str] | None
    config: dict[str, Any] = field(default_factory=dict)
    messages: dict[str, list[dict[str, Any]]] = field(default_factory=dict)
    damage: list[Damage] = field(default_factory=list)

    @property
    def damaged(self) -> bool:
        return bool(self.damage)

    @property
    def missing_ticks(self) -> list[tuple[int, int]]:
        """Ticks missing from ``/plant/state`` when it was read and the log is damaged."""
        if not self.damage or TICK_TOPIC not in self.messages:
            return []
        return missing_ranges((m.get("tick") for m in self.messages[TICK_TOPIC]), self.end)

    @property
    def crashed(self) -> bool:
        """No end record: the session never closed its log."""
        return self.end is None

    @property
    def completed(self) -> bool:
        """The session ran to its end (end record with ``reason="completed"``)."""
        return self.end is not None and self.end.get("reason") == "completed"


def _string(buf, pos: int) -> tuple[str, int]:
    (n,) = _U32.unpack_from(buf, pos)
    pos += 4
    return bytes(buf[pos : pos + n]).decode(), pos + n


def _map(buf, pos: int) -> tuple[dict[str, str], int]:
    (n,) = _U32.unpack_from(buf, pos)
    pos += 4
    end = pos + n
    out = {}
    while pos < end:
        k, pos = _string(buf, pos)
        v, pos = _string(buf, pos)
        out[k] = v
    return out, end


def _decode(payloads: list[bytes]) -> list[dict[str, Any]]:
    """Decode a topic's JSON payloads in one call (one JSON array): much faster than one
    ``json.loads`` per message."""
    if not payloads:
        return []
    out = json.loads(b"[" + b",".join(payloads) + b"]")
    if not all(isinstance(m, dict) for m in out):
        raise _Fallback("a message that is not a JSON object")
    return out


class _Fallback(Exception):
    """The fast path met something it does not handle: use read_session."""


def _scan_records(buf, pos, end, topics, channels, wanted, messages) -> None:
    """Decode the message records of ``buf[pos:end]`` (a chunk's records)."""
    unpack = _U8_U64.unpack_from
    while pos + 9 <= end:
        op, length = unpack(buf, pos)
        body = pos + 9
        pos = body + length
        if pos > end:
            raise _Fallback("record past the end of its chunk")
        if op == OP_MESSAGE:
            (cid,) = _U16.unpack_from(buf, body)
            if cid in wanted:
                messages[wanted[cid]].append(bytes(buf[body + 22 : pos]))
        elif op == OP_CHANNEL:
            cid, _ = struct.unpack_from("<HH", buf, body)
            topic, _ = _string(buf, body + 4)
            channels[cid] = topic
            if topic in topics:
                wanted[cid] = topic


def _scan(path: Path, topics: frozenset[str], want_config: bool) -> LogScan:
    # a regular file of a bounded size only (no FIFO, device, link out of its folder)
    f, size = open_regular(path, limit=MAX_LOG_BYTES, what="a session log", root=path.parent)
    with f:
        head = f.read(8)
        if size == 0 or not head:
            raise LogFormatError(f"{shown(path)}: empty file, not an MCAP session log")
        if head != MCAP_MAGIC:
            raise LogFormatError(
                f"{shown(path)}: not an MCAP file (it does not start with MCAP magic)"
            )
        data = None
        if topics:  # read whole only once it is known to be MCAP
            data = head + f.read(size)
            size = len(data)
        meta: dict[str, str] | None = None
        start: dict[str, str] | None = None
        display: dict[str, str] | None = None
        end: dict[str, str] | None = None
        config: dict[str, Any] = {}
        channels: dict[int, str] = {}
        wanted: dict[int, str] = {}
        messages: dict[str, list[bytes]] = {t: [] for t in topics}
        dctx = zstandard.ZstdDecompressor()
        pos = 8
        clean = False  # the walk reached the data section's end
        while pos + 9 <= size:
            if data is not None:
                op, length = _U8_U64.unpack_from(data, pos)
            else:
                f.seek(pos)
                op, length = _U8_U64.unpack(f.read(9))
            body = pos + 9
            nxt = body + length
            if nxt > size:
                break  # the incomplete record a crash leaves
            if not 1 <= op <= OP_DATA_END:
                raise _Fallback("a record of no kind: damage")
            pos = nxt
            if op == OP_DATA_END:
                clean = True
                break
            if op == OP_METADATA or (op == OP_ATTACHMENT and want_config):
                if data is not None:
                    rec = memoryview(data)[body:nxt]
                else:
                    f.seek(body)
                    rec = f.read(length)
                if op == OP_METADATA:
                    name, p = _string(rec, 0)
                    values, _ = _map(rec, p)
                    if name == SESSION_METADATA and meta is None:
                        meta = values
                    elif name == START_METADATA and start is None:
                        start = values
                    elif name == DISPLAY_METADATA:
                        display = values
                    elif name == END_METADATA:
                        end = values
                else:
                    p = 16
                    name, p = _string(rec, p)
                    _, p = _string(rec, p)
                    (n,) = _U64.unpack_from(rec, p)
                    if name == CONFIG_ATTACHMENT:
                        try:
                            config = json.loads(bytes(rec[p + 8 : p + 8 + n]))
                        except ValueError:
                            config = {}
            elif op == OP_CHUNK and data is not None:
                _, _, usize, crc = _CHUNK.unpack_from(data, body)
                compression, p = _string(data, body + 28)
                (n,) = _U64.unpack_from(data, p)
                raw = memoryview(data)[p + 8 : p + 8 + n]
                if compression == "zstd":
                    records = dctx.decompress(bytes(raw), max_output_size=usize)
                elif compression == "":
                    records = raw
                else:
                    raise _Fallback(f"compression {compression!r}")
                if len(records) != usize or (crc and zlib.crc32(records) != crc):
                    raise _Fallback("a damaged chunk")
                _scan_records(records, 0, len(records), topics, channels, wanted, messages)
            elif op == OP_CHANNEL and data is not None:
                cid, _ = struct.unpack_from("<HH", data, body)
                topic, _ = _string(data, body + 4)
                channels[cid] = topic
                if topic in topics:
                    wanted[cid] = topic
            elif op == OP_MESSAGE and data is not None:
                _scan_records(data, body - 9, nxt, topics, channels, wanted, messages)
        if not clean and (topics or _ends_as_mcap(f, size)):
            raise _Fallback("the records' walk did not reach the end of the data")
    decoded = {t: _decode(raw) for t, raw in messages.items()}
    if meta is None:
        raise LogFormatError(
            f"{shown(path)}: an MCAP file but not a hitl_app session log"
            f" (no {SESSION_METADATA!r} metadata record)"
        )
    if not meta.get("layout", "").startswith(LAYOUT_NAME + "/"):
        raise LogFormatError(f"{shown(path)}: unknown log layout {meta.get('layout', '')!r}")
    if start is not None:
        meta = with_start(meta, start)
    meta = with_display(meta, display)
    return LogScan(path, meta, end, config, decoded)


def _ends_as_mcap(f, size: int) -> bool:
    f.seek(max(0, size - len(MCAP_MAGIC)))
    return f.read(len(MCAP_MAGIC)) == MCAP_MAGIC


def scan_log(path: str | Path, topics: Iterable[str] = (), *, config: bool = False) -> LogScan:
    """Read a session log's metadata, end record, optionally its config, and ``topics``.

    Parameters
    ----------
    path
        A session log, finished or crashed.
    topics
        Channels to decode (e.g. ``["/plant/state", "/control"]``); none: metadata only,
        every chunk skipped unread.
    config
        Also read the ``config.json`` attachment.

    Raises
    ------
    LogFormatError
        Empty, not MCAP, or not a hitl_app session log (one line).
    """
    path = Path(path)
    wanted = frozenset(topics)
    try:
        return _scan(path, wanted, config)
    except LogFormatError:
        raise
    except (_Fallback, struct.error, zstandard.ZstdError, ValueError, UnicodeDecodeError):
        data = read_session(path)
        return LogScan(
            path,
            data.metadata,
            data.end,
            data.config if config else {},
            {t: data.messages.get(t, []) for t in wanted},
            list(data.damage),
        )


def describe_log(path: str | Path) -> dict[str, Any]:
    """One line's worth about a session log, for lists (the console's recorded sessions):
    ``participant``, ``condition``, ``study``, ``duration_s`` (ticks times ``dt``),
    ``ended`` (:func:`~hitl_app.session.logfile.end_kind`) and ``end_reason``; ``error`` (one
    line) instead for a file that is no readable session log. Reads the metadata, the end
    record and the config; the ticks only of a crashed log (it has no end record)."""
    path = Path(path)
    try:
        scan = scan_log(path, config=True)
        if scan.end is None:
            scan = scan_log(path, (TICK_TOPIC,), config=True)
    except (LogFormatError, OSError) as err:
        return {"path": str(path), "error": str(err)}
    rate = scan.config.get("rate_hz", 25.0)
    dt = 1.0 / float(rate) if isinstance(rate, int | float) and rate > 0 else 0.04
    ticks: int | None = None
    if scan.end is not None:
        try:
            ticks = int(scan.end.get("ticks", ""))
        except ValueError:
            ticks = None
    else:
        ticks = len(scan.messages.get(TICK_TOPIC, []))
    m = scan.metadata
    return {
        "path": str(path),
        "study": m.get("study", ""),
        "participant": m.get("participant", ""),
        "session": m.get("session", ""),
        "condition": m.get("condition", ""),
        "ticks": ticks,
        "duration_s": None if ticks is None else ticks * dt,
        "ended": end_kind(scan.end),
        "end_reason": end_reason(scan.end),
    }
