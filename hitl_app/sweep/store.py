"""The sweep's folder: one part file per finished task, never overwritten; the tidy table.

Layout of ``OUT/``::

    sweep.json            the validated sweep (its fingerprint ties the parts to it)
    parts/c0003-r<h>.json one finished cell x replicate (rows + timing), written once
    results.parquet       one row per cell x replicate x mode (the cell's settings as
    results.csv           columns), sorted by cell, replicate, mode: no wall time in it
    timing.csv            wall times per task (differ run to run, so kept apart)
    summary.md            a simulate sweep's cells, means over the replicates (markdown)
    fig-<axis>.png        the metrics against each axis

A part is written to a temporary name and linked to its final name, which fails if that name
exists: a finished part is never replaced, and a crash leaves either the whole part or none.
A rerun in the same folder skips every task whose part exists. The table is a function of the
parts alone (sorted, typed, no timestamps), so 1 or N workers give byte-identical files.
"""

from __future__ import annotations

import hashlib
import json
import os
from pathlib import Path

import pyarrow as pa
import pyarrow.csv as pacsv
import pyarrow.parquet as pq

from hitl_app.errors import ConfigError
from hitl_app.sweep.measure import REPLAY_METRICS, SIM_METRICS
from hitl_app.sweep.spec import PARTICIPANT_MODEL, SweepPlan, SweepSpec

_TYPES = {"float": pa.float64(), "int": pa.int64(), "str": pa.string(), "bool": pa.bool_()}


def fingerprint(spec: SweepSpec) -> str:
    """A hash of the sweep's settings (what its parts depend on)."""
    return hashlib.sha256(spec.model_dump_json().encode()).hexdigest()[:16]


def part_name(cell: int, replicate: str) -> str:
    h = hashlib.sha256(replicate.encode()).hexdigest()[:12]
    return f"c{cell:05d}-r{h}.json"


class ResultStore:
    """The parts of one sweep in ``out``; refuses a folder that holds another sweep."""

    def __init__(self, out: Path | str, spec: SweepSpec) -> None:
        self.out = Path(out)
        self.parts = self.out / "parts"
        self.spec = spec
        head = self.out / "sweep.json"
        meta = {"fingerprint": fingerprint(spec), "spec": spec.model_dump(mode="json")}
        if head.exists():
            try:
                theirs = json.loads(head.read_text()).get("fingerprint")
            except (json.JSONDecodeError, OSError, AttributeError):
                theirs = None
            if theirs != meta["fingerprint"]:
                raise ConfigError(
                    f"{self.out} holds another sweep (or a damaged sweep.json): give another --out"
                )
        elif self.out.exists() and any(self.out.iterdir()):
            raise ConfigError(f"{self.out} is not empty and holds no sweep: give another --out")
        self.parts.mkdir(parents=True, exist_ok=True)
        if not head.exists():
            _write_once(head, json.dumps(meta, indent=2) + "\n")

    def path(self, cell: int, replicate: str) -> Path:
        return self.parts / part_name(cell, replicate)

    def done(self, cell: int, replicate: str) -> bool:
        return self.path(cell, replicate).exists()

    def write(self, part: dict) -> bool:
        """Store a finished task; False (and nothing written) if it was already stored."""
        return _write_once(self.path(part["cell"], part["replicate"]), json.dumps(part) + "\n")

    def read(self, cell: int, replicate: str) -> dict:
        return json.loads(self.path(cell, replicate).read_text())


def _write_once(path: Path, text: str) -> bool:
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    tmp.write_text(text)
    try:
        os.link(tmp, path)  # fails if the name exists: never replaces a finished part
    except FileExistsError:
        return False
    finally:
        tmp.unlink()
    return True


# --------------------------------------------------------------------------- the table
def setting_columns(spec: SweepSpec, plan: SweepPlan) -> list[tuple[str, pa.DataType, list]]:
    """Per axis: its column name, type and the value of every cell (numbers stay numbers;
    lists, null and mixed values are JSON text); plus ``<key>.label`` for labelled axes."""
    out = []
    for i, a in enumerate(spec.axes):
        vals = [c.values[i] for c in plan.cells]
        if all(isinstance(v, bool) for v in vals):
            col = (a.key, pa.bool_(), vals)
        elif all(isinstance(v, int | float) and not isinstance(v, bool) for v in vals):
            col = (a.key, pa.float64(), [float(v) for v in vals])
        elif all(isinstance(v, str) for v in vals):
            col = (a.key, pa.string(), vals)
        else:
            # lists, null, mixed: JSON text (a string as given: it is --set's text)
            col = (a.key, pa.string(), [v if isinstance(v, str) else json.dumps(v) for v in vals])
        out.append(col)
        if a.labels is not None and a.key != PARTICIPANT_MODEL:
            out.append((f"{a.key}.label", pa.string(), [c.labels[i] for c in plan.cells]))
    return out


def build_table(plan: SweepPlan, store: ResultStore) -> pa.Table:
    """The tidy table of every task in the plan (all must be done), sorted deterministically:
    cell, replicate (in the plan's order), then mode in the order the task ran them."""
    spec = plan.spec
    metrics = SIM_METRICS if spec.run == "simulate" else REPLAY_METRICS
    settings = setting_columns(spec, plan)
    rep_order = {r: i for i, r in enumerate(plan.replicates)}
    records = []
    for task in sorted(plan.tasks, key=lambda t: (t.cell, rep_order[t.replicate])):
        part = store.read(task.cell, task.replicate)
        for j, row in enumerate(part["rows"]):
            records.append((task.cell, task.replicate, j, row))
    cols: dict[str, pa.Array] = {
        "cell": pa.array([r[0] for r in records], pa.int64()),
        "replicate": pa.array([r[1] for r in records], pa.string()),
    }
    for name, typ, per_cell in settings:
        cols[name] = pa.array([per_cell[r[0]] for r in records], typ)
    cols["mode"] = pa.array([r[3].get("mode") for r in records], pa.string())
    if spec.run == "simulate":
        cols["seed"] = pa.array([r[3].get("seed") for r in records], pa.int64())
    for name, kind in metrics.items():
        cols[name] = pa.array([r[3].get(name) for r in records], _TYPES[kind])
    return pa.table(cols)


def write_table(table: pa.Table, out: Path) -> list[Path]:
    """``results.parquet`` and ``results.csv``, deterministic bytes for the same table."""
    pq_path, csv_path = out / "results.parquet", out / "results.csv"
    tmp = out / ".results.parquet.tmp"
    pq.write_table(table, tmp, compression="zstd", store_schema=False)
    tmp.replace(pq_path)
    tmp = out / ".results.csv.tmp"
    pacsv.write_csv(table, tmp)
    tmp.replace(csv_path)
    return [pq_path, csv_path]


def write_timing(plan: SweepPlan, store: ResultStore, out: Path) -> Path:
    """``timing.csv``: the wall times of every task (in seconds), in the table's order."""
    keys: list[str] = []
    rows = []
    rep_order = {r: i for i, r in enumerate(plan.replicates)}
    for task in sorted(plan.tasks, key=lambda t: (t.cell, rep_order[t.replicate])):
        timing = store.read(task.cell, task.replicate)["timing"]
        rows.append((task.cell, task.replicate, timing))
        keys += [k for k in timing if k not in keys]
    cols = {
        "cell": pa.array([r[0] for r in rows], pa.int64()),
        "replicate": pa.array([r[1] for r in rows], pa.string()),
    }
    for k in keys:
        cols[k] = pa.array([r[2].get(k) for r in rows], pa.float64())
    path = out / "timing.csv"
    tmp = out / ".timing.csv.tmp"
    pacsv.write_csv(pa.table(cols), tmp)
    tmp.replace(path)
    return path
