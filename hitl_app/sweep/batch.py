"""``hitl-app replay DIR``: every session log of a folder (a whole study) replayed in parallel.

A batch replay is a replay sweep with one cell (the ``--set`` what-ifs) whose replicates are
the folder's logs, run on the same engine (:func:`hitl_app.sweep.runner.run_sweep`). Its table
has one row per log: what the identification and design did (``logged_*``) next to what they
would have done with the what-ifs (``whatif_*``). The logs are only read; the table goes to a
folder of its own (default ``DIR-replay`` beside ``DIR``, a fresh name if taken).
"""

from __future__ import annotations

import json
from pathlib import Path

from hitl_app.errors import ConfigError
from hitl_app.study.scheduler import CONNECT_TIMEOUT_S
from hitl_app.sweep.runner import SweepResult, run_sweep
from hitl_app.sweep.spec import validate_sweep


def default_out(folder: Path) -> Path:
    from hitl_app.log.paths import free_path

    folder = Path(folder).resolve()
    return free_path(folder.parent, f"{folder.name}-replay", "")


def replay_folder(
    folder: Path | str,
    overrides: list[str] | tuple = (),
    *,
    out: Path | str | None = None,
    scheduler: str | None = None,
    scheduler_timeout_s: float = CONNECT_TIMEOUT_S,
    workers: int | None = None,
    processes: bool = True,
    progress: bool = True,
    echo=None,
) -> SweepResult:
    """Replay every ``*.mcap`` under ``folder`` with ``overrides``; the per-session table in
    ``out`` (``results.parquet``, ``results.csv``)."""
    folder = Path(folder)
    if not folder.is_dir():
        raise ConfigError(f"{folder}: not a folder")
    spec = validate_sweep(
        {
            "name": "replay",
            "description": f"batch replay of {folder}",
            "run": "replay",
            "logs": str(folder.resolve()),
            "base": {"set": list(overrides)},
        },
        source="replay",
    )
    return run_sweep(
        spec,
        out if out is not None else default_out(folder),
        scheduler=scheduler,
        scheduler_timeout_s=scheduler_timeout_s,
        workers=workers,
        processes=processes,
        progress=progress,
        figures=False,
        source=str(folder),
        echo=echo,
    )


def format_sessions(table, *, limit: int = 40) -> str:
    """A short text table of a batch replay: one line per log."""
    d = table.to_pydict()
    lines = [
        f"{'log':<44} {'condition':<10} {'logged acc/rej':>14} {'what-if acc/rej':>15}"
        f" {'J_g logged':>11} {'J_g what-if':>11}"
    ]

    def num(v):
        return "-" if v is None else f"{v:.4g}"

    for i in range(min(limit, table.num_rows)):
        if d["error"][i]:
            lines.append(f"{d['replicate'][i]:<44} error: {d['error'][i]}")
            continue
        lines.append(
            f"{d['replicate'][i][-44:]:<44} {str(d['mode'][i])[:10]:<10}"
            f" {d['logged_accepted'][i]:>6} / {d['logged_rejected'][i]:<5}"
            f" {d['whatif_accepted'][i]:>7} / {d['whatif_rejected'][i]:<5}"
            f" {num(d['logged_final_J_g'][i]):>11} {num(d['whatif_final_J_g'][i]):>11}"
        )
    if table.num_rows > limit:
        lines.append(f"... and {table.num_rows - limit} more (see results.csv)")
    return "\n".join(lines)


def as_json(result: SweepResult) -> str:
    return json.dumps(
        {
            "out": str(result.out),
            "ran": result.ran,
            "skipped": result.skipped,
            "rows": result.table.to_pylist(),
        },
        allow_nan=False,
        default=float,
    )
