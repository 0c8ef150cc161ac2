"""Bad input gives one line on stderr and exit 2, never a traceback or a hang; signals stop.

Each case is what issue 12 found giving a traceback, a hang or a silent acceptance: bad
flag values, configs, paths and logs. All run as subprocesses (the real CLI), in parallel
where they can, with a timeout that a hang would hit.
"""

from __future__ import annotations

import asyncio
import os
import signal
import struct
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest
from cli_fork import run_many

from hitl_app.config import apply_overrides, load_preset
from hitl_app.session.logged_run import log_run
from hitl_app.session.loop import FixedRateLoop, MonotonicClock

REPO = Path(__file__).resolve().parents[1]


def run(*args: str, timeout: float = 30, cwd: Path | None = None) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-m", "hitl_app", *args],
        capture_output=True,
        text=True,
        timeout=timeout,
        cwd=cwd or REPO,
    )


@pytest.fixture(scope="module")
def files(tmp_path_factory) -> dict[str, Path]:
    d = tmp_path_factory.mktemp("bad")
    cfg = apply_overrides(load_preset("paper"), ["scenario.duration_s=3"])
    _, log = log_run(cfg, "fixed", d / "logs", study="t")
    blob = log.read_bytes()
    pos = 8
    while True:  # the first chunk record
        op, n = struct.unpack_from("<BQ", blob, pos)
        if op == 0x06:
            break
        pos += 9 + n
    out = {
        "dir": d,
        "file": d / "a-file",
        "binary": d / "binary.toml",
        "nan": d / "nan.toml",
        "inf": d / "inf.toml",
        "cut": d / "cut-in-first-chunk.mcap",
        "log": log,
    }
    out["file"].write_text("not a folder\n")
    out["binary"].write_bytes(bytes(range(256)) * 4)
    paper = (REPO / "hitl_app" / "presets" / "paper.toml").read_text()
    out["nan"].write_text(paper.replace("curvature = 0.05", "curvature = nan", 1))
    assert out["nan"].read_text() != paper
    out["inf"].write_text(paper.replace("initial_offset_m = 1.5", "initial_offset_m = inf"))
    assert out["inf"].read_text() != paper
    out["cut"].write_bytes(blob[: pos + 9 + n // 2])
    return out


CASES = [
    # (args, words the one line must hold); {name} is a path from the fixture
    (["serve", "--port", "99999"], "--port 99999 is not a port"),
    (["serve", "--port", "-1"], "--port -1 is not a port"),
    (["serve", "--host", "256.1.1.1"], "--host '256.1.1.1' does not resolve"),
    (["serve", "--console-host", "nonexistent.invalid"], "does not resolve"),
    (["serve", "--host", "192.0.2.1"], "not an address of this machine"),
    (["serve", "--page-port", "70000"], "--page-port 70000 is not a port"),
    (["serve", "--duration", "-5"], "--duration -5 is not a duration"),
    (
        ["serve", "--study", "quick-study", "--device", "keyboard"],
        "--device keyboard with --study quick-study: a study's device is its file's [input]"
        " device (slider)",
    ),
    (["run", "--duration", "nan"], "--duration nan is not a duration"),
    (["run", "--duration", "0"], "--duration 0 is not a duration"),
    (["run", "--duration", "-5"], "--duration -5 is not a duration"),
    (["run", "--set", "rate_hz=1000"], "rate_hz: Input should be less than or equal to 100"),
    (["run", "--set", "rate_hz=1e12"], "rate_hz"),
    (["run", "--set", "scenario.laps=1e9"], "scenario.laps"),
    (["run", "--set", "scenario.speed_mps=1e308"], "scenario.speed_mps"),
    (["run", "--set", "scenario.initial_offset_m=Infinity"], "finite number"),
    (["design", "--set", "game.x0=[NaN, 1, 0.1]"], "game.x0.0: Input should be a finite"),
    (["study", "simulate", "quick-study", "--participants", "1", "--seed", "-1"], "--seed -1"),
    (["simulate", "--seed", "-1"], "--seed -1"),
    (["config", "check", "{binary}"], "not a text file"),
    (["config", "check", "{nan}"], "scenario.road.2.curvature: Input should be a finite"),
    (["config", "check", "{inf}"], "scenario.initial_offset_m: Input should be a finite"),
    (["replay", "{dir}", "--workers", "0"], "--workers 0: use 1 to 64"),  # DIR: batch replay
    (["recover", "{dir}"], "a directory, not a session log"),
    (["replay", "{cut}"], "nothing to replay"),
    (["run", "--sessions", "{file}"], "is a file, not a folder"),
    (["study", "summary", "{file}"], "a-file: a file, not a folder"),  # StudySummaryError
    (["bench", "--only", "nope"], "unknown benchmark group(s) ['nope']"),
    (["serve", "--sessions", "{file}"], "is a file, not a folder"),
    (["simulate", "--sessions", "{file}", "--modes", "fixed"], "is a file, not a folder"),
    (
        ["study", "simulate", "quick-study", "--participants", "1", "--sessions", "{file}"],
        "is a file, not a folder",
    ),
]


def _argv(files, args) -> list[str]:
    return [a.format(**{k: str(v) for k, v in files.items()}) for a in args]


@pytest.fixture(scope="module")
def outcomes(files) -> dict[tuple[str, ...], subprocess.CompletedProcess]:
    """Every case run once, each its own process, forked from one interpreter that imported
    what they need (a case was mostly the interpreter's start: tests/cli_fork.py)."""
    outs = run_many([_argv(files, a) for a, _ in CASES], cwd=REPO, timeout=120)
    return {tuple(a): out for (a, _), out in zip(CASES, outs, strict=True)}  # a hang: timeout


@pytest.mark.parametrize(("args", "words"), CASES, ids=[" ".join(a) for a, _ in CASES])
def test_one_line_and_exit_2(files, outcomes, args, words):
    argv = _argv(files, args)
    out = outcomes[tuple(args)]
    lines = out.stderr.strip().splitlines()
    assert out.returncode == 2, (out.returncode, out.stderr[-800:])
    assert len(lines) == 1 and "Traceback" not in out.stderr, out.stderr[-800:]
    assert words in lines[0], lines[0]
    assert lines[0].startswith("hitl-app " if argv[:2] != ["config", "check"] else argv[2])


def test_a_log_whose_non_finite_u_h_was_dropped_replays(tmp_path, files):
    """The writer drops a non-finite field and names it in ``nonfinite``: replay goes on
    around that tick (it names it missing) instead of a KeyError."""
    from hitl_app.log.paths import SessionIds
    from hitl_app.log.reader import read_session
    from hitl_app.log.writer import SessionLogWriter
    from hitl_app.session.replay import replay_session

    src = read_session(files["log"])
    meta = src.metadata
    path = tmp_path / "dropped.mcap"
    with SessionLogWriter(
        path,
        ids=SessionIds(meta["study"], meta["participant"], meta["session"], meta["condition"]),
        config=src.config,
        seed=int(meta["seed"]),
        fsync=False,
        extra_metadata={k: v for k, v in meta.items() if k.startswith("participant_")},
    ) as log:
        for topic, msgs in src.messages.items():
            for m in msgs:
                fields = {k: v for k, v in m.items() if k not in ("t", "nonfinite")}
                if topic == "/control" and m.get("tick") == 20:
                    fields["u_h"] = float("nan")
                log.log(topic, m["t"], fields)
    assert "u_h" not in read_session(path).messages["/control"][20]
    r = replay_session(path)
    assert r.missing == [(20, 20)] and r.ticks == src.ticks - 1
    out = run("replay", str(path))
    assert out.returncode == 0, out.stderr


# --------------------------------------------------------------------------- full disk
@pytest.fixture
def full_disk(tmp_path):
    """A 64 KiB tmpfs, filled (needs root and mount; skipped otherwise)."""
    mnt = tmp_path / "full"
    mnt.mkdir()
    if os.geteuid() != 0:
        pytest.skip("mounting a small tmpfs needs root")
    made = subprocess.run(["mount", "-t", "tmpfs", "-o", "size=64k", "tmpfs", str(mnt)])
    if made.returncode != 0:
        pytest.skip("cannot mount a tmpfs here")
    try:
        yield mnt
    finally:
        subprocess.run(["umount", "-l", str(mnt)])


def test_a_full_disk_gives_one_line_and_leaves_no_empty_file(full_disk, files):
    crash = full_disk / "crash.mcap"
    crash.write_bytes(files["log"].read_bytes()[:20_000])
    (full_disk / "sessions").mkdir()
    with open(full_disk / "fill", "wb", buffering=0) as f:
        try:
            while True:
                f.write(b"\0" * 4096)
        except OSError:
            pass
    out = run("recover", str(crash))
    assert out.returncode == 2 and len(out.stderr.strip().splitlines()) == 1, out.stderr
    assert "No space left on device" in out.stderr
    out = run("run", "--duration", "2", "--sessions", str(full_disk / "sessions"))
    assert out.returncode == 2, out.stderr
    assert len(out.stderr.strip().splitlines()) == 1 and "Traceback" not in out.stderr
    assert sorted(p.name for p in full_disk.rglob("*.mcap")) == ["crash.mcap"]


# --------------------------------------------------------------------------- signals
def test_a_loop_at_a_rate_it_cannot_keep_still_hears_stop():
    """1 kHz with 2 ms ticks: every deadline is missed and the final wait never sleeps on the
    event loop; a stop scheduled there (what a signal handler does) still ends it at once."""
    got: dict[str, float] = {}

    def tick(k, t):
        time.sleep(0.002)

    async def main():
        loop = FixedRateLoop(tick, rate_hz=1000.0, clock=MonotonicClock())
        aloop = asyncio.get_running_loop()
        t0 = time.monotonic()
        aloop.call_later(0.2, lambda: (got.setdefault("asked", time.monotonic()), loop.stop()))
        await loop.run(max_ticks=3000)  # ~6 s if the stop is never heard
        got["ended"] = time.monotonic()
        got["t0"] = t0

    th = threading.Thread(target=lambda: asyncio.run(main()), daemon=True)
    th.start()
    th.join(10)
    assert "asked" in got and got["asked"] - got["t0"] < 0.5
    assert got["ended"] - got["asked"] < 0.2


@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM], ids=["SIGINT", "SIGTERM"])
def test_run_at_the_highest_rate_stops_on_a_signal_within_a_second(tmp_path, sig):
    proc = subprocess.Popen(
        [sys.executable, "-m", "hitl_app", "run", "--duration", "60", "--set", "rate_hz=100",
         "--sessions", str(tmp_path), "--heartbeat"],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=REPO,
    )  # fmt: skip
    try:
        assert proc.stdout is not None
        for line in proc.stdout:
            if line.startswith("tick 50"):
                break
        t0 = time.monotonic()
        proc.send_signal(sig)
        proc.wait(5)
        took = time.monotonic() - t0
    finally:
        if proc.poll() is None:
            proc.kill()
    assert took < 1.0, took
    assert proc.returncode == 0, proc.stderr.read() if proc.stderr else ""
    from hitl_app.log.reader import read_session

    (log,) = tmp_path.glob("*.mcap")
    assert read_session(log).end["reason"] == f"stopped by {sig.name}"


READ_ONLY_CASES = [
    (["run", "--sessions", "{ro}", "--duration", "1"], "{ro} is not writable"),
    (["serve", "--sessions", "{ro}", "--duration", "1"], "{ro} is not writable"),
    (["simulate", "--sessions", "{ro}", "--modes", "fixed"], "{ro} is not writable"),
    (
        ["study", "simulate", "quick-study", "--participants", "1", "--sessions", "{ro}"],
        "{ro} is not writable",
    ),
    (["recover", "{ro}/crashed.mcap"], "crashed.recovered.mcap: Permission denied"),
]


def _as_normal_user() -> list[str]:
    """Root writes into a read-only folder all the same: as root, run as uid nobody
    (CAP_DAC_READ_SEARCH kept to read the interpreter and the repository, not to write)."""
    if os.geteuid() != 0:
        return []
    return ["setpriv", "--reuid=nobody", "--regid=nogroup", "--clear-groups",
            "--inh-caps=+dac_read_search", "--ambient-caps=+dac_read_search"]  # fmt: skip


def test_a_read_only_sessions_folder_is_one_line_and_exit_2(tmp_path, files):
    from concurrent.futures import ThreadPoolExecutor

    ro = tmp_path / "sessions"
    ro.mkdir()
    blob = files["log"].read_bytes()
    (ro / "crashed.mcap").write_bytes(blob[: int(len(blob) * 0.7)])  # no end: recoverable
    ro.chmod(0o555)
    wrap = _as_normal_user()

    def one(args):
        argv = [a.format(ro=ro) for a in args]
        return subprocess.run([*wrap, sys.executable, "-m", "hitl_app", *argv],
                              capture_output=True, text=True, timeout=60, cwd=REPO)  # fmt: skip

    try:
        with ThreadPoolExecutor(4) as pool:
            outs = list(pool.map(one, [a for a, _ in READ_ONLY_CASES]))
    finally:
        ro.chmod(0o755)
    for (args, words), out in zip(READ_ONLY_CASES, outs, strict=True):
        lines = out.stderr.strip().splitlines()
        assert out.returncode == 2, (args, out.returncode, out.stderr[-800:])
        assert len(lines) == 1 and "Traceback" not in out.stderr, (args, out.stderr[-800:])
        assert words.format(ro=ro) in lines[0] and lines[0].startswith("hitl-app "), lines[0]
    assert sorted(p.name for p in ro.iterdir()) == ["crashed.mcap"]  # nothing written


def test_a_reader_that_stops_early_is_no_error():
    # `hitl-app config schema --study | head`: 70 kB into a pipe whose reader leaves after
    # 5 bytes; the broken pipe ends the command quietly (exit 0), not with "error"
    with subprocess.Popen(
        [sys.executable, "-m", "hitl_app", "config", "schema", "--study"],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
    ) as proc:
        assert len(proc.stdout.read(5)) == 5
        proc.stdout.close()
        err = proc.stderr.read().decode()
        assert proc.wait(timeout=60) == 0, err
    assert err == ""


def test_help_lists_choices_and_defaults():
    """``--help`` says what ``--device`` and ``bench --only`` take and their defaults, and
    ``recover`` has a help text; the groups named are the benchmark's own."""
    from hitl_app.bench import GROUPS
    from hitl_app.cli import BENCH_GROUPS

    assert tuple(GROUPS) == BENCH_GROUPS
    run = lambda *a: subprocess.run(  # noqa: E731
        [sys.executable, "-m", "hitl_app", *a, "--help"], capture_output=True, text=True,
        timeout=60, env={**os.environ, "COLUMNS": "200"},
    )  # fmt: skip
    serve = " ".join(run("serve").stdout.split())
    assert "input device: slider, gamepad, keyboard (default: the preset's input.device" in serve
    bench = " ".join(run("bench").stdout.split())
    assert f"of {', '.join(BENCH_GROUPS)} (default: all of them)" in bench
    rec = run("recover").stdout
    assert "crashed (no end record) or damaged" in rec and "the session log (.mcap)" in rec
