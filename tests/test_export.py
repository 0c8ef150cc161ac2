"""Export of session logs as tidy tables (Parquet, CSV) and the pandas loader."""

from __future__ import annotations

import asyncio
import csv
import json
from pathlib import Path

import numpy as np
import pandas as pd
import pyarrow.parquet as pq
import pytest

import hitl_app
from hitl_app.cli import main
from hitl_app.config import load_preset
from hitl_app.errors import ExportError
from hitl_app.log.export import export_sessions
from hitl_app.log.paths import SessionIds
from hitl_app.log.reader import read_session
from hitl_app.log.writer import SessionLogWriter
from hitl_app.session.loop import FakeClock
from hitl_app.session.runtime import LiveSession


@pytest.fixture(scope="module")
def logs(tmp_path_factory) -> Path:
    """A study-like folder: a 1 s live session, a hand-written log with a NaN, a stray file."""
    folder = tmp_path_factory.mktemp("sessions")
    live = LiveSession(
        load_preset("paper"),
        source="sim",
        sessions_dir=folder,
        ids=SessionIds(study="s1", participant="P01", condition="adaptive"),
        duration_s=1.0,
        clock=FakeClock(),
    )
    asyncio.run(live.run())
    with SessionLogWriter.create(
        folder, SessionIds("s1", "P02", 1, "fixed"), config={}, fsync=False,
    ) as w:  # fmt: skip
        for k in range(5):
            x = [0.1 * k, float("nan") if k == 2 else -0.1 * k, 0.01]
            w.log("/plant/state", 0.04 * k, {"tick": k, "x": x, "s": 1.0 * k, "w": [0, 0]})
            w.log("/input/raw", 0.04 * k, {"tick": k, "device": "slider", "raw": 0.5,
                  "u_h": 0.5, "flags": ["clamped", "stale"] if k == 3 else []})  # fmt: skip
    (folder / "notes.mcap").write_text("not a log")
    return folder


def _log(folder: Path, participant: str) -> Path:
    return next(p for p in folder.glob(f"s1_{participant}_*.mcap"))


def test_parquet_tables_are_tidy_with_units_ids_and_nulls(logs, tmp_path):
    path = _log(logs, "P01")
    res = export_sessions(path, fmt="parquet", out=tmp_path / "out")
    ref = read_session(path)
    stem = path.name[: -len(".mcap")]
    assert res.sessions == 1 and (tmp_path / "out" / f"{stem}.session.json").exists()
    for topic, msgs in ref.messages.items():
        if not msgs:
            continue
        table = pq.read_table(
            tmp_path / "out" / topic.strip("/").replace("/", "_") / f"{stem}.parquet"
        )
        assert table.num_rows == len(msgs), topic
        meta = json.loads(table.schema.metadata[b"hitl_app"])
        assert meta["topic"] == topic and meta["metadata"]["participant"] == "P01"
    state = pq.read_table(tmp_path / "out" / "plant_state" / f"{stem}.parquet")
    df = state.to_pandas()
    assert list(df.columns[:9]) == [
        "study", "participant", "session", "condition", "kind", "attempt", "ended", "t", "log_time"
    ]  # fmt: skip
    assert set(df["participant"]) == {"P01"} and set(df["condition"]) == {"adaptive"}
    arrays = ref.arrays("/plant/state")
    np.testing.assert_array_equal(df["t"], arrays["t"])
    for i, name in enumerate(("x.d_m", "x.d_v", "x.psi")):
        np.testing.assert_array_equal(df[name], arrays["x"][:, i])
    units = {f.name: f.metadata[b"unit"].decode() for f in state.schema}
    assert units["x.d_m"] == "m" and units["x.psi"] == "rad" and units["t"] == "s"
    assert units["w.0"] == "m/s" and units["w.1"] == "rad/s" and units["s"] == "m"
    # log time is the MCAP log time: the first tick at the log's origin, 40 ms apart
    ns = df["log_time"].astype("int64").to_numpy()
    assert ns[0] == int(ref.metadata["log_time_origin_ns"]) and set(np.diff(ns)) == {40_000_000}
    # a value dropped as non-finite is null; the row says so
    hand = export_sessions(_log(logs, "P02"), out=tmp_path / "hand")
    state2 = pd.read_parquet(next((tmp_path / "hand" / "plant_state").glob("*.parquet")))
    assert state2["x.d_v"].isna().tolist() == [False, False, True, False, False]
    assert list(state2.loc[2, "nonfinite"]) == ["x"] and state2.loc[1, "x.d_v"] == -0.1
    assert len(hand.files) == 4  # session.json, /plant/state, /input/raw, the Foxglove layout


def test_csv_with_sidecar_units_and_lists_joined(logs, tmp_path):
    path = _log(logs, "P02")
    export_sessions(path, fmt="csv", topics=["/input/raw"], out=tmp_path)
    stem = path.name[: -len(".mcap")]
    with open(tmp_path / "input_raw" / f"{stem}.csv", newline="") as f:
        rows = list(csv.DictReader(f))
    assert [r["flags"] for r in rows] == ["", "", "", "clamped;stale", ""]
    assert rows[0]["participant"] == "P02" and rows[0]["condition"] == "fixed"
    with open(tmp_path / "input_raw" / f"{stem}.columns.csv", newline="") as f:
        cols = {r["column"]: r for r in csv.DictReader(f)}
    assert list(cols) == list(rows[0])  # a line per CSV column, in order
    assert cols["u_h"]["unit"] == "input units" and cols["t"]["unit"] == "s"
    assert cols["flags"]["type"].startswith("string (a list joined by ;)")
    assert not (tmp_path / "plant_state").exists()  # only the channel asked for


def test_a_folder_exports_to_one_dataset_per_channel_and_never_overwrites(logs, tmp_path, capsys):
    out = tmp_path / "export"
    assert main(["export", str(logs), "--out", str(out), "--topics", "/plant/state"]) == 0
    assert "warning: skipped" in capsys.readouterr().err  # notes.mcap
    both = pd.read_parquet(out / "plant_state")  # the three lines of the README
    assert both.groupby("participant", observed=True).size().to_dict() == {"P01": 25, "P02": 5}
    before = {p: p.read_bytes() for p in out.rglob("*") if p.is_file()}
    # again into the same folder: refused in one line, nothing written or changed
    assert main(["export", str(logs), "--out", str(out)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "exists" in err[0] and "never overwrites" in err[0]
    after = {p: p.read_bytes() for p in out.rglob("*") if p.is_file()}
    assert after == before
    with pytest.raises(ExportError, match="no channel /nope"):
        export_sessions(logs, topics=["/nope"], out=tmp_path / "x")
    with pytest.raises(ExportError, match="format must be one of parquet, csv"):
        export_sessions(logs, fmt="xlsx", out=tmp_path / "x")
    assert not (tmp_path / "x").exists()


def test_the_notebook_loader(logs):
    path = _log(logs, "P01")
    s = hitl_app.read_session(path)
    assert hitl_app.read_session is read_session  # one reader: the notebook's is the app's
    control = s.to_pandas("/control")
    ref = read_session(path).arrays("/control")
    np.testing.assert_array_equal(control["u_a"], ref["u_a"])
    np.testing.assert_array_equal(control[["K_a.0", "K_a.1", "K_a.2"]].to_numpy(), ref["K_a"])
    assert control.attrs["units"]["u_h"] == "input units"
    assert s.end["reason"] == "completed" and "/timing" in s.topics
    with pytest.raises(ExportError, match="no channel '/nope'"):
        s.to_pandas("/nope")


def test_the_maths_the_simulation_and_the_loop_import_no_pyarrow_pandas_or_statsmodels():
    import subprocess
    import sys

    code = (
        "import sys, hitl_app, hitl_app.games, hitl_app.sim.run, hitl_app.session.runtime;"
        " heavy = [m for m in ('pyarrow', 'pandas', 'statsmodels') if m in sys.modules];"
        " assert not heavy, heavy"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert out.returncode == 0, out.stderr
