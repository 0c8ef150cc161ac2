"""Exports of session logs: tidy tables as Parquet or CSV files, or Foxglove copies.

:func:`export_sessions` reads each log with the one reader
(:func:`hitl_app.log.reader.read_session`) and writes, per channel, the tidy table of
:mod:`hitl_app.log.tables` as ``OUT/<channel>/<log stem>.parquet`` (or ``.csv`` with a
``.columns.csv`` sidecar of units), so that one channel of every session of a study is one
folder: ``pandas.read_parquet(OUT / "control")`` reads them as one DataFrame (a channel
without messages gets no file). ``OUT/<log stem>.session.json`` holds the session's metadata,
end record and config, and ``foxglove-layout.json`` the layout. ``--format foxglove`` writes
each log's copy with the scene (:mod:`hitl_app.log.foxglove`). Existing files are never
overwritten: an export that would write one writes nothing (:class:`ExportError`).

The messages' JSON is parsed by Arrow's reader with a schema derived from the channel's JSON
schema, not by Python: a 120 s session (27,000 messages) exports in well under a second
(``hitl-app bench --only export``). pyarrow is imported here and in :mod:`hitl_app.log.tables`,
never by the session's loop, the simulation or the maths.
"""

from __future__ import annotations

import io
import json
import re
import time
from collections.abc import Iterable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal

import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.csv as pacsv
import pyarrow.parquet as pq

from hitl_app.errors import ExportError, LogFormatError
from hitl_app.log.reader import SessionData, read_session
from hitl_app.log.tables import columns_of

FORMATS = ("parquet", "csv", "foxglove")
Format = Literal["parquet", "csv", "foxglove"]
__all__ = ["FORMATS", "ExportError", "ExportResult", "channel_slug", "export_sessions"]
_SLUG = re.compile(r"[^A-Za-z0-9_-]+")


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
        scene: :func:`hitl_app.log.foxglove.write_foxglove_copy`).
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
    loaded: list[SessionData] = []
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
    plan: list[tuple[SessionData, str, Path]] = []
    sidecars: list[tuple[SessionData, Path]] = []
    for s in loaded:
        stem = s.path.name[: -len(".mcap")] if s.path.name.endswith(".mcap") else s.path.name
        sidecars.append((s, out_dir / f"{stem}.session.json"))
        for topic in wanted or s.topics:
            if s.payloads.get(topic):  # a channel without messages gets no file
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
    from hitl_app.log.foxglove_layout import LAYOUT_FILE, layout

    path = out_dir / LAYOUT_FILE
    out_dir.mkdir(parents=True, exist_ok=True)
    if not path.exists():
        body = (json.dumps(layout(), indent=1, ensure_ascii=False) + "\n").encode()
        _write_new(path, lambda f: f.write(body))
    return path


def _export_foxglove(loaded, result: ExportResult, t0: float, warn) -> ExportResult:
    """Each log as ``STEM.foxglove.mcap``: the log with the scene and the layout
    (:func:`hitl_app.log.foxglove.write_foxglove_copy`)."""
    from hitl_app.log.foxglove import write_foxglove_copy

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
        result.rows += len(s.payloads.get("/plant/state", []))
    result.files.append(_layout_beside(out_dir))
    return _finish(result, loaded, t0, warn)
