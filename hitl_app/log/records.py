"""The one MCAP parser of session logs: records, chunks and the summary, finished or crashed.

:func:`read_raw` reads the records of a log: a finished file through its summary's indexes,
a crashed one (or one whose summary is damaged) by its records' own boundaries, stopping at
the incomplete record a crash leaves. A damaged chunk or record is skipped and noted as a
:class:`Damage`; everything else is read. Chunks are parsed with ``struct`` on the
decompressed bytes (about 20x faster than mcap's generic reader); with ``topics`` only those
channels' messages are kept, and with ``metadata_only`` no chunk is read at all (a folder
scan: the summary and the indexed metadata records, or a walk that seeks past each chunk).
A file that is no hitl_app session log raises :class:`hitl_app.errors.LogFormatError` with
one line. The records are mcap's own types (:mod:`mcap.records`).
"""

from __future__ import annotations

import struct
import threading
import zlib
from dataclasses import dataclass, field
from pathlib import Path
from typing import NamedTuple

import zstandard
from mcap.records import Attachment, Channel, Header, Metadata, Schema

from hitl_app.errors import LogFormatError
from hitl_app.files import MAX_LOG_BYTES, open_regular, shown
from hitl_app.log.layout import LAYOUT_NAME, LAYOUT_NUMBER, LAYOUT_VERSION, SESSION_METADATA

MCAP_MAGIC = b"\x89MCAP0\r\n"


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


class Message(NamedTuple):
    """One message record (the fields of :class:`mcap.records.Message`). A plain tuple of
    numbers and bytes, which the garbage collector stops tracking: a log's 27,000 of them
    do not slow every collection while their JSON is decoded."""

    channel_id: int
    log_time: int
    data: bytes
    publish_time: int
    sequence: int


@dataclass
class RawLog:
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


_LOCAL = threading.local()


def _zstd() -> zstandard.ZstdDecompressor:
    """This thread's decompressor (one per chunk costs more than the chunk; one object may not
    serve two threads at once)."""
    d = getattr(_LOCAL, "zstd", None)
    if d is None:
        d = _LOCAL.zstd = zstandard.ZstdDecompressor()
    return d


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
            records = _zstd().decompress(records, max_output_size=usize)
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


def _repaired(raw: RawLog, data: bytes, pos: int, length: int) -> int:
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


_RECORD_HEAD = struct.Struct("<BQ")
_MESSAGE_HEAD = struct.Struct("<HIQQ")
_CHANNEL_ID = struct.Struct("<H")


def _read_chunk(raw: RawLog, data: bytes, pos: int, length: int, wanted) -> None:
    """The schemas, channels and messages of the chunk record at ``pos`` into ``raw``, all of
    them or none (a damaged chunk is noted in ``raw.damage``). Messages are parsed with
    ``struct`` on the decompressed records, about 20x faster than the generic reader (replay
    reads 18,000 messages for 120 s); ``wanted(channel_id)`` says which to keep (None: all)."""
    o, end = pos + 9, pos + 9 + length
    t0 = t1 = None
    try:
        t0, t1 = struct.unpack_from("<QQ", data, o)
        records, t0, t1 = _chunk_records(data, o, end)
        found: list = []
        messages: list[Message] = []
        q, stop = 0, len(records)
        head, message_head = _RECORD_HEAD.unpack_from, _MESSAGE_HEAD.unpack_from
        channel_id = _CHANNEL_ID.unpack_from
        while q < stop:
            if q + 9 > stop:
                raise _Bad("record past the end of its chunk")
            op, n = head(records, q)
            body, q = q + 9, q + 9 + n
            if q > stop:
                raise _Bad("record past the end of its chunk")
            if op == _OP_MESSAGE:
                if wanted is None or wanted(channel_id(records, body)[0]):
                    cid, sequence, log_time, publish_time = message_head(records, body)
                    messages.append(
                        Message(cid, log_time, records[body + 22 : q], publish_time, sequence)
                    )
            elif op in (_OP_SCHEMA, _OP_CHANNEL):
                found.append(_record(records, op, body, q))
    except (_Bad, struct.error, UnicodeDecodeError) as err:
        raw.damage.append(Damage(pos, 9 + length, str(err) or "chunk unreadable", t0, t1))
        return
    raw.messages.extend(messages)
    for rec in found:
        if isinstance(rec, Schema):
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


def _read_records(raw: RawLog, data: bytes, wanted) -> None:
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


def _keep(raw: RawLog, rec, wanted) -> None:
    if isinstance(rec, Header):
        raw.header = raw.header or rec
    elif isinstance(rec, Schema):
        raw.schemas.setdefault(rec.id, rec)
    elif isinstance(rec, Channel):
        raw.channels.setdefault(rec.id, rec)
    elif isinstance(rec, Message):
        if wanted is None or wanted(rec.channel_id):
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


def _read_summary(data: bytes, base: int = 0) -> _Summary | None:
    """The summary section of a finished file, CRC-checked; None when absent or damaged.

    ``data`` is the file from offset ``base`` to its end (the whole file by default)."""
    size, tail = len(data), len(MCAP_MAGIC) + 9 + 20
    if base + size < len(MCAP_MAGIC) + tail or data[-len(MCAP_MAGIC) :] != MCAP_MAGIC:
        return None
    footer = size - tail
    op, n, start, _, crc = struct.unpack_from("<BQQQI", data, footer)
    if op != _OP_FOOTER or n != 20 or not len(MCAP_MAGIC) <= start < base + footer:
        return None
    start -= base
    if start < 0:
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


def _read_indexed(raw: RawLog, data: bytes, summary: _Summary, wanted) -> None:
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


def read_raw(path: Path, topics: set[str] | None = None, *, metadata_only: bool = False) -> RawLog:
    """The records of ``path``; :class:`LogFormatError` if it is no hitl_app session log.

    With ``topics``, only those topics' messages are kept. A finished file is read through
    its summary's indexes; a crashed one, or one whose summary is damaged, by its records'
    boundaries. Either way a damaged chunk (CRC mismatch, undecodable) or record is skipped
    and noted in ``damage``, and everything else is read.

    ``metadata_only``: no message is read and no chunk decompressed. The header, the metadata
    records and the attachments are read at their indexed offsets (a finished file) or by a
    walk that seeks past every chunk (a crashed one), so a folder of long logs scans in
    milliseconds; a damaged chunk is then not seen (``damage`` stays empty). Anything the
    walk does not expect (a broken record boundary) falls back to the full read.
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
        raw = _read_metadata(f, size) if metadata_only else None
        if raw is None:
            f.seek(len(MCAP_MAGIC))
            raw = _read_data(head + f.read(size), topics)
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


def _read_data(data: bytes, topics: set[str] | None) -> RawLog:
    """The records of a whole file's bytes (:func:`read_raw`)."""
    raw = RawLog()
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
        chosen = None  # every channel is known: a set lookup per message
        if topics is not None:
            chosen = {
                cid for cid, ch in summary.channels.items() if ch.topic in topics
            }.__contains__
        _read_indexed(raw, data, summary, chosen)
    else:
        _read_records(raw, data, wanted)
    raw.messages.sort(key=lambda m: m.log_time)  # stable: ties keep the file order
    return raw


def _no_message(channel_id: int) -> bool:
    return False


def _read_at(f, offset: int, size: int) -> tuple[int, bytes] | None:
    """The opcode and body of the record at ``offset`` of an open file; None when it does not
    fit in the file (the incomplete record a crash leaves)."""
    if offset + 9 > size:
        return None
    f.seek(offset)
    op, n = struct.unpack("<BQ", f.read(9))
    if offset + 9 + n > size:
        return None
    return op, f.read(n)


def _read_metadata(f, size: int) -> RawLog | None:
    """Header, metadata records and attachments without reading a chunk (:func:`read_raw`'s
    ``metadata_only``); None when the file needs the full read."""
    raw = RawLog()
    tail = len(MCAP_MAGIC) + 9 + 20
    try:
        summary = None
        if size >= len(MCAP_MAGIC) + tail:
            f.seek(size - tail)
            end = f.read(tail)
            op, n, start, _, _ = struct.unpack_from("<BQQQI", end)
            if end[-len(MCAP_MAGIC) :] == MCAP_MAGIC and op == _OP_FOOTER and n == 20:
                if len(MCAP_MAGIC) <= start < size - tail:
                    f.seek(start)
                    summary = _read_summary(f.read(size - start), base=start)
        if summary is not None:
            raw.schemas.update(summary.schemas)
            raw.channels.update(summary.channels)
            offsets = [len(MCAP_MAGIC), *sorted(summary.records)]
            for offset in offsets:
                rec = _read_at(f, offset, size)
                if rec is None or rec[0] not in (_OP_HEADER, _OP_METADATA, _OP_ATTACHMENT):
                    return None
                _keep(raw, _record(rec[1], rec[0], 0, len(rec[1])), _no_message)
            return raw
        # a crashed file: its records in memory (one read; a seek per record costs more),
        # walked by their boundaries without opening a chunk
        raw.truncated = True
        f.seek(0)
        data = f.read(size)
        size = len(data)
        head = _RECORD_HEAD.unpack_from
        pos = len(MCAP_MAGIC)
        keep = (_OP_HEADER, _OP_SCHEMA, _OP_CHANNEL, _OP_METADATA, _OP_ATTACHMENT)
        while pos + 9 <= size:
            op, n = head(data, pos)
            if not 1 <= op <= 0x0F:
                return None  # damage: the full read resynchronises
            end = pos + 9 + n
            if end > size:
                break  # the incomplete last record of a crash
            if op == _OP_DATA_END or op == _OP_FOOTER:
                raw.truncated = data[-len(MCAP_MAGIC) :] != MCAP_MAGIC
                return raw
            if op in keep:
                _keep(raw, _record(data, op, pos + 9, end), _no_message)
            pos = end
        if data[-len(MCAP_MAGIC) :] == MCAP_MAGIC:
            return None  # ends as a finished file but the walk did not reach its end
        return raw
    except (_Bad, struct.error, UnicodeDecodeError):
        return None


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
