"""A session log's channels as tidy Arrow tables: what the Parquet and CSV exports write and
:meth:`hitl_app.log.reader.SessionData.to_pandas` gives a notebook.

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
  the message (UTC, ns; :mod:`hitl_app.log.layout`);
- the channel's fields, in its schema's order. A number, integer, boolean or string field is
  one column. A list of numbers with a fixed length is one column per element, named
  ``field.name`` when the schema's unit list names the elements (``x.d_m``, ``x.d_v``,
  ``x.psi``; ``vehicle.x``, ``vehicle.y``), else ``field.0``, ``field.1``, ... A list of
  strings (``flags``) stays a list column (joined by ``;`` in CSV). A nested object is
  flattened (``timestamp.sec``). A value the log dropped as non-finite (:mod:`log
  <hitl_app.log.layout>`), or absent, is null (NaN in pandas); ``nonfinite`` names them.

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
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.json as pajson

from hitl_app.errors import ExportError, LogFormatError
from hitl_app.log.meaning import RowMeaning, row_meaning

ID_COLUMNS = ("study", "participant", "session", "condition")
MEANING_COLUMNS = ("kind", "attempt", "ended")
_UNIT = re.compile(r"\[([^\[\]]*)\]\s*$")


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


def topic_table(data: Any, topic: str) -> pa.Table:
    """The tidy table of one channel of a session (see the module docstring); ``data`` is a
    :class:`hitl_app.log.reader.SessionData` (not imported: the reader imports this module).

    Raises
    ------
    ExportError
        ``topic`` is not a channel of the log.
    LogFormatError
        A message is not a JSON object of the channel's schema.
    """
    if topic not in data.payloads:
        known = ", ".join(data.payloads) or "none"
        raise ExportError(f"no channel {topic!r} in {data.path.name}; it has {known}")
    schema = data.schemas.get(topic, {})
    props: Mapping[str, Any] = schema.get("properties", {})
    msgs = data.payloads[topic]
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
