"""``--scheduler``: checked, and a scheduler that never answers is one line (loopback only).

A local listener accepts and never answers (or answers garbage); the commands end with one
line and exit 2 soon after the connect timeout. Bounded: the listener stops by itself.
"""

from __future__ import annotations

import contextlib
import os
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

from hitl_app.errors import ConfigError
from hitl_app.study.scheduler import CONNECT_TIMEOUT_S, check_address, connect

pytestmark = pytest.mark.slow  # real-time sessions, subprocesses, whole studies


@contextlib.contextmanager
def listener(reply: bytes = b"", seconds: float = 60.0):
    """A loopback port that accepts, sends ``reply`` (nothing by default) and never reads."""
    srv = socket.socket()
    srv.bind(("127.0.0.1", 0))
    srv.listen(8)
    srv.settimeout(0.1)
    held: list[socket.socket] = []
    stop = threading.Event()

    def run():
        end = time.monotonic() + seconds
        while not stop.is_set() and time.monotonic() < end:
            try:
                c, _ = srv.accept()
            except TimeoutError:
                continue
            held.append(c)
            if reply:
                c.sendall(reply)

    th = threading.Thread(target=run, daemon=True)
    th.start()
    try:
        yield srv.getsockname()[1]
    finally:
        stop.set()
        th.join(2)
        for c in held:
            c.close()
        srv.close()


def _run(*args: str, timeout: float = 90) -> tuple[subprocess.CompletedProcess, float]:
    env = {**os.environ, "PYTHONPATH": str(Path(__file__).resolve().parents[1])}
    t0 = time.monotonic()
    r = subprocess.run(
        [sys.executable, "-m", "hitl_app", *args],
        capture_output=True, text=True, timeout=timeout, env=env,
    )  # fmt: skip
    return r, time.monotonic() - t0


@pytest.mark.parametrize(
    "address", ["", "not-an-address", "http://127.0.0.1:8786", "tcp://127.0.0.1", "tcp://h:0"]
)
def test_a_scheduler_address_that_is_not_one_is_refused(address):
    with pytest.raises(ConfigError, match="is not a scheduler address"):
        check_address(address)


def test_good_addresses_pass():
    assert check_address("tcp://127.0.0.1:8786") == ("127.0.0.1", 8786)
    assert check_address("tcp://[::1]:8786") == ("::1", 8786)
    assert check_address("tcp://node-3.lab:8786") == ("node-3.lab", 8786)


def test_a_silent_scheduler_times_out_within_the_deadline():
    with listener() as port:
        t0 = time.monotonic()
        with pytest.raises(ConfigError, match="no answer within 1 s"):
            connect(f"tcp://127.0.0.1:{port}", timeout_s=1.0)
        assert time.monotonic() - t0 < 3.0


def test_a_garbage_reply_is_one_line():
    with listener(b"\x01" + b"\x00" * 7 + b"\xff" * 8) as port:  # a frame of 2**64-ish bytes
        with pytest.raises(ConfigError, match="cannot connect"):
            connect(f"tcp://127.0.0.1:{port}", timeout_s=3.0)


def test_study_simulate_with_a_silent_scheduler_is_one_line_and_exit_2(tmp_path):
    with listener() as port:
        r, took = _run(
            "study", "simulate", "quick-study", "--participants", "1",
            "--scheduler", f"tcp://127.0.0.1:{port}", "--scheduler-timeout", "2",
            "--sessions", str(tmp_path),
        )  # fmt: skip
    lines = r.stderr.strip().splitlines()
    assert r.returncode == 2 and len(lines) == 1, r.stderr
    assert "no answer within 2 s" in lines[0]
    assert took < 2 + 25  # the deadline held (imports and start included)


@pytest.mark.parametrize("wait", ["0", "nan"])
def test_a_scheduler_timeout_that_is_no_duration_is_one_line(wait, tmp_path):
    r, _ = _run(
        "sweep", "jg-choice", "--scheduler", "tcp://127.0.0.1:8786",
        "--scheduler-timeout", wait, "--out", str(tmp_path / "o"),
    )  # fmt: skip
    assert r.returncode == 2 and "--scheduler-timeout" in r.stderr and "not a duration" in r.stderr
    assert len(r.stderr.strip().splitlines()) == 1 and not (tmp_path / "o").exists()


def test_the_default_deadline_is_the_documented_one():
    r, _ = _run("study", "simulate", "--help")
    assert f"default {CONNECT_TIMEOUT_S:g} s" in " ".join(r.stdout.split())


def test_an_empty_scheduler_is_refused_not_run_here(tmp_path):
    r, _ = _run("sweep", "jg-choice", "--scheduler", "", "--out", str(tmp_path / "o"))
    assert r.returncode == 2 and "is not a scheduler address" in r.stderr
    assert not (tmp_path / "o").exists()
