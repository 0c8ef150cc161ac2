"""Session logs as tidy tables: Parquet or CSV files, and pandas DataFrames for notebooks.

One table per channel; a row is a message (one per tick on the per-tick channels); the
columns are

- ``study``, ``participant``, ``session``, ``condition``: the session's ids (the same in every
  row, so that the tables of many sessions concatenate; pandas reads them as categories);
- ``kind``, ``attempt``, ``ended``: what the session is (:func:`row_meaning`): ``practice`` or
  ``trial``; 1 for the first log of a study step, 2, 3, ... for its redo after an abort or a
  crash (an aborted trial and its redo share ``session``, not ``attempt``); how it ended,
  ``completed``, ``aborted`` or ``crashed``. The trials of a study are
  ``df[(df.kind == "trial") & (df.ended == "completed")]``;
- ``t``: session time, s (ticks times ``dt``, pauses not counted); ``log_time``: wall time of
  the message (UTC, ns; :mod:`hitl_app.session.log`);
- the channel's fields, in its schema's order. A number, integer, boolean or string field is
  one column. A list of numbers with a fixed length is one column per element, named
  ``field.name`` when the schema's unit list names the elements (``x.d_m``, ``x.d_v``,
  ``x.psi``; ``vehicle.x``, ``vehicle.y``), else ``field.0``, ``field.1``, ... A list of
  strings (``flags``) stays a list column (joined by ``;`` in CSV). A nested object is
  flattened (``timestamp.sec``). A value the log dropped as non-finite (:mod:`log
  <hitl_app.session.log>`), or absent, is null (NaN in pandas); ``nonfinite`` names them.

Units: each column's unit and description come from the channel's JSON schema (the
description ends with ``[unit]``). Parquet keeps them as the column's field metadata
(``unit``, ``description``) and the session's metadata, end record and channel as the file's
schema metadata (key ``hitl_app``, JSON). CSV gets a sidecar ``STEM.columns.csv`` (column,
type, unit, description) beside each table.

Files: ``OUT/<channel>/<log stem>.parquet`` (``OUT/plant_state/..._adaptive.parquet``), so that
one channel of every session of a study is one folder (a channel without messages gets no
file): ``pandas.read_parquet(OUT /
"control")`` reads them as one DataFrame. ``OUT/<log stem>.session.json`` holds the session's
metadata, end record and config. Existing files are never overwritten: an export that would
write one writes nothing (:class:`ExportError`).

The messages' JSON is parsed by Arrow's reader with a schema derived from the channel's JSON
schema (:func:`arrow_schema`), not by Python: a 120 s session (27,000 messages) exports in
well under a second (``hitl-app bench --only export``).

pyarrow is imported here, never by the session's loop, the simulation or the maths.
"""

from __future__ import annotations

import io
import json
import re
import time
from collections.abc import Iterable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.csv as pacsv
import pyarrow.json as pajson
import pyarrow.parquet as pq

from hitl_app.errors import HitlError, LogFormatError
from hitl_app.session.logfile import (
    ENDINGS,
    KINDS,
    RowMeaning,
    SessionPayloads,
    ended_of,
    read_payloads,
    row_meaning,
)

FORMATS = ("parquet", "csv", "foxglove")
Format = Literal["parquet", "csv", "foxglove"]
ID_COLUMNS = ("study", "participant", "session", "condition")
MEANING_COLUMNS = ("kind", "attempt", "ended")
__all__ = [
    "ENDINGS",
    "KINDS",
    "ExportError",
    "RowMeaning",
    "Session",
    "ended_of",
    "export_sessions",
    "read_session",
    "row_meaning",
    "topic_table",
]
_UNIT = re.compile(r"\[([^\[\]]*)\]\s*$")
_SLUG = re.compile(r"[^A-Za-z0-9_-]+")


class ExportError(HitlError, ValueError):
    """An export that cannot be done as asked (the message says why, in one line)."""


# --------------------------------------------------------------------------- schema -> arrow
def _arrow_type(prop: Mapping[str, Any]) -> pa.DataType | None:
    kind = prop.get("type")
    if kind == "number":
        return pa.float64()
    if kind == "integer":
        return pa.int64()
    if kind == "boolean":
        return pa.bool_()
    if kind == "string":
        return pa.string()
    if kind == "array":
        item = _arrow_type(prop.get("items", {}))
        return pa.list_(item) if item is not None else None
    if kind == "object":
        fields = [
            pa.field(name, t)
            for name, sub in prop.get("properties", {}).items()
            if (t := _arrow_type(sub)) is not None
        ]
        return pa.struct(fields) if fields else None
    return None  # no single type: left to Arrow's inference


def arrow_schema(schema: Mapping[str, Any]) -> pa.Schema:
    """The Arrow schema the messages of a channel are parsed with, from its JSON schema
    (number float64, integer int64, boolean, string, array of those as a list, object as a
    struct); a field of no single type is left out (Arrow infers it)."""
    fields = [
        pa.field(name, t)
        for name, prop in schema.get("properties", {}).items()
        if (t := _arrow_type(prop)) is not None
    ]
    return pa.schema(fields)


def _unit_and_text(prop: Mapping[str, Any]) -> tuple[str, str]:
    text = str(prop.get("description", ""))
    m = _UNIT.search(text)
    return (m.group(1).strip(), text[: m.start()].strip()) if m else ("", text)


def _element_names(units: str) -> list[tuple[str | None, str]]:
    """``"d_m m, d_v m, psi rad"`` -> [("d_m", "m"), ...]; ``"input/m, input/rad"`` ->
    [(None, "input/m"), (None, "input/rad")]."""
    out: list[tuple[str | None, str]] = []
    for part in (p.strip() for p in units.split(",")):
        words = part.split()
        out.append((words[0], " ".join(words[1:])) if len(words) >= 2 else (None, part))
    return out


@dataclass(frozen=True)
class Column:
    """A column of an exported table: its name, unit and description."""

    name: str
    unit: str
    description: str


# --------------------------------------------------------------------------- one table
def _constant(value: str, n: int) -> pa.Array:
    return pa.DictionaryArray.from_arrays(pa.array([0] * n, pa.int32()), [value])


def _ids(meta: Mapping[str, str], n: int) -> list[tuple[str, pa.Array]]:
    return [(key, _constant(str(meta.get(key, "")), n)) for key in ID_COLUMNS]


_MEANING_TEXT = {
    "kind": "practice or trial",
    "attempt": "1 for a step's first log, 2, 3, ... for its redo",
    "ended": "how the session ended: completed, aborted or crashed",
}


def _meaning(rm: RowMeaning, n: int) -> list[tuple[Column, pa.Array]]:
    return [
        (Column("kind", "", _MEANING_TEXT["kind"]), _constant(rm.kind, n)),
        (Column("attempt", "1", _MEANING_TEXT["attempt"]), pa.array([rm.attempt] * n, pa.int64())),
        (Column("ended", "", _MEANING_TEXT["ended"]), _constant(rm.ended, n)),
    ]


def _split_vector(
    name: str, col: pa.ChunkedArray, unit: str, text: str
) -> list[tuple[Column, pa.Array]] | None:
    """A list<double> column as one column per element, if every non-null list has the
    length the unit list gives (or, with one unit for all, one common length)."""
    lengths = pc.list_value_length(col)
    lo, hi = pc.min(lengths).as_py(), pc.max(lengths).as_py()
    elements = _element_names(unit)
    if len(elements) > 1:
        n = len(elements)
        if lo is not None and (lo != n or hi != n):
            return None
    else:
        if lo is None or lo != hi:
            return None
        n = lo
        elements = [(None, elements[0][1] if elements else "")] * n
    out = []
    for i, (elem, elem_unit) in enumerate(elements):
        label = elem if elem is not None else str(i)
        values = pc.list_element(col, i) if lo is not None else pa.nulls(len(col), pa.float64())
        out.append((Column(f"{name}.{label}", elem_unit, f"{text} [{i}]"), values))
    return out


def topic_table(data: SessionPayloads, topic: str) -> pa.Table:
    """The tidy table of one channel of a session (see the module docstring).

    Raises
    ------
    ExportError
        ``topic`` is not a channel of the log.
    LogFormatError
        A message is not a JSON object of the channel's schema.
    """
    if topic not in data.messages:
        known = ", ".join(data.messages) or "none"
        raise ExportError(f"no channel {topic!r} in {data.path.name}; it has {known}")
    schema = data.schemas.get(topic, {})
    props: Mapping[str, Any] = schema.get("properties", {})
    msgs = data.messages[topic]
    n = len(msgs)
    parsed: pa.Table
    explicit = arrow_schema(schema)
    if n:
        try:
            parsed = pajson.read_json(
                io.BytesIO(b"\n".join(m.data for m in msgs)),
                read_options=pajson.ReadOptions(use_threads=False, block_size=1 << 24),
                parse_options=pajson.ParseOptions(
                    explicit_schema=explicit,
                    unexpected_field_behavior="infer",
                    newlines_in_values=False,
                ),
            )
        except pa.ArrowInvalid as err:
            raise LogFormatError(
                f"{data.path}: a message on {topic} does not parse as its schema says ({err})"
            ) from None
        if parsed.num_rows != n:
            raise LogFormatError(f"{data.path}: {topic} has a message that is not one object")
    else:
        parsed = explicit.empty_table()
    columns: list[tuple[Column, pa.Array | pa.ChunkedArray]] = [
        (Column(k, "", f"session {k}"), v) for k, v in _ids(data.metadata, n)
    ]
    rm = row_meaning(data.path, data.metadata, data.end)
    columns += _meaning(rm, n)
    t_unit, t_text = _unit_and_text(props.get("t", {}))
    t_col = parsed.column("t") if "t" in parsed.column_names else pa.nulls(n, pa.float64())
    columns.append((Column("t", t_unit or "s", t_text or "session time"), t_col))
    log_ns = pa.array([m.log_time for m in msgs], pa.int64()).cast(pa.timestamp("ns", tz="UTC"))
    columns.append((Column("log_time", "ns", "wall time of the message (UTC)"), log_ns))
    for name in parsed.column_names:
        if name == "t":
            continue
        col = parsed.column(name)
        prop = props.get(name, {})
        unit, text = _unit_and_text(prop)
        kind = col.type
        if pa.types.is_struct(kind):
            for i, sub in enumerate(kind):
                sub_unit, sub_text = _unit_and_text(prop.get("properties", {}).get(sub.name, {}))
                columns.append(
                    (
                        Column(f"{name}.{sub.name}", sub_unit, sub_text or text),
                        pc.struct_field(col, [i]),
                    )
                )
            continue
        if pa.types.is_list(kind) and pa.types.is_floating(kind.value_type):
            split = _split_vector(name, col, unit, text)
            if split is not None:
                columns.extend(split)
                continue
        columns.append((Column(name, unit, text), col))
    fields = [
        pa.field(
            c.name,
            v.type,
            metadata={"unit": c.unit, "description": c.description},
        )
        for c, v in columns
    ]
    meta = {
        "topic": topic,
        "schema": str(schema.get("title", "")),
        "source": data.path.name,
        "metadata": data.metadata,
        "end": data.end,
        "crashed": data.end is None,
        "damaged": bool(data.damage),
        "kind": rm.kind,
        "attempt": rm.attempt,
        "ended": rm.ended,
        "notes": list(rm.notes),
    }
    return pa.Table.from_arrays(
        [v for _, v in columns],
        schema=pa.schema(fields, metadata={"hitl_app": json.dumps(meta)}),
    )


def columns_of(table: pa.Table) -> list[Column]:
    """The columns of an exported table with their units (from the field metadata)."""
    out = []
    for f in table.schema:
        meta = f.metadata or {}
        out.append(
            Column(
                f.name,
                meta.get(b"unit", b"").decode(),
                meta.get(b"description", b"").decode(),
            )
        )
    return out


# --------------------------------------------------------------------------- the loader
@dataclass
class Session:
    """A session log opened for analysis: ``to_pandas(topic)`` per channel.

    >>> import hitl_app  # doctest: +SKIP
    >>> s = hitl_app.read_session("sessions/adhoc_P01_1_adaptive.mcap")  # doctest: +SKIP
    >>> s.to_pandas("/control")[["t", "u_h", "u_a"]].describe()  # doctest: +SKIP
    """

    data: SessionPayloads
    _tables: dict[str, pa.Table] = field(default_factory=dict, repr=False)

    @property
    def path(self) -> Path:
        return self.data.path

    @property
    def topics(self) -> list[str]:
        """The log's channels."""
        return list(self.data.messages)

    @property
    def metadata(self) -> dict[str, str]:
        """Ids, condition, seed, versions, start time, ... (strings)."""
        return self.data.metadata

    @property
    def config(self) -> dict[str, Any]:
        """The session's config as logged."""
        return self.data.config

    @property
    def end(self) -> dict[str, str] | None:
        """The end record (reason, ticks, ...); None: the session crashed."""
        return self.data.end

    @property
    def meaning(self) -> RowMeaning:
        """What the session is: kind, attempt, ended (:func:`row_meaning`)."""
        return row_meaning(self.data.path, self.data.metadata, self.data.end)

    def table(self, topic: str) -> pa.Table:
        """The channel's tidy table as Arrow (units in the field metadata)."""
        if topic not in self._tables:
            self._tables[topic] = topic_table(self.data, topic)
        return self._tables[topic]

    def units(self, topic: str) -> dict[str, str]:
        """Column -> unit of the channel's table."""
        return {c.name: c.unit for c in columns_of(self.table(topic))}

    def to_pandas(self, topic: str):
        """The channel's tidy table as a pandas DataFrame (one row per message; units in
        ``df.attrs["units"]``)."""
        df = self.table(topic).to_pandas()
        df.attrs["units"] = self.units(topic)
        df.attrs["topic"] = topic
        df.attrs["notes"] = list(self.meaning.notes)  # an older log: what was inferred
        return df


def read_session(path: str | Path, *, topics: Iterable[str] | None = None) -> Session:
    """Open a session log for analysis (finished or crashed): ``.to_pandas(topic)``.

    Raises :class:`~hitl_app.errors.LogFormatError` for a file that is no session log.
    """
    return Session(read_payloads(path, topics=topics))


open_session = read_session


# --------------------------------------------------------------------------- files
def channel_slug(topic: str) -> str:
    """A channel's folder name: ``/plant/state`` -> ``plant_state``."""
    return _SLUG.sub("_", topic.strip("/")) or "root"


@dataclass
class ExportResult:
    """What :func:`export_sessions` wrote."""

    out: Path
    files: list[Path] = field(default_factory=list)
    sessions: int = 0
    rows: int = 0
    skipped: list[str] = field(default_factory=list)
    notes: list[str] = field(default_factory=list)  # older logs: kind/attempt inferred
    seconds: float = 0.0


def _logs_of(source: Path) -> list[Path]:
    if source.is_file():
        return [source]
    if not source.is_dir():
        raise ExportError(f"{source}: no such file or folder")
    paths = sorted(p for p in source.iterdir() if p.is_file() and p.suffix == ".mcap")
    if not paths:
        raise ExportError(f"{source}: no .mcap session log in the folder")
    return paths


def _csv_table(table: pa.Table) -> pa.Table:
    """CSV has no lists or dictionaries: list columns joined by ``;``, ids as strings."""
    arrays, names = [], []
    for name, col in zip(table.column_names, table.columns, strict=True):
        if pa.types.is_list(col.type):
            values = col.cast(pa.list_(pa.string()))
            col = pc.binary_join(values, ";")
        elif pa.types.is_dictionary(col.type):
            col = col.cast(pa.string())
        arrays.append(col)
        names.append(name)
    return pa.Table.from_arrays(arrays, names=names)


def _columns_csv(table: pa.Table, flat: pa.Table) -> bytes:
    """The CSV sidecar: column, type (as written in the CSV), unit, description."""
    import csv

    out = io.StringIO()
    w = csv.writer(out, lineterminator="\n")
    w.writerow(["column", "type", "unit", "description"])
    for f, c in zip(flat.schema, columns_of(table), strict=True):
        kind = "string (a list joined by ;)" if c.name in _list_columns(table) else str(f.type)
        w.writerow([c.name, kind, c.unit, c.description])
    return out.getvalue().encode()


def _list_columns(table: pa.Table) -> set[str]:
    return {f.name for f in table.schema if pa.types.is_list(f.type)}


def _write_new(path: Path, write) -> None:
    """Create ``path`` (it must not exist: mode ``xb``) and ``write(file)`` into it; a failed
    write leaves no partial file."""
    try:
        with open(path, "xb") as f:
            write(f)
    except FileExistsError:
        raise ExportError(f"{path} exists: an export never overwrites; use another --out") from None
    except BaseException:
        path.unlink(missing_ok=True)
        raise


def export_sessions(
    source: str | Path,
    *,
    fmt: Format = "parquet",
    topics: Iterable[str] | None = None,
    out: str | Path | None = None,
    warn=None,
) -> ExportResult:
    """Export one session log, or every log in a folder, as tidy tables (module docstring).

    Parameters
    ----------
    source
        A session log, or a folder of them (a study folder): its ``*.mcap`` files. Files that
        are no session log, and recovered copies whose original is there, are skipped.
    fmt
        ``"parquet"`` or ``"csv"`` (tables), or ``"foxglove"`` (a copy of each log with the
        scene: :func:`hitl_app.session.foxglove.write_foxglove_copy`).
    topics
        The channels to export (all by default); a name no log has is an error.
    out
        The folder to write into (created); default ``export-<fmt>`` beside the log, or in
        the folder.
    warn
        Called with one line per skipped file (``skipped ...``) and per older log whose
        ``kind`` or ``attempt`` was inferred (:func:`row_meaning`).

    Raises
    ------
    ExportError
        A bad format, source or channel, or a file that exists (nothing is written then).
    """
    t0 = time.perf_counter()
    if fmt not in FORMATS:
        raise ExportError(f"format must be one of {', '.join(FORMATS)}, got {fmt!r}")
    source = Path(source)
    paths = _logs_of(source)
    skipped: list[str] = []
    notes: list[str] = []
    base = source.parent if source.is_file() else source
    out_dir = Path(out) if out is not None else base / f"export-{fmt}"
    wanted = None if topics is None else list(dict.fromkeys(topics))
    loaded: list[Session] = []
    names = {p.name for p in paths}
    for p in paths:
        try:
            session = read_session(p, topics=wanted)
        except (LogFormatError, OSError) as err:
            if len(paths) == 1:
                raise
            skipped.append(f"{p}: {err}".replace(f"{p}: {p}: ", f"{p}: "))
            continue
        end = session.end or {}
        if end.get("recovered") == "true" and end.get("source") in names:
            skipped.append(f"{p}: a recovered copy (its original {end['source']} is exported)")
            continue
        loaded.append(session)
        notes.extend(session.meaning.notes)  # an older log: one line on what was inferred
    if not loaded:
        raise ExportError(f"{source}: no session log to export")
    if wanted is not None:
        have = {t for s in loaded for t in s.topics}
        unknown = [t for t in wanted if t not in have]
        if unknown:
            raise ExportError(
                f"no channel {', '.join(unknown)} in the log(s);"
                f" channels: {', '.join(sorted(have))}"
            )
    if fmt == "foxglove":
        result = ExportResult(out_dir, skipped=skipped, notes=notes)
        return _export_foxglove(loaded, result, t0, warn)
    ext = "parquet" if fmt == "parquet" else "csv"
    plan: list[tuple[Session, str, Path]] = []
    sidecars: list[tuple[Session, Path]] = []
    for s in loaded:
        stem = s.path.name[: -len(".mcap")] if s.path.name.endswith(".mcap") else s.path.name
        sidecars.append((s, out_dir / f"{stem}.session.json"))
        for topic in wanted or s.topics:
            if s.data.messages.get(topic):  # a channel without messages gets no file
                plan.append((s, topic, out_dir / channel_slug(topic) / f"{stem}.{ext}"))
    targets = [p for _, p in sidecars] + [p for _, _, p in plan]
    if fmt == "csv":
        targets += [p.with_suffix(".columns.csv") for _, _, p in plan]
    taken = [p for p in targets if p.exists()]
    if taken:
        more = f" (and {len(taken) - 1} more)" if len(taken) > 1 else ""
        raise ExportError(f"{taken[0]} exists{more}: an export never overwrites; use another --out")
    result = ExportResult(out_dir, skipped=skipped, notes=notes)
    for s, path in sidecars:
        path.parent.mkdir(parents=True, exist_ok=True)
        rm = s.meaning
        info = {
            "source": str(s.path),
            "kind": rm.kind,
            "attempt": rm.attempt,
            "ended": rm.ended,
            "notes": list(rm.notes),
            "metadata": s.metadata,
            "end": s.end,
            "config": s.config,
        }
        body = json.dumps(info, indent=2, allow_nan=False).encode()
        _write_new(path, lambda f, body=body: f.write(body))
        result.files.append(path)
    for s, topic, path in plan:
        table = s.table(topic)
        path.parent.mkdir(parents=True, exist_ok=True)
        if fmt == "parquet":
            _write_new(path, lambda f, table=table: pq.write_table(table, f, compression="zstd"))
        else:
            flat = _csv_table(table)
            _write_new(path, lambda f, flat=flat: pacsv.write_csv(flat, f))
            side = path.with_suffix(".columns.csv")
            body = _columns_csv(table, flat)
            _write_new(side, lambda f, body=body: f.write(body))
            result.files.append(side)
        result.files.append(path)
        result.rows += table.num_rows
    result.files.append(_layout_beside(out_dir))
    return _finish(result, loaded, t0, warn)


def _finish(result: ExportResult, loaded, t0: float, warn) -> ExportResult:
    result.sessions = len(loaded)
    result.seconds = time.perf_counter() - t0
    if warn is not None:
        for why in result.skipped:
            warn(f"skipped {why}")
        for why in result.notes:
            warn(why)
    return result


def _layout_beside(out_dir: Path) -> Path:
    """``foxglove-layout.json`` in the export's folder (kept if it is already there: it is
    the same file for every export)."""
    from hitl_app.session.foxglove_layout import LAYOUT_FILE, layout

    path = out_dir / LAYOUT_FILE
    out_dir.mkdir(parents=True, exist_ok=True)
    if not path.exists():
        body = (json.dumps(layout(), indent=1, ensure_ascii=False) + "\n").encode()
        _write_new(path, lambda f: f.write(body))
    return path


def _export_foxglove(loaded, result: ExportResult, t0: float, warn) -> ExportResult:
    """Each log as ``STEM.foxglove.mcap``: the log with the scene and the layout
    (:func:`hitl_app.session.foxglove.write_foxglove_copy`)."""
    from hitl_app.session.foxglove import write_foxglove_copy

    out_dir = result.out
    for s in loaded:
        stem = s.path.name[: -len(".mcap")] if s.path.name.endswith(".mcap") else s.path.name
        if (out_dir / f"{stem}.foxglove.mcap").exists():
            raise ExportError(
                f"{out_dir / (stem + '.foxglove.mcap')} exists: an export never overwrites;"
                " use another --out"
            )
    for s in loaded:
        result.files.append(write_foxglove_copy(s.path, out_dir))
        result.rows += len(s.data.messages.get("/plant/state", []))
    result.files.append(_layout_beside(out_dir))
    return _finish(result, loaded, t0, warn)
