"""Logs that open in Foxglove: the layout in every log and beside every export, and the
Foxglove copy of a log with the scene, read back with the standard mcap reader and checked
against Foxglove's own schemas."""

from __future__ import annotations

import asyncio
import json
import re
from collections import Counter
from pathlib import Path

import jsonschema
import pytest
from mcap.reader import make_reader

from hitl_app.cli import main
from hitl_app.config import load_preset
from hitl_app.log.foxglove import foxglove_schema
from hitl_app.log.foxglove_layout import LAYOUT_FILE, layout
from hitl_app.log.layout import CHANNELS
from hitl_app.log.paths import SessionIds
from hitl_app.session.loop import FakeClock
from hitl_app.session.runtime import LiveSession


@pytest.fixture(scope="module")
def log(tmp_path_factory) -> Path:
    folder = tmp_path_factory.mktemp("sessions")
    live = LiveSession(
        load_preset("paper"),
        source="sim",
        sessions_dir=folder,
        ids=SessionIds(study="fox", participant="P01", condition="adaptive"),
        duration_s=3.0,
        clock=FakeClock(),
    )
    asyncio.run(live.run())
    return next(folder.glob("*.mcap"))


def _read(path: Path):
    with open(path, "rb") as f:
        reader = make_reader(f)
        metadata = {m.name: dict(m.metadata) for m in reader.iter_metadata()}
        messages = [(c.topic, m.log_time, json.loads(m.data)) for _, c, m in reader.iter_messages()]
        schemas = {c.topic: s for s, c, _ in reader.iter_messages()}
    return metadata, messages, schemas


def test_every_log_opens_with_the_layout(log):
    metadata, _, _ = _read(log)
    record = metadata["foxglove.layout"]
    assert list(record) == [""]  # as the Foxglove SDK's write_layout stores it
    assert json.loads(record[""]) == layout()


def test_the_layout_plots_fields_the_log_has():
    lay = layout()
    panels = lay["configById"]
    titles = {pid.split("!")[0] for pid in panels}
    assert {"3D", "Plot", "Log"} <= titles
    paths = [p["value"] for c in panels.values() for p in c.get("paths", [])]
    assert len(paths) >= 12
    for value in paths:
        topic, field = re.fullmatch(r"(/[a-z/_]+)\.([A-Za-z_]+)(?:\[\d\])?", value).groups()
        assert field in CHANNELS[topic]["properties"], value
    assert panels["Log!events"]["topicToRender"] == "/events"
    assert panels["3D!scene"]["topics"] == {"/scene": {"visible": True}}

    def leaves(node):
        return [node] if isinstance(node, str) else leaves(node["first"]) + leaves(node["second"])

    assert sorted(leaves(lay["layout"])) == sorted(panels)  # every panel placed, once


def test_the_foxglove_export_adds_the_scene_checked_against_foxglove_schemas(log, tmp_path):
    out = tmp_path / "fox"
    assert main(["export", str(log), "--format", "foxglove", "--out", str(out)]) == 0
    copy = out / log.name.replace(".mcap", ".foxglove.mcap")
    assert copy.is_file() and (out / LAYOUT_FILE).is_file()
    assert json.loads((out / LAYOUT_FILE).read_text()) == layout()
    _, original, _ = _read(log)
    metadata, messages, schemas = _read(copy)
    assert "foxglove.layout" in metadata and "hitl_app.session_end" in metadata
    counts = Counter(t for t, _, _ in messages)
    assert Counter(t for t, _, _ in original) == {k: v for k, v in counts.items()
                                                   if k not in ("/scene", "/tf")}  # fmt: skip
    ticks = counts["/plant/state"]
    assert ticks == 75 and counts["/tf"] == ticks
    assert counts["/scene"] == ticks + 1  # the bodies every tick, the road once in 3 s
    assert schemas["/scene"].name == "foxglove.SceneUpdate"
    assert schemas["/tf"].name == "foxglove.FrameTransforms"
    validators = {
        t: jsonschema.validators.validator_for(s)(s)
        for t, s in (
            ("/scene", foxglove_schema("foxglove.SceneUpdate")),
            ("/tf", foxglove_schema("foxglove.FrameTransforms")),
        )  # fmt: skip
    }
    for topic, _, msg in messages:
        if topic in validators:
            validators[topic].validate(msg)
    # the drawn bodies are the logged ones, tick for tick
    refs = [m for t, _, m in messages if t == "/track/reference"]
    tfs = [m for t, _, m in messages if t == "/tf"]
    bodies = [m for t, _, m in messages if t == "/scene" and m["entities"][0]["id"] != "road"]
    for ref, tf, body in zip(refs, tfs, bodies, strict=True):
        vehicle = next(x for x in tf["transforms"] if x["child_frame_id"] == "vehicle")
        assert [vehicle["translation"]["x"], vehicle["translation"]["y"]] == ref["vehicle"]
        tip = next(e for e in body["entities"] if e["id"] == "tip")["spheres"][0]["pose"]
        assert [tip["position"]["x"], tip["position"]["y"]] == ref["tip"]
    road = next(m for t, _, m in messages if t == "/scene")["entities"][0]
    assert road["id"] == "road" and len(road["lines"]) == 4
    assert len(road["lines"][1]["points"]) > 100  # the left edge, 0.5 m apart over the drive


def test_a_second_foxglove_export_never_overwrites(log, tmp_path, capsys):
    out = tmp_path / "fox"
    assert main(["export", str(log), "--format", "foxglove", "--out", str(out)]) == 0
    first = sorted(p.read_bytes() for p in out.iterdir())
    assert main(["export", str(log), "--format", "foxglove", "--out", str(out)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "exists" in err[0] and "never overwrites" in err[0]
    assert sorted(p.read_bytes() for p in out.iterdir()) == first
