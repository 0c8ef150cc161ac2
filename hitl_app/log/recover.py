"""Recovery of a crashed or damaged log: an indexed, finished copy that any MCAP reader opens,
and the copy of a log's records that the Foxglove export starts from (:func:`copy_records`)."""

from __future__ import annotations

import contextlib
import json
import math
from pathlib import Path

from mcap.records import Metadata
from mcap.writer import CompressionType, Writer

from hitl_app.log.layout import END_METADATA, TICK_TOPIC
from hitl_app.log.meaning import describe_damage, format_ranges, missing_ranges
from hitl_app.log.paths import free_path
from hitl_app.log.records import Message, RawLog, read_raw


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
    raw = read_raw(path)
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


def copy_records(writer: Writer, raw: RawLog, *, extra_metadata=(), skip=()) -> dict[int, int]:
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


def _write_copy(target: Path, path: Path, raw: RawLog, ends: list[Metadata]) -> None:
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
