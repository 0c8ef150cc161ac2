"""The MCAP file of one session, on the writer thread's side: the records written at open
(the ``hitl_app.session`` metadata, the config, the Foxglove layout, the channels), the
messages, the crash-safe flushing and the end record (:mod:`hitl_app.log.layout`)."""

from __future__ import annotations

import contextlib
import json
import math
import os
import platform
import time
from collections.abc import Mapping
from datetime import UTC, datetime
from importlib import metadata as importlib_metadata
from pathlib import Path
from typing import IO, Any

from mcap.writer import CompressionType, Writer

from hitl_app.log.encoding import _plain
from hitl_app.log.foxglove_layout import layout_json
from hitl_app.log.layout import (
    CONFIG_ATTACHMENT,
    END_METADATA,
    LAYOUT_METADATA,
    LAYOUT_VERSION,
    PROFILE,
    SESSION_METADATA,
    TICK_TOPIC,
)
from hitl_app.log.paths import SessionIds


def _versions() -> dict[str, str]:
    out = {"version.python": platform.python_version()}
    for dist in ("hitl-app", "numpy", "scipy", "mcap", "zstandard", "pydantic", "osqp", "viser"):
        try:
            out[f"version.{dist}"] = importlib_metadata.version(dist)
        except importlib_metadata.PackageNotFoundError:
            continue
    return out


def _config_bytes(config: Any) -> bytes:
    """The config as JSON bytes: a pydantic model, a JSON string, or a plain mapping."""
    if hasattr(config, "model_dump_json"):
        return config.model_dump_json(indent=2).encode()
    if isinstance(config, bytes):
        text = config.decode()
    elif isinstance(config, str):
        text = config
    else:
        text = json.dumps(config, indent=2, allow_nan=False, default=_plain)
    json.loads(text)  # a config that is not JSON is a programming error: fail at open
    return text.encode()


def _iso(ns: int) -> str:
    """Wall time ``ns`` (since the epoch) as ISO 8601 in UTC, to the millisecond."""
    return datetime.fromtimestamp(ns / 1e9, UTC).isoformat(timespec="milliseconds")


def session_metadata(
    ids: SessionIds,
    seed: int | None,
    origin_ns: int,
    versions: Mapping[str, str],
    extra: Mapping[str, str] | None = None,
) -> dict[str, str]:
    """The ``hitl_app.session`` record: layout, ids, seed, the open time (``origin_ns``, ns
    since the epoch), package versions and ``extra`` key-values, all strings. ``kind`` and
    ``attempt`` (what every exported row is) are ``trial`` and ``1`` unless ``extra`` says
    otherwise (the study runner and serve do for a practice and a redo)."""
    return {
        "layout": LAYOUT_VERSION,
        "study": str(ids.study),
        "participant": str(ids.participant),
        "session": str(ids.session),
        "condition": str(ids.condition or ""),
        "seed": "" if seed is None else str(seed),
        "kind": "trial",
        "attempt": "1",
        "start_time": _iso(origin_ns),
        "log_time_origin_ns": str(origin_ns),
        **versions,
        **{str(k): str(v) for k, v in (extra or {}).items()},
    }


class SessionLogFile:
    """The MCAP file of one session, on the thread's side of the queue: its channels, its
    messages and its crash-safe flushing (the module's *Crash safety*).

    The constructor creates ``path`` (mode ``"xb"``: it must not exist), writes the header,
    the ``hitl_app.session`` metadata, the config attachment and the channels, and flushes;
    if that fails, a file left empty (a full disk at open) is removed and the error raised.
    Then :meth:`write` adds a message, and first flushes (and fsyncs) if ``flush_period_s``
    of log time or wall time has passed and the message starts a new tick, so that a chunk
    holds whole ticks; :meth:`idle` flushes after a quiet period; :meth:`finish` writes the
    end record. One thread at a time uses it: the opener, then the writer thread.
    """

    def __init__(
        self,
        path: Path,
        *,
        library: str,
        metadata: Mapping[str, str],
        config_data: bytes,
        origin_ns: int,
        channels: Mapping[str, Mapping[str, Any]],
        flush_period_s: float,
        fsync: bool,
        chunk_size: int,
    ) -> None:
        self.path = path
        self.period = flush_period_s
        self._fsync = fsync
        self._channel_ids: dict[str, int] = {}
        self.counts: dict[str, int] = {}
        """Messages written per topic."""
        self.t_end_s = 0.0
        """The latest session time written, s."""
        self._file: IO[bytes] = open(path, "xb")  # noqa: SIM115 - closed by close()
        try:
            self._writer = Writer(
                self._file, chunk_size=chunk_size, compression=CompressionType.ZSTD
            )
            self._writer.start(profile=PROFILE, library=library)
            self._writer.add_metadata(SESSION_METADATA, dict(metadata))
            self._writer.add_attachment(
                create_time=origin_ns,
                log_time=origin_ns,
                name=CONFIG_ATTACHMENT,
                media_type="application/json",
                data=config_data,
            )
            # after the config, which a cut file must keep: Foxglove opens the log with its
            # panels (hitl_app.log.foxglove)
            self._writer.add_metadata(LAYOUT_METADATA, {"": layout_json()})
            for topic, schema in channels.items():
                self.register(topic, schema)
            self._sync()
        except BaseException as err:
            with contextlib.suppress(OSError):  # a full disk fails this flush too
                self._file.close()
            # the session never started: an empty file (a full disk at open) holds nothing,
            # do not leave it for the folder scans to trip over; a partial one is kept
            with contextlib.suppress(OSError):
                if path.stat().st_size == 0:
                    path.unlink()
            if isinstance(err, OSError) and not err.filename:
                raise OSError(err.errno, err.strerror, str(path)) from None
            raise
        self._dirty = False  # messages written since the last flush
        self._last_wall = time.monotonic()  # of the last flush
        self._last_t = -math.inf  # session time of the last flush (or of the first message)

    def register(self, topic: str, schema: Mapping[str, Any]) -> None:
        """Add the channel ``topic`` with its jsonschema ``schema``."""
        schema_id = self._writer.register_schema(
            name=str(schema["title"]),
            encoding="jsonschema",
            data=json.dumps(schema, separators=(",", ":")).encode(),
        )
        self._channel_ids[topic] = self._writer.register_channel(
            topic=topic, message_encoding="json", schema_id=schema_id
        )
        self.counts[topic] = 0

    def add_metadata(self, name: str, values: Mapping[str, str]) -> None:
        self._writer.add_metadata(name, values)

    def write(self, topic: str, t_s: float, data: bytes, offset_ns: int) -> None:
        """Add the encoded message ``data`` of ``topic`` at session time ``t_s`` (s), at log
        time ``offset_ns + round(t_s * 1e9)``, after a flush if one is due."""
        now = time.monotonic()
        if (
            self._dirty
            and t_s > self.t_end_s
            and (now - self._last_wall >= self.period or self.t_end_s - self._last_t >= self.period)
        ):
            # flush before the first message of a new tick, never inside one: a chunk holds
            # whole ticks, so a crash loses whole ticks (flushing after a tick's /plant/state
            # left a recovered log with one more state than controls and estimates: 273 ticks
            # by the end record, 272 replayed)
            self._sync()
            self._dirty = False
            self._last_wall = now
            self._last_t = self.t_end_s
        log_time = max(0, offset_ns + round(t_s * 1e9))
        self._writer.add_message(
            self._channel_ids[topic], log_time, data, log_time, self.counts[topic]
        )
        self.counts[topic] += 1
        self.t_end_s = max(self.t_end_s, t_s)
        self._dirty = True
        if self._last_t == -math.inf:
            self._last_t = t_s

    def idle(self) -> None:
        """The queue stayed empty for a period (paused, or the end): flush if due."""
        if self._dirty and time.monotonic() - self._last_wall >= self.period:
            self._sync()
            self._dirty = False
            self._last_wall = time.monotonic()
            self._last_t = self.t_end_s

    def _sync(self) -> None:
        self._writer.flush()
        if self._fsync:
            os.fsync(self._file.fileno())

    def finish(self, *, reason: str, ticks: int | None) -> None:
        """Write the end record (``ticks`` by default the ``/plant/state`` messages) and
        the summary and index; fsync."""
        messages = sum(self.counts.values())
        end = {
            "reason": reason,
            "ticks": str(self.counts.get(TICK_TOPIC, 0) if ticks is None else ticks),
            "messages": str(messages),
            "t_end_s": repr(self.t_end_s),
            "end_time": datetime.now(UTC).isoformat(timespec="milliseconds"),
        }
        self._writer.flush()
        self._writer.add_metadata(END_METADATA, end)
        self._writer.finish()
        self._file.flush()
        if self._fsync:
            os.fsync(self._file.fileno())

    def close(self) -> None:
        """Close the file (on a full disk its last flush can fail: OSError)."""
        self._file.close()
