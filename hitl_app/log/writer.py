"""The session log's writer: one background thread per session, fed by a queue.

:class:`SessionLogWriter` is what the loop holds: :meth:`~SessionLogWriter.log` puts a
message on the queue (about a microsecond); the thread encodes it
(:mod:`hitl_app.log.encoding`) and writes it into the session's MCAP file
(:class:`hitl_app.log.file.SessionLogFile`), flushing whole ticks every ``flush_period_s``.
"""

from __future__ import annotations

import atexit
import math
import queue
import threading
import time
from collections.abc import Mapping
from pathlib import Path
from types import TracebackType
from typing import Any

from hitl_app.errors import SessionLogError
from hitl_app.log.encoding import encode_message
from hitl_app.log.file import SessionLogFile, _config_bytes, _iso, _versions, session_metadata
from hitl_app.log.layout import CHANNELS, EVENTS_TOPIC, LOG_LEVELS, START_METADATA
from hitl_app.log.paths import SessionIds, session_log_path

_ADD_CHANNEL = object()
_METADATA = object()
_CLOSE = object()


class SessionLogWriter:
    """Writes one session's MCAP log from a background thread.

    ``log(topic, t_s, fields)`` only queues the message; the thread serialises it (JSON,
    non-finite values dropped into ``nonfinite``), writes it into zstd chunks and flushes and
    fsyncs every ``flush_period_s`` of log or wall time. An error on the thread is raised by
    the next :meth:`log`, :meth:`add_channel` or :meth:`close` as :class:`SessionLogError`.

    Parameters
    ----------
    path
        The file to create; it must not exist (opened with mode ``"xb"``). Use
        :meth:`create` to build a safe, free name inside a sessions directory.
    ids
        The study, participant, session and condition written to the ``hitl_app.session``
        metadata.
    config
        The full session config (pydantic model, JSON string or mapping), attached as
        ``config.json`` at open.
    seed
        Seed of the session's random draws, recorded in the metadata.
    channels
        Topic -> jsonschema registered at open; :data:`CHANNELS` by default.
    extra_metadata
        More string key-values for the ``hitl_app.session`` record.
    flush_period_s
        Largest log time and wall time between two flushes (and fsyncs), s.
    fsync
        Call ``os.fsync`` after each flush (protects against power loss, not only kill).
    chunk_size
        Upper bound of a chunk before the period ends, bytes.

    Examples
    --------
    >>> ids = SessionIds(study="s", participant="P01", session=1, condition="adaptive")
    >>> with SessionLogWriter.create("sessions", ids, config={}) as log:  # doctest: +SKIP
    ...     log.log("/control", 0.04, {"u_h": 0.1, "u_a": -0.2})
    """

    def __init__(
        self,
        path: str | Path,
        *,
        ids: SessionIds,
        config: Any,
        seed: int | None = None,
        channels: Mapping[str, Mapping[str, Any]] = CHANNELS,
        extra_metadata: Mapping[str, str] | None = None,
        flush_period_s: float = 0.5,
        fsync: bool = True,
        chunk_size: int = 1024 * 1024,
    ) -> None:
        if not flush_period_s > 0:
            raise SessionLogError(f"flush_period_s must be > 0, got {flush_period_s}")
        config_data = _config_bytes(config)
        self.path = Path(path)
        self._flush_period_s = float(flush_period_s)
        self._origin_ns = time.time_ns()
        self._offset_ns = self._origin_ns  # wall time of session time 0 (see set_clock)
        self._started = False
        self._topics: set[str] = set(channels)
        self._queue: queue.SimpleQueue[tuple[Any, Any, Any, Any]] = queue.SimpleQueue()
        self._error: BaseException | None = None
        self._error_lock = threading.Lock()
        self._closed = False
        versions = _versions()
        self._file = SessionLogFile(
            self.path,
            library=f"hitl_app/{versions.get('version.hitl-app', '?')}",
            metadata=session_metadata(ids, seed, self._origin_ns, versions, extra_metadata),
            config_data=config_data,
            origin_ns=self._origin_ns,
            channels=channels,
            flush_period_s=self._flush_period_s,
            fsync=fsync,
            chunk_size=chunk_size,
        )
        self._thread = threading.Thread(target=self._run, name="session-log", daemon=True)
        self._thread.start()
        atexit.register(self._close_at_exit)

    @property
    def thread_id(self) -> int | None:
        """The writer thread's OS thread id (for its scheduling priority)."""
        return self._thread.native_id

    @classmethod
    def create(cls, sessions_dir: str | Path, ids: SessionIds, **kwargs: Any) -> SessionLogWriter:
        """A writer on a new file in ``sessions_dir`` named by :func:`session_log_path`.

        The directory is created if needed. If another process takes the name between the
        check and the exclusive open, the next suffix is tried. ``kwargs`` go to the
        constructor.
        """
        directory = Path(sessions_dir)
        directory.mkdir(parents=True, exist_ok=True)
        for _ in range(1000):
            path = session_log_path(directory, ids)
            try:
                return cls(path, ids=ids, **kwargs)
            except FileExistsError:
                continue
        raise SessionLogError(f"no free log name in {directory} for {path.name}")

    # ----------------------------------------------------------------- caller side
    def log(self, topic: str, t_s: float, fields: Mapping[str, Any]) -> None:
        """Queue one message of ``topic`` at session time ``t_s`` (s); cheap, never blocks.

        ``fields`` (field -> value; numpy values allowed) is handed over: do not mutate it
        afterwards. Raises :class:`SessionLogError` for an unknown topic, a non-finite
        ``t_s``, a closed writer, or an error the thread met since the last call.
        """
        if self._error is not None:
            self._raise_error()
        if topic not in self._topics or self._closed:
            raise SessionLogError(
                "log() after close()"
                if self._closed
                else f"unknown topic {topic!r}: declare it in CHANNELS or with add_channel()"
            )
        if not math.isfinite(t_s):
            raise SessionLogError(f"{topic}: t_s must be finite, got {t_s}")
        self._queue.put((topic, t_s, fields, self._offset_ns))

    def log_event(
        self, t_s: float, message: str, *, level: str = "info", name: str = "hitl_app"
    ) -> None:
        """Log a ``foxglove.Log`` message on ``/events`` (level: debug, info, warning, ...).

        Its ``timestamp`` is its log time; ``file`` and ``line``, required by the schema, are
        ``""`` and ``0`` (an event of the session, not of a source line)."""
        if level not in LOG_LEVELS:
            raise SessionLogError(f"level must be one of {list(LOG_LEVELS)}, got {level!r}")
        offset = self._offset_ns
        stamp = max(0, offset + round(t_s * 1e9)) if math.isfinite(t_s) else offset
        fields = {
            "timestamp": {"sec": stamp // 1_000_000_000, "nsec": stamp % 1_000_000_000},
            "level": LOG_LEVELS[level],
            "message": str(message),
            "name": str(name),
            "file": "",
            "line": 0,
        }
        self.log(EVENTS_TOPIC, t_s, fields)

    def set_clock(self, t_s: float, wall_ns: int | None = None, *, start: bool = False) -> None:
        """From now on, session time ``t_s`` is at wall time ``wall_ns`` (ns since the epoch;
        now by default): messages logged after the call get
        ``log_time = wall_ns + round((t - t_s) * 1e9)``.

        With ``start`` (a live session's first tick), the first such call also writes the
        ``hitl_app.session_start`` record: the start time, the log-time origin (the wall time
        of ``t = 0``) and the time waited since the open. Other calls (events before the
        first tick, after a pause or skipped deadlines) keep log time on the wall clock.
        Cheap; call it from the thread that logs the tick.
        """
        if not math.isfinite(t_s):
            raise SessionLogError(f"set_clock: t_s must be finite, got {t_s}")
        wall = time.time_ns() if wall_ns is None else int(wall_ns)
        self._offset_ns = wall - round(t_s * 1e9)
        if start and not self._started:
            self._started = True
            origin = self._offset_ns
            self._put_metadata(
                START_METADATA,
                {
                    "start_time": _iso(origin),
                    "log_time_origin_ns": str(origin),
                    "waited_s": f"{(origin - self._origin_ns) / 1e9:.6f}",
                },
            )

    @property
    def log_time_offset_ns(self) -> int:
        """The wall time of session time 0 in force (ns since the epoch): the open time until
        :meth:`set_clock` moves it."""
        return self._offset_ns

    def add_metadata(self, name: str, values: Mapping[str, str]) -> None:
        """One more metadata record (string values), written in order with the messages
        (``hitl_app.display`` at a live session's end)."""
        self._put_metadata(name, values)

    def _put_metadata(self, name: str, values: Mapping[str, str]) -> None:
        if self._error is not None:
            self._raise_error()
        if self._closed:
            raise SessionLogError(f"metadata {name!r} after close()")
        self._queue.put((_METADATA, name, {str(k): str(v) for k, v in values.items()}, None))

    def add_channel(self, topic: str, schema: Mapping[str, Any]) -> None:
        """Register one more channel; ``schema`` is a jsonschema with ``title`` and ``properties``.

        Build it with :func:`channel_schema` to get the reserved ``t`` and ``nonfinite``.
        """
        if self._error is not None:
            self._raise_error()
        if self._closed:
            raise SessionLogError("add_channel() after close()")
        if topic in self._topics:
            raise SessionLogError(f"channel {topic!r} is already registered")
        if not isinstance(schema.get("title"), str) or not isinstance(
            schema.get("properties"), Mapping
        ):
            raise SessionLogError(f"schema of {topic!r} needs a 'title' and 'properties'")
        self._topics.add(topic)
        self._queue.put((_ADD_CHANNEL, topic, schema, None))

    def close(self, reason: str = "completed", *, ticks: int | None = None) -> None:
        """Write the end record (reason, ticks, end time), finish the file and stop the thread.

        ``ticks`` defaults to the number of ``/plant/state`` messages. Idempotent. Raises
        :class:`SessionLogError` if the thread met an error that was not reported yet.
        """
        if not self._closed:
            self._closed = True
            atexit.unregister(self._close_at_exit)
            self._queue.put((_CLOSE, str(reason), ticks, None))
            self._thread.join()
        if self._error is not None:
            self._raise_error()

    def __enter__(self) -> SessionLogWriter:
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        if exc_type is None:
            self.close("completed")
            return
        try:
            self.close(f"exception: {exc_type.__name__}: {exc}")
        except SessionLogError:
            pass  # the exception in flight is the one to see

    def _raise_error(self) -> None:
        with self._error_lock:
            err, self._error = self._error, None
        if err is not None:
            raise SessionLogError(f"session log {self.path.name}: {err}") from err

    def _close_at_exit(self) -> None:
        try:
            self.close("interpreter exit")
        except SessionLogError:
            pass

    # ----------------------------------------------------------------- thread side
    def _report(self, err: BaseException) -> None:
        with self._error_lock:
            if self._error is None:
                self._error = err

    def _run(self) -> None:
        file, get, period = self._file, self._queue.get, self._flush_period_s
        broken = False  # after an I/O error nothing more is written
        while True:
            try:
                topic, a, b, offset = get(timeout=period)
            except queue.Empty:
                topic = None
            if topic is _CLOSE:
                if not broken:
                    try:
                        file.finish(reason=a, ticks=b)
                    except Exception as err:  # noqa: BLE001 - reported to the caller
                        self._report(err)
                try:
                    file.close()  # on a full disk this flush fails too
                except OSError as err:
                    self._report(err)
                return
            if broken:
                continue
            try:
                if topic is _ADD_CHANNEL:
                    file.register(a, b)
                elif topic is _METADATA:
                    file.add_metadata(a, b)
                elif topic is not None:
                    try:
                        data = encode_message(a, b)
                    except (TypeError, ValueError) as err:
                        self._report(SessionLogError(f"{topic} at t={a}: {err}; message dropped"))
                        continue
                    file.write(topic, a, data, offset)
                else:
                    file.idle()
            except Exception as err:  # noqa: BLE001 - reported to the caller
                broken = True
                self._report(err)
