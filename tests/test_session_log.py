"""Session log: writer thread, crash safety, reading, recovery and foreign files."""

from __future__ import annotations

import json
import os
import re
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import numpy as np
import pytest
from mcap.reader import make_reader
from mcap.writer import Writer

from hitl_app.errors import LogFormatError, SessionLogError
from hitl_app.log.layout import (
    CHANNELS,
    CONFIG_ATTACHMENT,
    EVENTS_TOPIC,
    LAYOUT_VERSION,
    channel_schema,
    number,
)
from hitl_app.log.paths import SessionIds, session_log_path
from hitl_app.log.reader import read_session
from hitl_app.log.recover import recover_session
from hitl_app.log.writer import SessionLogWriter

REPO = Path(__file__).resolve().parents[1]
IDS = {"study": "pilot", "participant": "P01", "session": 3, "condition": "adaptive"}
CONFIG = {"rate_hz": 25.0, "seed": 7, "controller": {"forgetting": 0.985}}


def _example(schema: dict, name: str, k: int, rng: np.random.Generator):
    kind = schema["type"]
    if kind == "number":
        return float(rng.normal())
    if kind == "integer":
        return k
    if kind == "boolean":
        return k % 2 == 0
    if kind == "string":
        return f"{name} {k}"
    if kind == "array":
        if schema.get("items", {}).get("type") == "string":
            return ["clamped"] if k % 7 == 0 else []
        return rng.normal(size=3).tolist()
    raise AssertionError(f"no example for {name}: {schema}")


def tick_messages(k: int, rng: np.random.Generator) -> dict[str, dict]:
    """One tick's message on every hitl_app channel but /events, every field of its schema
    filled with a varying value of the field's type."""
    out = {}
    for topic, schema in CHANNELS.items():
        if topic == EVENTS_TOPIC:
            continue
        props = {n: p for n, p in schema["properties"].items() if n not in ("t", "nonfinite")}
        out[topic] = {n: _example(p, n, k, rng) for n, p in props.items()}
    return out


def writer(path: Path, **kwargs) -> SessionLogWriter:
    return SessionLogWriter(
        path, ids=SessionIds(**IDS), config=CONFIG, seed=7, fsync=False, **kwargs
    )


# --------------------------------------------------------------------------- round trip
def test_round_trip_of_every_channel(tmp_path: Path) -> None:
    rng = np.random.default_rng(0)
    sent: dict[str, list[dict]] = {topic: [] for topic in CHANNELS}
    with writer(tmp_path / "s.mcap") as log:
        for k in range(50):
            for topic, fields in tick_messages(k, rng).items():
                assert set(fields) <= set(CHANNELS[topic]["properties"]), topic
                log.log(topic, 0.04 * k, fields)
                sent[topic].append(fields)
            if k % 10 == 0:
                log.log_event(0.04 * k, f"tick {k}", level="warning")
                sent["/events"].append({"message": f"tick {k}"})

    data = read_session(tmp_path / "s.mcap")
    assert not data.crashed and not data.truncated and not data.recovered
    assert data.metadata["layout"] == LAYOUT_VERSION
    assert {k: data.metadata[k] for k in IDS} == {k: str(v) for k, v in IDS.items()}
    assert data.metadata["seed"] == "7"
    assert data.config == CONFIG
    assert data.end is not None and data.end["reason"] == "completed"
    assert data.end["ticks"] == "50" and data.ticks == 50
    assert int(data.end["messages"]) == (len(CHANNELS) - 1) * 50 + 5
    assert set(data.schemas) == set(CHANNELS)

    for topic, fields_list in sent.items():
        got = data.messages[topic]
        assert len(got) == len(fields_list), topic
        for k, (fields, message) in enumerate(zip(fields_list, got, strict=True)):
            if topic == "/events":
                assert message["message"] == fields["message"] and message["level"] == 3
                assert message["t"] == pytest.approx(0.4 * k)
                continue
            assert message["t"] == pytest.approx(0.04 * k, abs=1e-12)
            for key, value in fields.items():
                expected = value.tolist() if isinstance(value, np.ndarray) else value
                assert message[key] == expected, (topic, key)

    state = data.arrays("/plant/state")
    assert state["x"].shape == (50, 3) and state["tick"].dtype == np.int64
    np.testing.assert_allclose(np.diff(state["t"]), 0.04, atol=1e-12)
    np.testing.assert_array_equal(state["tick"], np.arange(50))
    design = data.arrays("/design")
    assert design["accepted"].dtype == bool and design["accepted"].sum() == 25
    assert design["K_a"].shape == (50, 3)
    events = data.arrays("/events")
    np.testing.assert_array_equal(events["level"], [3] * 5)
    # the wall-clock timestamp is the log time: origin + t
    origin = int(data.metadata["log_time_origin_ns"])
    stamp = events["timestamp.sec"] * 10**9 + events["timestamp.nsec"]
    np.testing.assert_array_equal(stamp - origin, np.round(events["t"] * 1e9).astype(np.int64))


def test_add_channel_and_unknown_topic(tmp_path: Path) -> None:
    schema = channel_schema("test.Extra", "an extra channel", {"v": number("m/s", "speed")})
    with writer(tmp_path / "s.mcap", channels={}) as log:
        with pytest.raises(SessionLogError, match="unknown topic '/control'"):
            log.log("/control", 0.0, {"u_h": 1.0})
        log.add_channel("/extra", schema)
        for k in range(10):
            log.log("/extra", 0.1 * k, {"v": 2.0 * k})
    data = read_session(tmp_path / "s.mcap")
    assert list(data.messages) == ["/extra"]
    np.testing.assert_allclose(data.arrays("/extra")["v"], 2.0 * np.arange(10))
    assert data.schemas["/extra"]["properties"]["v"]["description"] == "speed [m/s]"


def test_thread_errors_are_reported_not_swallowed(tmp_path: Path) -> None:
    log = writer(tmp_path / "s.mcap")
    log.log("/control", 0.0, {"u_h": object(), "u_a": 0.0})
    log.log("/control", 0.04, {"u_h": 1.0, "u_a": 0.0})
    with pytest.raises(SessionLogError, match=r"/control at t=0.0: .*object"):
        log.close()
    data = read_session(tmp_path / "s.mcap")  # the file is still complete
    assert [m["u_h"] for m in data.messages["/control"]] == [1.0]
    with pytest.raises(SessionLogError, match="after close"):
        log.log("/control", 0.08, {"u_h": 1.0, "u_a": 0.0})


def test_an_exception_in_the_with_block_is_the_end_reason(tmp_path: Path) -> None:
    with pytest.raises(RuntimeError, match="boom"), writer(tmp_path / "s.mcap") as log:
        log.log("/control", 0.0, {"u_h": 1.0, "u_a": 0.0})
        raise RuntimeError("boom")
    data = read_session(tmp_path / "s.mcap")
    assert data.end["reason"] == "exception: RuntimeError: boom"
    assert len(data.messages["/control"]) == 1


# --------------------------------------------------------------------------- non-finite values
def test_nonfinite_values_are_dropped_and_named(tmp_path: Path) -> None:
    nan, inf = float("nan"), float("inf")
    with writer(tmp_path / "s.mcap") as log:
        log.log("/plant/state", 0.0, {"tick": 0, "x": np.array([0.1, nan, 0.3])})
        log.log("/estimate", 0.04, {"K_h_hat": [1.0, 2.0, 3.0], "P_trace": inf, "cond": -inf})
        log.log("/control", 0.08, {"u_h": np.float32("nan"), "u_a": np.float64(0.5)})
        log.log("/plant/state", 0.12, {"tick": 1, "x": [0.1, 0.2, 0.3]})

    with open(tmp_path / "s.mcap", "rb") as f:
        raw = [m.data for _, _, m in make_reader(f).iter_messages()]
    assert len(raw) == 4

    def no_constant(literal: str) -> None:
        pytest.fail(f"literal {literal} in a message")

    for data in raw:
        assert b"NaN" not in data and b"Infinity" not in data
        json.loads(data, parse_constant=no_constant)

    data = read_session(tmp_path / "s.mcap")
    first, second = data.messages["/plant/state"]
    assert "x" not in first and first["nonfinite"] == ["x"] and "nonfinite" not in second
    estimate = data.messages["/estimate"][0]
    assert estimate["nonfinite"] == ["P_trace", "cond"] and estimate["K_h_hat"] == [1, 2, 3]
    assert data.messages["/control"][0] == {"t": 0.08, "u_a": 0.5, "nonfinite": ["u_h"]}
    x = data.arrays("/plant/state")["x"]
    assert np.isnan(x[0]).all() and x[1].tolist() == [0.1, 0.2, 0.3]
    assert np.isnan(data.arrays("/estimate")["cond"][0])


def _types(schema: dict, where: str) -> list[tuple[str, object]]:
    out = [(where, schema.get("type"))]
    for name, sub in schema.get("properties", {}).items():
        out += _types(sub, f"{where}.{name}")
    if "items" in schema:
        out += _types(schema["items"], f"{where}[]")
    return out


def test_every_schema_field_has_one_type_and_a_unit() -> None:
    for topic, schema in CHANNELS.items():
        assert isinstance(schema["title"], str) and schema["type"] == "object"
        for where, kind in _types(schema, topic):
            assert isinstance(kind, str), f"{where} has type {kind!r}"
        for name, prop in schema["properties"].items():
            if prop["type"] == "number" or prop.get("items", {}).get("type") == "number":
                if topic != "/events":
                    assert prop["description"].endswith("]"), f"{topic}.{name}: no unit"
    assert CHANNELS["/events"]["title"] == "foxglove.Log"
    assert CHANNELS["/plant/state"]["properties"]["x"]["description"].endswith(
        "[d_m m, d_v m, psi rad]"
    )


# --------------------------------------------------------------------------- file names
def test_an_existing_file_is_never_overwritten(tmp_path: Path) -> None:
    first = session_log_path(tmp_path, SessionIds(**IDS))
    assert first.name == "pilot_P01_3_adaptive.mcap"
    first.write_bytes(b"precious data")
    with pytest.raises(FileExistsError):
        writer(first)
    assert first.read_bytes() == b"precious data"

    second = session_log_path(tmp_path, SessionIds(**IDS))
    assert second.name == "pilot_P01_3_adaptive-2.mcap"
    logs = [
        SessionLogWriter.create(tmp_path, SessionIds(**IDS), config=CONFIG, fsync=False)
        for _ in range(2)
    ]
    for log in logs:
        log.close()
    assert [log.path.name for log in logs] == [second.name, "pilot_P01_3_adaptive-3.mcap"]
    assert first.read_bytes() == b"precious data"

    odd = session_log_path(
        tmp_path / "new",
        SessionIds(study="my study", participant="../../etc/P 1", session=1, condition="ä/b"),
    )
    assert odd.parent == tmp_path / "new"
    assert re.fullmatch(r"my-study-[0-9a-f]{6}_etc-P-1-[0-9a-f]{6}_1_b-[0-9a-f]{6}\.mcap", odd.name)
    # ids that differ only in punctuation keep distinct names; a safe id stays as it is
    stems = {
        session_log_path(tmp_path, SessionIds("s", p, 1, "c")).name
        for p in ("P 01", "P.01", "P-01", "P/01")
    }
    assert len(stems) == 4 and "s_P-01_1_c.mcap" in stems
    with pytest.raises(SessionLogError, match="participant"):
        session_log_path(tmp_path, SessionIds("s", "///", 1, "c"))


# --------------------------------------------------------------------------- crash safety
CHILD = textwrap.dedent(
    """
    import sys, time
    import numpy as np
    from hitl_app.log.paths import SessionIds
    from hitl_app.log.writer import SessionLogWriter

    ids = SessionIds(study="pilot", participant="P01", session=3, condition="adaptive")
    log = SessionLogWriter(sys.argv[1], ids=ids, config=sys.argv[2], seed=7)
    rng = np.random.default_rng(1)
    start = time.monotonic()
    k = 0
    while True:
        t = 0.04 * k
        log.log("/plant/state", t, {"tick": k, "x": rng.normal(size=3)})
        log.log("/control", t, {"u_h": 0.1, "u_a": -0.2})
        log.log("/estimate", t, {"K_h_hat": [1.0, 2.0, 3.0], "P_trace": 3.0, "cond": 10.0})
        log.log("/eigenvalues", t, {"real": [-1.0, -2.0, -3.0], "imag": [0.0, 0.0, 0.0]})
        log.log("/timing", t, {"tick": k, "scheduled": t, "wake": t, "jitter": 0.0,
                               "compute": 0.001})
        log.log("/track/reference", t, {"vehicle_ref": [t, 0.0], "manipulator_ref": [t, 1.5]})
        for j in range(19):
            log.log("/input/raw", t, {"device": "gamepad", "raw": j / 19, "u_h": 0.1})
        k += 1
        sys.stdout.write(f"{k}\\n")
        sys.stdout.flush()
        time.sleep(max(0.0, start + 0.04 * k - time.monotonic()))
    """
)


@pytest.fixture(scope="module")
def killed_log(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, int]:
    """A log whose writer was SIGKILLed after ~3 s; and the ticks the child reported."""
    path = tmp_path_factory.mktemp("kill") / "killed.mcap"
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    proc = subprocess.Popen(
        [sys.executable, "-u", "-c", CHILD, str(path), json.dumps(CONFIG)],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        env=env,
    )
    reported = 0
    deadline = time.monotonic() + 20.0
    try:
        while reported < 75 and time.monotonic() < deadline:
            line = proc.stdout.readline()
            if not line:
                pytest.fail(f"child died: {proc.stderr.read()}")
            reported = int(line)
        os.kill(proc.pid, signal.SIGKILL)
        rest = proc.stdout.read().split()
        reported = max([reported, *map(int, rest)])
    finally:
        proc.kill()
        proc.wait()
        proc.stdout.close()
        proc.stderr.close()
    assert proc.returncode == -signal.SIGKILL
    return path, reported


def test_sigkill_loses_at_most_one_second(killed_log: tuple[Path, int]) -> None:
    path, reported = killed_log
    data = read_session(path)
    assert data.crashed and data.truncated and data.end is None
    assert data.metadata["participant"] == "P01" and data.metadata["layout"] == LAYOUT_VERSION
    assert data.config == CONFIG
    ticks = data.arrays("/plant/state")["tick"]
    recovered = len(ticks)
    print(f"\nkill -9: child reported {reported} ticks, {recovered} recovered")
    assert reported >= 75
    assert reported - 25 <= recovered <= reported + 1
    np.testing.assert_array_equal(ticks, np.arange(recovered))  # no hole, in order
    # whole ticks before the last one: 19 input messages each
    assert len(data.messages["/input/raw"]) >= 19 * (recovered - 1)


def test_recover_session_writes_an_indexed_copy(killed_log: tuple[Path, int]) -> None:
    path, _ = killed_log
    before = path.read_bytes()
    crashed = read_session(path)
    copy = recover_session(path)
    assert copy.name == "killed.recovered.mcap" and path.read_bytes() == before

    with open(copy, "rb") as f:
        reader = make_reader(f)
        n = sum(1 for _ in reader.iter_messages())
        summary = reader.get_summary()
        attachments = [a.name for a in reader.iter_attachments()]
    total = sum(len(v) for v in crashed.messages.values())
    assert n == total and summary is not None and summary.statistics.message_count == total
    assert attachments == [CONFIG_ATTACHMENT]

    data = read_session(copy)
    assert not data.crashed and not data.truncated and data.recovered
    assert data.end["ticks"] == str(crashed.ticks) and data.end["source"] == "killed.mcap"
    assert data.metadata == crashed.metadata and data.config == CONFIG
    assert data.messages == crashed.messages
    second = recover_session(path)
    assert second.name == "killed.recovered-2.mcap"  # never overwrites
    assert recover_session(copy) == copy  # a complete log is returned as is


# --------------------------------------------------------------------------- foreign files
def _plain_mcap(path: Path, metadata: dict[str, str] | None) -> None:
    with open(path, "wb") as f:
        w = Writer(f)
        w.start()
        if metadata is not None:
            w.add_metadata("hitl_app.session", metadata)
        schema = w.register_schema("s", "jsonschema", b"{}")
        channel = w.register_channel("/x", "json", schema)
        w.add_message(channel, 1, b"{}", 1)
        w.finish()


@pytest.mark.parametrize(
    ("kind", "match"),
    [
        ("random", "not an MCAP file"),
        ("empty", "empty file"),
        ("magic_only", "damaged before its header"),
        ("foreign_mcap", "not a hitl_app session log"),
        ("newer_layout", "layout hitl_app.session/99 is newer"),
        ("unknown_layout", "unknown log layout 'rosbag/1'"),
    ],
)
def test_foreign_files_give_a_one_line_error(tmp_path: Path, kind: str, match: str) -> None:
    path = tmp_path / f"{kind}.mcap"
    if kind == "random":
        path.write_bytes(np.random.default_rng(0).bytes(4096))
    elif kind == "empty":
        path.write_bytes(b"")
    elif kind == "magic_only":
        path.write_bytes(b"\x89MCAP0\r\n\x01\x02")
    elif kind == "foreign_mcap":
        _plain_mcap(path, None)
    else:
        layout = "hitl_app.session/99" if kind == "newer_layout" else "rosbag/1"
        _plain_mcap(path, {"layout": layout})
    for func in (read_session, recover_session):
        with pytest.raises(LogFormatError, match=match) as info:
            func(path)
        assert "\n" not in str(info.value) and path.name in str(info.value)


# --------------------------------------------------------------------------- costs
def test_log_call_is_cheap_and_a_session_is_small(tmp_path: Path) -> None:
    rng = np.random.default_rng(0)
    # 120 s at 25 Hz, a message per channel a tick
    ticks = [tick_messages(k, rng) for k in range(3000)]
    log = writer(tmp_path / "s.mcap")
    spent = 0.0
    for k, messages in enumerate(ticks):
        start = time.perf_counter()
        for topic, fields in messages.items():
            log.log(topic, 0.04 * k, fields)
        log.log("/events", 0.04 * k, {"level": 2, "message": "tick", "name": "loop"})
        spent += time.perf_counter() - start
        if k < 25:
            time.sleep(0.04)  # a paced second, as the loop does; the rest as fast as it goes
    log.close()
    per_tick = len(ticks[0]) + 1
    per_call_us = spent / (3000 * per_tick) * 1e6
    size = (tmp_path / "s.mcap").stat().st_size
    data = read_session(tmp_path / "s.mcap")
    print(f"\nlog(): {per_call_us:.1f} us per call; 120 s at 25 Hz: {size / 1e6:.2f} MB")
    assert data.ticks == 3000 and int(data.end["messages"]) == 3000 * per_tick
    assert per_call_us < 50
    assert 0.2e6 < size < 4e6


def test_a_log_cut_anywhere_reads_or_gives_log_format_error(tmp_path: Path) -> None:
    rng = np.random.default_rng(2)
    whole = tmp_path / "whole.mcap"
    with writer(whole, flush_period_s=0.2) as log:
        for k in range(100):
            for topic, fields in tick_messages(k, rng).items():
                log.log(topic, 0.04 * k, fields)
    blob = whole.read_bytes()
    ticks = []
    for i, cut in enumerate(np.linspace(1, len(blob) - 1, 40).astype(int)):
        part = tmp_path / f"cut{i}.mcap"
        part.write_bytes(blob[:cut])
        try:
            data = read_session(part)
        except LogFormatError as err:  # cut before the metadata: nothing to read
            assert part.name in str(err) and "\n" not in str(err)
            assert cut < 1000
            continue
        assert data.truncated and data.config == CONFIG
        assert data.crashed == (data.end is None)
        ticks.append(data.ticks)
    assert ticks == sorted(ticks) and len(ticks) >= 35
    assert ticks[0] < 100 and ticks[-1] == 100  # the last cuts are in the summary
